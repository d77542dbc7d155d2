"""Vectorised numpy reference simulation of the closed loop, laws (16) and (50).

This is the oracle every transport is compared with, and the arithmetic floor of the
benchmarks. It follows the compact closed loop (27) / (62) term by term, with the
observer (29) written per agent as ``xi = Lbar eta - (g d) r`` and

    eta(k+1) = eta(k) S_r^T - mu * xi(k) (F H)^T             (rows are agents)
    x(k+1)   = A x(k) + B u(k)          (affine plants: in deviations u - u_op, y - y_op)
    xhat(k+1)= A xhat(k) + B u(k) - gamma Gamma C (xhat(k) - x(k))    (law 50)

with block-diagonal A, B, C, D, K1, K2, gamma Gamma (sparse above a few hundred states).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from .design import Design
from .model import Law, Scenario

__all__ = ["Trajectory", "simulate", "formation_error"]

_DENSE_LIMIT = 128


@dataclass(frozen=True)
class Trajectory:
    """Signals of steps k = 0..K-1. Stacked per agent; ``*_slices[i]`` picks agent i+1.

    x, xhat : (K, sum n_i); u : (K, sum m_i); y, e : (K, N, p); eta : (K, N, h); r : (K, h).
    """

    law: Law
    x: np.ndarray
    xhat: np.ndarray | None
    u: np.ndarray
    y: np.ndarray
    e: np.ndarray
    eta: np.ndarray
    r: np.ndarray
    x_slices: tuple[slice, ...]
    u_slices: tuple[slice, ...]

    @property
    def steps(self) -> int:
        return int(self.r.shape[0])

    def agent_x(self, i: int) -> np.ndarray:
        return self.x[:, self.x_slices[i - 1]]

    def agent_u(self, i: int) -> np.ndarray:
        return self.u[:, self.u_slices[i - 1]]

    def agent_xhat(self, i: int) -> np.ndarray:
        assert self.xhat is not None
        return self.xhat[:, self.x_slices[i - 1]]

    def max_error(self) -> np.ndarray:
        """max_i |e_i(k)|_inf per step k."""
        return np.max(np.abs(self.e), axis=(1, 2))


def _blockdiag(blocks: list[np.ndarray], sparse: bool):
    if sparse:
        return sp.block_diag(blocks, format="csr")
    rows = sum(b.shape[0] for b in blocks)
    cols = sum(b.shape[1] for b in blocks)
    out = np.zeros((rows, cols))
    r = c = 0
    for b in blocks:
        out[r : r + b.shape[0], c : c + b.shape[1]] = b
        r += b.shape[0]
        c += b.shape[1]
    return out


def _slices(sizes: list[int]) -> tuple[slice, ...]:
    off = np.concatenate([[0], np.cumsum(sizes)]).astype(int)
    return tuple(slice(int(a), int(b)) for a, b in zip(off[:-1], off[1:]))


def formation_error(
    y: np.ndarray, r: np.ndarray, C_r: np.ndarray, d: np.ndarray, delta: np.ndarray
) -> np.ndarray:
    """e_i(k) = y_i(k) - d_i y_r(k) - delta_i (9); y (K, N, p), r (K, h), delta (N, p)."""
    yr = r @ C_r.T
    return y - d[None, :, None] * yr[:, None, :] - delta[None, :, :]


def simulate(scenario: Scenario, design: Design, steps: int | None = None) -> Trajectory:
    """Run the closed loop for ``steps`` steps (default ``scenario.run.steps``)."""
    K = scenario.run.steps if steps is None else int(steps)
    law = design.law
    fs = scenario.followers
    N, h, p = scenario.N, scenario.h, scenario.p
    n_sizes = [f.n for f in fs]
    m_sizes = [f.m for f in fs]
    sparse = sum(n_sizes) > _DENSE_LIMIT
    A = _blockdiag([f.A for f in fs], sparse)
    B = _blockdiag([f.B for f in fs], sparse)
    C = _blockdiag([f.C for f in fs], sparse)
    D = _blockdiag([f.D for f in fs], sparse)
    K1 = _blockdiag([a.K1 for a in design.agents], sparse)
    K2 = _blockdiag([a.K2 for a in design.agents], sparse)
    # affine plants (operating points): the loop runs in deviations, the offset is delta - y_op
    # and the recorded u, y are absolute (u_op, y_op added); exactly the old sums without them
    affine = any(f.affine for f in fs)
    K3d = np.concatenate(
        [a.K3 @ (f.delta - f.y_offset if affine else f.delta) for a, f in zip(design.agents, fs)]
    )
    u_op = np.concatenate([f.u_offset for f in fs]) if affine else None
    y_op = np.concatenate([f.y_offset for f in fs]) if affine else None
    gG = _blockdiag([a.gamma * a.Gamma for a in design.agents], sparse)
    delta = np.array([f.delta for f in fs]).reshape(N, p)
    mu = np.array([a.mu for a in design.agents])
    d = design.graph.d
    gd = design.graph.g * d
    Lbar = sp.csr_matrix(design.graph.Lbar) if sparse else np.asarray(design.graph.Lbar)
    S = scenario.leader.S
    St = S.T.copy()
    FHt = (design.F @ design.H).T.copy()

    x = np.concatenate([f.x0 for f in fs]).astype(float)
    xhat = (
        np.concatenate([np.zeros(f.n) if f.xhat0 is None else f.xhat0 for f in fs]).astype(float)
        if law == "output"
        else None
    )
    eta = np.array([np.zeros(h) if f.eta0 is None else f.eta0 for f in fs], dtype=float).reshape(
        N, h
    )
    r = np.array(scenario.leader.r0, dtype=float)

    X = np.empty((K, x.size))
    XH = np.empty((K, x.size)) if xhat is not None else None
    Uo = np.empty((K, sum(m_sizes)))
    Y = np.empty((K, N * p))
    E = np.empty((K, N, h))
    R = np.empty((K, h))
    for k in range(K):
        xm = x if xhat is None else xhat
        u = K1 @ xm + K2 @ eta.reshape(-1) + K3d
        y = C @ x + D @ u
        X[k] = x
        if XH is not None:
            XH[k] = xhat
        if u_op is not None and y_op is not None:
            Uo[k] = u + u_op
            Y[k] = y + y_op
        else:
            Uo[k] = u
            Y[k] = y
        E[k] = eta
        R[k] = r
        xi = Lbar @ eta - gd[:, None] * r[None, :]
        eta = eta @ St - (mu[:, None] * xi) @ FHt
        if xhat is not None:
            xhat = A @ xhat + B @ u - gG @ (C @ (xhat - x))
        x = A @ x + B @ u
        r = S @ r
    Yr = Y.reshape(K, N, p)
    e = formation_error(Yr, R, scenario.leader.C, d, delta)
    return Trajectory(
        law=law,
        x=X,
        xhat=XH,
        u=Uo,
        y=Yr,
        e=e,
        eta=E,
        r=R,
        x_slices=_slices(n_sizes),
        u_slices=_slices(m_sizes),
    )
