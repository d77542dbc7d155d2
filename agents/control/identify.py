"""Identification of a discrete-time LTI model from input-output data (numpy / scipy only).

A third-party follower plant is a black box stepped at the sample period Ts. Its linear model
at Ts, in the form of the paper's plant (5),

    x(k+1) = A x(k) + B u(k),    y(k) = C x(k) + D u(k),

is recovered from its Markov parameters (pulse responses) h_0 = D, h_k = C A^(k-1) B, k >= 1,
by the Eigensystem Realization Algorithm (Ho-Kalman with an SVD; Juang & Pappa, J. Guidance
8(5), 1985): the block Hankel matrix H0[i, j] = h_(i+j+1) of a system of order n has rank n,
H0 = U S V^T, and

    A = S_n^(-1/2) U_n^T H1 V_n S_n^(-1/2),  B = S_n^(1/2) V_n^T[:, :m],  C = U_n[:p] S_n^(1/2)

with the shifted Hankel matrix H1[i, j] = h_(i+j+2). The singular values of H0 (the Hankel
singular values of the data) choose the order when it is not given. The realization is
balanced: its controllability and observability Gramians over the data window are equal.

The fit of a model is its normalised RMS prediction error on a separate validation sequence
(:func:`fit_error`). The experiments themselves (pulses on an FMU) are run by
:mod:`bipform.orchestrator.plants.thirdparty`; nothing here imports fmpy.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ...errors import BipformError

__all__ = [
    "IdentificationError",
    "IdentifyInfo",
    "identify_from_pulses",
    "markov_parameters",
    "simulate_lti",
    "fit_error",
    "fit_errors",
    "estimate_initial_state",
    "estimate_operating_point",
    "ORDER_RTOL",
]

#: Hankel singular values below ``ORDER_RTOL * sigma_1`` are taken as noise (automatic order).
ORDER_RTOL = 1e-8
EPS = float(np.finfo(float).eps)


class IdentificationError(BipformError, ValueError):
    """A linear model cannot be identified, or it does not fit the plant well enough."""


@dataclass(frozen=True)
class IdentifyInfo:
    """What :func:`identify_from_pulses` decided and how well the model reproduces the data.

    order : the realization's order n.
    order_rule : ``"given"`` or ``"sigma_k > rtol * sigma_1"`` with the threshold used.
    hankel_sv : singular values of the (scaled) block Hankel matrix, largest first.
    markov_error : max_k |h_k(model) - h_k(data)| / max_k |h_k(data)| over the data window.
    hankel_shape : (block rows, block columns) of H0.
    """

    order: int
    order_rule: str
    hankel_sv: tuple[float, ...]
    markov_error: float
    hankel_shape: tuple[int, int]

    def to_json(self) -> dict:
        return {
            "order": self.order,
            "order_rule": self.order_rule,
            "hankel_sv": [float(v) for v in self.hankel_sv],
            "markov_error": float(self.markov_error),
            "hankel_shape": list(self.hankel_shape),
        }


def _check_markov(markov: np.ndarray) -> np.ndarray:
    h = np.asarray(markov, dtype=float)
    if h.ndim != 3:
        raise IdentificationError(f"markov: expected an array (K+1, p, m), got shape {h.shape}")
    if h.shape[0] < 3:
        raise IdentificationError(
            f"markov: expected at least 3 Markov parameters (h_0, h_1, h_2), got {h.shape[0]}"
        )
    if h.shape[1] == 0 or h.shape[2] == 0:
        raise IdentificationError(
            f"markov: expected p >= 1 outputs and m >= 1 inputs, got {h.shape}"
        )
    if not np.all(np.isfinite(h)):
        raise IdentificationError("markov: the pulse responses contain NaN or Inf")
    return h


def markov_parameters(A, B, C, D, K: int) -> np.ndarray:
    """Markov parameters h_0 = D, h_k = C A^(k-1) B of (A, B, C, D), k = 0..K; shape (K+1, p, m)."""
    A, B, C, D = (np.atleast_2d(np.asarray(v, dtype=float)) for v in (A, B, C, D))
    p, m = D.shape
    out = np.empty((K + 1, p, m))
    out[0] = D
    AkB = B
    for k in range(1, K + 1):
        out[k] = C @ AkB
        AkB = A @ AkB
    return out


def identify_from_pulses(
    markov: np.ndarray, order: int | None = None, *, rtol: float = ORDER_RTOL
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, IdentifyInfo]:
    """Minimal realization (A, B, C, D) of Markov parameters by ERA (Ho-Kalman + SVD).

    Parameters
    ----------
    markov : array (K+1, p, m)
        h_0 = D, h_1 = C B, h_2 = C A B, ...: the response y(k) to a unit pulse u(0) = e_j in
        column j (zero initial state, zero-order hold at the sample period).
    order : int, optional
        The model order n. Default: the number of Hankel singular values above
        ``rtol * sigma_1`` (noise-free data of an order-n system has exactly n).
    rtol : float
        Relative threshold of the automatic order choice.

    Returns
    -------
    A (n, n), B (n, m), C (p, n), D (p, m), and an :class:`IdentifyInfo`.

    Inputs and outputs are scaled to unit peak pulse response before the SVD (so the order
    choice does not depend on units) and scaled back afterwards. Entries of D below
    1e-12 of their output's peak pulse response are set to exactly 0 (no feedthrough).
    """
    h = _check_markov(markov)
    K = h.shape[0] - 1
    p, m = h.shape[1], h.shape[2]
    # unit-free scaling: y_s = Wy^-1 y, u = Wu u_s
    wy = np.max(np.abs(h[1:]), axis=(0, 2))
    wu = np.max(np.abs(h[1:]), axis=(0, 1))
    if not np.any(wy > 0):
        if not np.any(h[0] != 0):
            raise IdentificationError(
                "markov: every pulse response h_0..h_K is zero: the outputs do not depend on "
                "the inputs"
            )
        # a memoryless plant y = D u: order 0 (h_1..h_K are exactly zero)
        if order is not None and int(order) != 0:
            raise IdentificationError(
                f"order: the data is of a static plant (y = D u, h_1..h_K = 0), not of order "
                f"{order}; give order 0 or none"
            )
        D = h[0].copy()
        info = IdentifyInfo(
            order=0,
            order_rule="static: h_1..h_K = 0",
            hankel_sv=(),
            markov_error=0.0,
            hankel_shape=(0, 0),
        )
        return np.zeros((0, 0)), np.zeros((0, m)), np.zeros((p, 0)), D, info
    wy = np.where(wy > 0, wy, 1.0)
    wu = np.where(wu > 0, wu, 1.0)
    hs = h[1:] / wy[None, :, None] * wu[None, None, :]
    # H0[i, j] = h_(i+j+1) = hs[i+j], H1[i, j] = h_(i+j+2) = hs[i+j+1]: r + c <= K blocks
    r = K // 2
    c = K - r
    H0 = np.empty((r * p, c * m))
    H1 = np.empty((r * p, c * m))
    for i in range(r):
        for j in range(c):
            H0[i * p : (i + 1) * p, j * m : (j + 1) * m] = hs[i + j]
            H1[i * p : (i + 1) * p, j * m : (j + 1) * m] = hs[i + j + 1]
    U, s, Vt = np.linalg.svd(H0, full_matrices=False)
    nmax = int(np.sum(s > EPS * max(H0.shape) * s[0]))
    if order is None:
        n = int(np.sum(s > rtol * s[0]))
        rule = f"sigma_k > {rtol:g} * sigma_1"
    else:
        n = int(order)
        rule = "given"
        if n < 1:
            raise IdentificationError(f"order: expected a positive order, got {order}")
        if n > min(H0.shape):
            raise IdentificationError(
                f"order: {n} exceeds what {K + 1} Markov parameters can realize "
                f"(at most {min(H0.shape)}); run longer pulse experiments (fmu.identify_steps)"
            )
        if n > nmax:
            raise IdentificationError(
                f"order: the Hankel matrix of the data has rank {nmax}, so order {n} is not "
                "realizable; give a smaller order"
            )
    n = max(n, 1)
    Un, sn, Vn = U[:, :n], s[:n], Vt[:n].T
    sq = np.sqrt(sn)
    A = (Un.T @ H1 @ Vn) / sq[:, None] / sq[None, :]
    Bs = (sq[:, None] * Vn.T)[:, :m]
    Cs = Un[:p] * sq[None, :]
    B = Bs / wu[None, :]
    C = Cs * wy[:, None]
    D = h[0].copy()
    peak = np.max(np.abs(h[1:]), axis=(0, 2))
    D[np.abs(D) <= 1e-12 * peak[:, None]] = 0.0
    model = markov_parameters(A, B, C, D, K)
    scale = float(np.max(np.abs(h)))
    merr = float(np.max(np.abs(model - h)) / scale) if scale > 0 else 0.0
    info = IdentifyInfo(
        order=n,
        order_rule=rule,
        hankel_sv=tuple(float(v) for v in s),
        markov_error=merr,
        hankel_shape=(r, c),
    )
    return A, B, C, D, info


def simulate_lti(A, B, C, D, u: np.ndarray, x0: np.ndarray | None = None) -> np.ndarray:
    """y(k) = C x(k) + D u(k), x(k+1) = A x(k) + B u(k), k = 0..K-1; u (K, m) -> y (K, p)."""
    A, B, C, D = (np.atleast_2d(np.asarray(v, dtype=float)) for v in (A, B, C, D))
    u = np.asarray(u, dtype=float).reshape(len(u), -1)
    x = np.zeros(A.shape[0]) if x0 is None else np.asarray(x0, dtype=float).copy()
    y = np.empty((u.shape[0], C.shape[0]))
    for k in range(u.shape[0]):
        y[k] = C @ x + D @ u[k]
        x = A @ x + B @ u[k]
    return y


def estimate_initial_state(A, B, C, D, u: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Least-squares x0 of the model explaining ``y - (response from x0 = 0)`` (free response)."""
    A, C = np.atleast_2d(np.asarray(A, dtype=float)), np.atleast_2d(np.asarray(C, dtype=float))
    y = np.asarray(y, dtype=float)
    resid = y - simulate_lti(A, B, C, D, u)
    K, p = resid.shape
    n = A.shape[0]
    obs = np.empty((K * p, n))  # the observability matrix [C; C A; C A^2; ...]
    CAk = C.copy()
    for k in range(K):
        obs[k * p : (k + 1) * p] = CAk
        CAk = CAk @ A
    x0, *_ = np.linalg.lstsq(obs, resid.reshape(-1), rcond=None)
    return x0


def _observability(A: np.ndarray, C: np.ndarray, K: int) -> np.ndarray:
    """[C; C A; ...; C A^(K-1)], shape (K p, n)."""
    p, n = C.shape
    obs = np.empty((K * p, n))
    CAk = C.copy()
    for k in range(K):
        obs[k * p : (k + 1) * p] = CAk
        CAk = CAk @ A
    return obs


def estimate_operating_point(
    A, C, y_free: np.ndarray, y_op: np.ndarray | None = None, *, rtol: float = 1e-6
) -> tuple[np.ndarray, np.ndarray, float]:
    """(x0, y_op, residual) explaining a free run of the affine model at u = u_op.

    The free run of ``x(k+1) = A x + B (u - u_op)``, ``y = C x + D (u - u_op) + y_op`` at
    u = u_op is ``y(k) = C A^k x0 + y_op``. In this order:

    1. ``y_op`` given: x0 by least squares on ``y - y_op``;
    2. x0 alone explains the run (relative residual <= ``rtol``; a plant resting at zero,
       or at any output an integrator state can hold): y_op = 0;
    3. otherwise x0 and y_op together (least squares on ``[O | 1]``, O the observability
       matrix): a plant resting at, or settling to, an output away from zero.

    Parameters
    ----------
    A (n, n), C (p, n) : the identified model; y_free (K, p) : the free run.

    Returns
    -------
    x0 (n,), y_op (p,) and the relative residual ||y - C A^k x0 - y_op|| / ||y||.
    """
    A, C = np.atleast_2d(np.asarray(A, dtype=float)), np.atleast_2d(np.asarray(C, dtype=float))
    y = np.asarray(y_free, dtype=float)
    K, p = y.shape
    obs = _observability(A, C, K)
    scale = max(float(np.linalg.norm(y)), 1e-300)

    def solve(target: np.ndarray) -> tuple[np.ndarray, float]:
        if obs.shape[1] == 0:
            return np.zeros(0), float(np.linalg.norm(target)) / scale
        x0, *_ = np.linalg.lstsq(obs, target.reshape(-1), rcond=None)
        return x0, float(np.linalg.norm(target.reshape(-1) - obs @ x0)) / scale

    if y_op is not None:
        yo = np.asarray(y_op, dtype=float).reshape(p)
        x0, res = solve(y - yo[None, :])
        return x0, yo, res
    if A.shape[0] == 0:  # a static plant: its free run is y_op itself
        yo = y.mean(axis=0)
        return np.zeros(0), yo, float(np.linalg.norm(y - yo[None, :])) / scale
    x0, res = solve(y)
    if res <= rtol:
        return x0, np.zeros(p), res
    M = np.hstack([obs, np.tile(np.eye(p), (K, 1))])
    sol, *_ = np.linalg.lstsq(M, y.reshape(-1), rcond=None)
    n = A.shape[0]
    res = float(np.linalg.norm(y.reshape(-1) - M @ sol)) / scale
    return sol[:n], sol[n:], res


def fit_errors(
    A, B, C, D, u: np.ndarray, y: np.ndarray, x0: np.ndarray | None = None
) -> np.ndarray:
    """Per-output normalised RMS prediction error ||y_j - yhat_j|| / ||y_j - mean(y_j)||.

    ``yhat`` is the model's response to ``u`` from ``x0`` (default zero). An output that does
    not vary has the denominator ||y_j|| instead (0 / 0 counts as 0, a nonzero error on a
    zero signal as inf).
    """
    y = np.asarray(y, dtype=float)
    y = y.reshape(len(y), -1)
    yhat = simulate_lti(A, B, C, D, u, x0)
    num = np.linalg.norm(y - yhat, axis=0)
    den = np.linalg.norm(y - y.mean(axis=0), axis=0)
    den = np.where(den > 0, den, np.linalg.norm(y, axis=0))
    with np.errstate(divide="ignore", invalid="ignore"):
        out = np.where(den > 0, num / den, np.where(num > 0, np.inf, 0.0))
    return out


def fit_error(A, B, C, D, u: np.ndarray, y: np.ndarray, x0: np.ndarray | None = None) -> float:
    """The worst output's normalised RMS prediction error (see :func:`fit_errors`)."""
    return float(np.max(fit_errors(A, B, C, D, u, y, x0)))
