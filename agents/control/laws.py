"""One agent's controller: law (16) (state feedback) or law (50) (output feedback).

The same object runs inside every transport (in-process, Zenoh peer, packed peers), so the
floating-point operations, and therefore the numbers, are identical bit for bit whatever
carries the messages. Time is the integer step k.

Per step k the agent

1. receives its measurement: x_i(k) for law (16); y_i(k-1) for law (50) (the output read after
   u_i(k-1) was applied, so direct feedthrough is exact and no extra round trip is needed);
2. returns u_i(k) = K1 x_i(k) (or xhat_i(k)) + K2 eta_i(k) + K3 delta_i;
3. receives eta_j(k) of its in-neighbours (and r(k) when pinned) and computes
   eta_i(k+1) = S_r eta_i(k) - mu_i F H xi_i(k),
   xi_i(k) = sum_j |a_ij| (eta_i(k) - sgn(a_ij) eta_j(k)) + g_i (eta_i(k) - d_i r(k)).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from .model import Law, Scenario

if TYPE_CHECKING:  # importing design pulls in scipy: agent processes start faster without
    from .design import Design

__all__ = ["AgentConfig", "AgentController", "agent_configs"]


@dataclass(frozen=True)
class AgentConfig:
    """Everything agent i needs, and nothing else (what the configuration query returns)."""

    i: int
    name: str
    law: Law
    K1: np.ndarray
    K2: np.ndarray
    K3: np.ndarray
    delta: np.ndarray
    S: np.ndarray
    FH: np.ndarray
    mu: float
    in_links: tuple[tuple[int, float], ...]  # (j, a_ij), j = 0 is the leader (weight d_i g_i)
    eta0: np.ndarray
    # law (50) only
    A: np.ndarray | None = None
    B: np.ndarray | None = None
    C: np.ndarray | None = None
    D: np.ndarray | None = None
    gGamma: np.ndarray | None = None  # gamma_i * Gamma_i
    xhat0: np.ndarray | None = None
    # the agent's wait for eta_j(k) on in-links j >= 1 (specs/protocol.md sections 7.2, 10):
    # (j, on_timeout, timeout s) with on_timeout "abort" or "hold-last"; links not named here
    # have no agent-side timeout (the orchestrator's step timeout bounds the run)
    link_policy: tuple[tuple[int, str, float], ...] = ()
    # the plant's operating point (affine plant, Follower.u_op / y_op): u = u_op + deviation,
    # the offset in deviations is delta - y_op, law (50)'s observer sees y - y_op; None: zero
    u_op: np.ndarray | None = None
    y_op: np.ndarray | None = None

    @property
    def neighbours(self) -> tuple[int, ...]:
        return tuple(j for j, _ in self.in_links)

    @property
    def m(self) -> int:
        return int(self.K1.shape[0])

    def to_json(self) -> dict:
        def arr(a: np.ndarray | None) -> list | None:
            return None if a is None else np.asarray(a).tolist()

        out = {
            "i": self.i,
            "name": self.name,
            "law": self.law,
            "K1": arr(self.K1),
            "K2": arr(self.K2),
            "K3": arr(self.K3),
            "delta": arr(self.delta),
            "S": arr(self.S),
            "FH": arr(self.FH),
            "mu": self.mu,
            "in_links": [[j, w] for j, w in self.in_links],
            "eta0": arr(self.eta0),
            "A": arr(self.A),
            "B": arr(self.B),
            "C": arr(self.C),
            "D": arr(self.D),
            "gGamma": arr(self.gGamma),
            "xhat0": arr(self.xhat0),
        }
        for key in ("u_op", "y_op"):  # absent without an operating point (JSON unchanged)
            if getattr(self, key) is not None:
                out[key] = arr(getattr(self, key))
        if self.link_policy:  # absent when empty: the JSON of a run without policies is unchanged
            out["link_policy"] = [
                {"from": j, "on_timeout": p, "timeout": t} for j, p, t in self.link_policy
            ]
        return out

    @classmethod
    def from_json(cls, obj: Mapping) -> AgentConfig:
        def mat(key: str, ndim: int = 2) -> np.ndarray | None:
            v = obj.get(key)
            if v is None:
                return None
            a = np.array(v, dtype=np.float64)
            if ndim == 2 and a.ndim == 1:
                a = a.reshape(len(v), -1) if a.size else a.reshape(len(v), 0)
            return a

        def empty_fix(a: np.ndarray | None, rows: int, cols: int) -> np.ndarray | None:
            # an empty matrix travels as [] and loses its other dimension (a static plant,
            # n = 0: B (0, m), C (p, 0), gamma Gamma (0, p)); restore it from the others
            return np.zeros((rows, cols)) if a is not None and a.size == 0 else a

        K1 = _req(mat("K1"))
        delta = _req(mat("delta", 1))
        A = mat("A")
        n = 0 if A is None else int(A.shape[0])
        m, p = int(K1.shape[0]), int(delta.shape[0])
        return cls(
            i=int(obj["i"]),
            name=str(obj["name"]),
            law=obj["law"],
            K1=K1,
            K2=_req(mat("K2")),
            K3=_req(mat("K3")),
            delta=delta,
            S=_req(mat("S")),
            FH=_req(mat("FH")),
            mu=float(obj["mu"]),
            in_links=tuple((int(j), float(w)) for j, w in obj["in_links"]),
            eta0=_req(mat("eta0", 1)),
            A=A,
            B=empty_fix(mat("B"), n, m),
            C=empty_fix(mat("C"), p, n),
            D=mat("D"),
            gGamma=empty_fix(mat("gGamma"), n, p),
            xhat0=mat("xhat0", 1),
            link_policy=_link_policy(obj.get("link_policy")),
            u_op=mat("u_op", 1),
            y_op=mat("y_op", 1),
        )


ON_TIMEOUT = ("abort", "hold-last")


def _link_policy(v: object) -> tuple[tuple[int, str, float], ...]:
    """The optional ``link_policy`` list of a configuration (see AgentConfig.link_policy)."""
    if v is None:
        return ()
    if not isinstance(v, list):
        raise ValueError(f"link_policy: expected a list, got {type(v).__name__}")
    out = []
    for n, e in enumerate(v):
        if not isinstance(e, Mapping):
            raise ValueError(f"link_policy[{n}]: expected an object, got {type(e).__name__}")
        j, p, t = int(e["from"]), str(e["on_timeout"]), float(e["timeout"])
        if j < 1:
            raise ValueError(f"link_policy[{n}].from: expected an agent >= 1, got {j}")
        if p not in ON_TIMEOUT:
            raise ValueError(f"link_policy[{n}].on_timeout: expected abort or hold-last, got {p!r}")
        if not (t > 0 and np.isfinite(t)):
            raise ValueError(f"link_policy[{n}].timeout: expected seconds > 0, got {t!r}")
        out.append((j, p, t))
    return tuple(out)


def _req(a: np.ndarray | None) -> np.ndarray:
    if a is None:
        raise ValueError("agent configuration is missing a required matrix")
    return a


def agent_configs(scenario: Scenario, design: Design) -> tuple[AgentConfig, ...]:
    """The per-agent configurations of a designed scenario (in-links in a fixed order)."""
    FH = design.F @ design.H
    out = []
    for idx, (f, a) in enumerate(zip(scenario.followers, design.agents)):
        links: list[tuple[int, float]] = []
        if a.g > 0:
            links.append((0, a.d * a.g))
        links.extend(design.graph.in_links[idx])
        eta0 = np.zeros(scenario.h) if f.eta0 is None else np.asarray(f.eta0, dtype=float)
        out_law = design.law == "output"
        out.append(
            AgentConfig(
                i=a.i,
                name=f.name,
                law=design.law,
                K1=a.K1,
                K2=a.K2,
                K3=a.K3,
                delta=f.delta,
                S=scenario.leader.S,
                FH=FH,
                mu=a.mu,
                in_links=tuple(links),
                eta0=eta0,
                A=f.A if out_law else None,
                B=f.B if out_law else None,
                C=f.C if out_law else None,
                D=f.D if out_law else None,
                gGamma=a.gamma * a.Gamma if out_law else None,
                xhat0=(
                    (np.zeros(f.n) if f.xhat0 is None else np.asarray(f.xhat0, dtype=float))
                    if out_law
                    else None
                ),
                u_op=f.u_offset if f.affine else None,
                y_op=f.y_offset if f.affine else None,
            )
        )
    return tuple(out)


class AgentController:
    """The arithmetic of one agent, transport-free. Call :meth:`control` then :meth:`observe`
    once per step, in that order."""

    def __init__(self, cfg: AgentConfig) -> None:
        self.cfg = cfg
        self.k = 0
        self.eta = np.array(cfg.eta0, dtype=np.float64)
        self.xhat = None if cfg.xhat0 is None else np.array(cfg.xhat0, dtype=np.float64)
        self.u = np.zeros(cfg.m)
        if cfg.u_op is None and cfg.y_op is None:
            self._K3delta = cfg.K3 @ cfg.delta
            self._op: tuple[np.ndarray, np.ndarray] | None = None
        else:  # an affine plant: u = u_op + K1 xhat + K2 eta + K3 (delta - y_op)
            u_op = np.zeros(cfg.m) if cfg.u_op is None else np.asarray(cfg.u_op, dtype=float)
            y_op = np.zeros(cfg.delta.shape[0]) if cfg.y_op is None else np.asarray(cfg.y_op, float)
            self._K3delta = cfg.K3 @ (cfg.delta - y_op) + u_op
            self._op = (u_op, y_op)
        # plain left-to-right addition (specs/protocol.md section 11; not sum(), which is
        # compensated from Python 3.12 on)
        abs_sum = 0.0
        for _, w in cfg.in_links:
            abs_sum += abs(w)
        self._abs_sum = abs_sum
        self._muFH = cfg.mu * cfg.FH

    def control(self, k: int, meas: np.ndarray | None) -> np.ndarray:
        """u_i(k). ``meas`` is x_i(k) for law (16), y_i(k-1) for law (50) (None at k = 0)."""
        if k != self.k:
            raise ValueError(f"agent {self.cfg.i}: control called for step {k}, expected {self.k}")
        c = self.cfg
        if c.law == "state":
            if meas is None:
                raise ValueError(f"agent {c.i}: law (16) needs x_i({k})")
            self.u = c.K1 @ meas + c.K2 @ self.eta + self._K3delta
        else:
            assert self.xhat is not None and c.A is not None and c.gGamma is not None
            assert c.B is not None and c.C is not None and c.D is not None
            if k > 0:
                if meas is None:
                    raise ValueError(f"agent {c.i}: law (50) needs y_i({k - 1}) at step {k}")
                # xhat(k) = A xhat(k-1) + B u(k-1) - gamma Gamma (yhat(k-1) - y(k-1))
                if self._op is None:
                    ytilde = c.C @ self.xhat + c.D @ self.u - meas
                    self.xhat = c.A @ self.xhat + c.B @ self.u - c.gGamma @ ytilde
                else:  # in deviations from the operating point
                    du = self.u - self._op[0]
                    ytilde = c.C @ self.xhat + c.D @ du - (meas - self._op[1])
                    self.xhat = c.A @ self.xhat + c.B @ du - c.gGamma @ ytilde
            self.u = c.K1 @ self.xhat + c.K2 @ self.eta + self._K3delta
        return self.u

    def observe(
        self, k: int, states: Mapping[int, np.ndarray] | Sequence[np.ndarray]
    ) -> np.ndarray:
        """eta_i(k+1) from eta_j(k) of the in-neighbours (j = 0: r(k)), in in-link order.

        ``states`` maps neighbour j to its state, or lists them in ``cfg.in_links`` order.
        """
        if k != self.k:
            raise ValueError(f"agent {self.cfg.i}: observe called for step {k}, expected {self.k}")
        c = self.cfg
        xi = self._abs_sum * self.eta
        if type(states) is dict or isinstance(states, Mapping):  # the type check once
            for j, w in c.in_links:
                xi = xi - w * states[j]
        else:
            for n, (_, w) in enumerate(c.in_links):
                xi = xi - w * states[n]
        self.eta = c.S @ self.eta - self._muFH @ xi
        self.k += 1
        return self.eta
