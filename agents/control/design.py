"""Gain design by the paper's recipe and the stability certificate.

Theorem 1 (state feedback, law (16)) and Theorem 2 (output feedback, law (50)):

- mu_i = 1 / (l_ii + g_i);
- F = S_r P_1 H^T (H P_1 H^T + R_1)^{-1} with P_1 from the filter DARE (19) (Lemma 5);
- K1_i with A_i + B_i K1_i Schur (LQR, pole placement or given);
- (K2_i, K3_i) = U_i - K1_i X_i from the regulator equations (15);
- Gamma_i = A_i P_2 C_i^T (C_i P_2 C_i^T + R_2)^{-1} from the DARE (53) (Lemma 6, with the
  errata's C_i^T), or by placement, or given.

The certificate lists every spectral radius with pass/fail; the Kronecker observer error matrix
``I (x) S_r - (mu Lbar) (x) F H`` is checked directly and through the eigenvalues phi of
``mu Lbar`` (the Schur test of ``S_r - phi F H``), which also covers graphs with cycles
(ERRATA.md: the Gershgorin argument alone does not).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.linalg as sla
from scipy.signal import place_poles

from ...errors import BipformError
from .graph import SignedGraph, analyse
from .model import Follower, GainSetting, Law, Leader, Scenario

__all__ = [
    "DesignError",
    "Check",
    "AgentGains",
    "Design",
    "design",
    "solve_regulator",
    "lqr_gain",
    "place_gain",
    "filter_gain",
    "exosystem",
    "spectral_radius",
]

SCHUR_MARGIN = 1.0 - 1e-9
RANK_TOL = 1e-9


class DesignError(BipformError, ValueError):
    """A design step is impossible (an assumption fails or a solver has no solution)."""


@dataclass(frozen=True)
class Check:
    """One line of the certificate: ``value`` compared with ``limit``."""

    name: str
    agent: int | None
    value: float
    limit: float
    passed: bool
    detail: str = ""

    def label(self) -> str:
        who = "leader/graph" if self.agent is None else f"agent {self.agent}"
        return f"{who}: {self.name}"


@dataclass(frozen=True)
class AgentGains:
    """Designed gains of agent ``i`` (1-based) and the regulator solution (X_i, U_i)."""

    i: int
    name: str
    K1: np.ndarray
    K2: np.ndarray
    K3: np.ndarray
    X: np.ndarray
    U: np.ndarray
    Gamma: np.ndarray
    gamma: float
    mu: float
    d: float
    g: float
    regulator_residual: float


@dataclass(frozen=True)
class Design:
    """Gains of every agent, the observer gains F, H and the certificate."""

    law: Law
    graph: SignedGraph
    F: np.ndarray
    H: np.ndarray
    agents: tuple[AgentGains, ...]
    checks: tuple[Check, ...]
    phis: np.ndarray
    notes: tuple[str, ...] = field(default=())

    @property
    def ok(self) -> bool:
        return all(c.passed for c in self.checks)

    @property
    def failures(self) -> tuple[Check, ...]:
        return tuple(c for c in self.checks if not c.passed)

    @property
    def slowest_mode(self) -> float:
        """Largest spectral radius among the closed-loop blocks (the decay rate bound)."""
        radii = [c.value for c in self.checks if c.name.startswith("rho(") and c.passed]
        radii += [c.value for c in self.checks if c.name.startswith("rho(") and not c.passed]
        return float(max(radii)) if radii else 0.0

    def to_json(self) -> dict[str, Any]:
        """Everything a log or a machine needs, in plain JSON types."""
        return {
            "law": self.law,
            "ok": self.ok,
            "slowest_mode": self.slowest_mode,
            "F": self.F.tolist(),
            "H": self.H.tolist(),
            "phis": [[float(z.real), float(z.imag)] for z in self.phis],
            "graph": {
                "d": self.graph.d.tolist(),
                "g": self.graph.g.tolist(),
                "mu": self.graph.mu.tolist(),
                "Lbar": self.graph.Lbar.tolist(),
                "groups": [list(self.graph.groups[0]), list(self.graph.groups[1])],
                "pinned": list(self.graph.pinned),
            },
            "agents": [
                {
                    "i": a.i,
                    "name": a.name,
                    "K1": a.K1.tolist(),
                    "K2": a.K2.tolist(),
                    "K3": a.K3.tolist(),
                    "Gamma": a.Gamma.tolist(),
                    "gamma": a.gamma,
                    "mu": a.mu,
                    "d": a.d,
                    "g": a.g,
                    "regulator_residual": a.regulator_residual,
                }
                for a in self.agents
            ],
            "checks": [
                {
                    "name": c.name,
                    "agent": c.agent,
                    "value": c.value,
                    "limit": c.limit,
                    "passed": c.passed,
                    "detail": c.detail,
                }
                for c in self.checks
            ],
            "notes": list(self.notes),
        }

    def report(self) -> str:
        """A readable certificate (what ``bipform design`` prints)."""
        g = self.graph
        lines = [f"controller law: ({'16' if self.law == 'state' else '50'}) {self.law} feedback"]
        lines.append(
            "groups: V1 = {"
            + ", ".join(map(str, g.groups[0]))
            + "}  V2 = {"
            + ", ".join(map(str, g.groups[1]))
            + "}   (node 0 = leader)"
        )
        lines.append(f"pinned agents: {list(g.pinned)}   d = {g.d.astype(int).tolist()}")
        lines.append("mu = " + ", ".join(f"{m:.4g}" for m in g.mu))
        lines.append("F = " + np.array2string(self.F, precision=4, suppress_small=True))
        lines.append("H = " + np.array2string(self.H, precision=4, suppress_small=True))
        for a in self.agents:
            lines.append(f"agent {a.i} ({a.name}): K1 = " + _fmt(a.K1))
            lines.append(f"    K2 = {_fmt(a.K2)}  K3 = {_fmt(a.K3)}")
            if self.law == "output":
                lines.append(f"    Gamma = {_fmt(a.Gamma)}  gamma = {a.gamma:g}")
        lines.append("certificate:")
        width = max(len(c.label()) for c in self.checks)
        for c in self.checks:
            mark = "pass" if c.passed else "FAIL"
            lines.append(
                f"  [{mark}] {c.label():<{width}}  {c.value:.6g} (limit {c.limit:g})"
                + (f"  {c.detail}" if c.detail else "")
            )
        lines.append(f"slowest mode: {self.slowest_mode:.6g}")
        lines.append("certificate: " + ("PASS" if self.ok else "FAIL"))
        for note in self.notes:
            lines.append("note: " + note)
        return "\n".join(lines)


def _fmt(M: np.ndarray) -> str:
    return np.array2string(np.asarray(M), precision=4, suppress_small=True, max_line_width=200)


def spectral_radius(M: np.ndarray) -> float:
    if M.size == 0:
        return 0.0
    return float(np.max(np.abs(np.linalg.eigvals(M))))


def exosystem(leader: Leader) -> tuple[np.ndarray, np.ndarray]:
    """``S_v = blkdiag(S_r, I_p)`` and ``C_v = [C_r, I_p]`` of (11)."""
    p = leader.p
    S_v = sla.block_diag(leader.S, np.eye(p))
    C_v = np.hstack([leader.C, np.eye(p)])
    return S_v, C_v


def solve_regulator(
    A: np.ndarray, B: np.ndarray, C: np.ndarray, D: np.ndarray, S_v: np.ndarray, C_v: np.ndarray
) -> tuple[np.ndarray, np.ndarray, float]:
    """Solve the output-regulation equations (15) for (X, U).

    ``X S_v = A X + B U`` and ``0 = C X + D U - C_v``, vectorised column-major:
    ``(S_v^T (x) I - I (x) A) vec X - (I (x) B) vec U = 0``. Returns (X, U, residual); for
    m > p the minimum-norm solution is returned.
    """
    n, m = B.shape
    q = S_v.shape[0]
    Iq = np.eye(q)
    top = np.hstack([np.kron(S_v.T, np.eye(n)) - np.kron(Iq, A), -np.kron(Iq, B)])
    bot = np.hstack([np.kron(Iq, C), np.kron(Iq, D)])
    M = np.vstack([top, bot])
    rhs = np.concatenate([np.zeros(n * q), C_v.reshape(-1, order="F")])
    sol, *_ = np.linalg.lstsq(M, rhs, rcond=None)
    X = sol[: n * q].reshape((n, q), order="F")
    U = sol[n * q :].reshape((m, q), order="F")
    res = max(
        float(np.max(np.abs(X @ S_v - A @ X - B @ U), initial=0.0)),
        float(np.max(np.abs(C @ X + D @ U - C_v), initial=0.0)),
    )
    return X, U, res


def lqr_gain(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Discrete LQR gain K1 with ``u = K1 x`` (so ``A + B K1`` is Schur)."""
    P = sla.solve_discrete_are(A, B, Q, R)
    return -np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)


def place_gain(A: np.ndarray, B: np.ndarray, poles: tuple[complex, ...]) -> np.ndarray:
    """K1 with ``eig(A + B K1) = poles``."""
    return -place_poles(A, B, np.asarray(poles)).gain_matrix


def filter_gain(S: np.ndarray, H: np.ndarray, Q: np.ndarray, R: np.ndarray) -> np.ndarray:
    """``F = S P H^T (H P H^T + R)^{-1}`` with P from the filter DARE (19)/(53)."""
    P = sla.solve_discrete_are(S.T, H.T, Q, R)
    return S @ P @ H.T @ np.linalg.inv(H @ P @ H.T + R)


def _rank(M: np.ndarray) -> int:
    if M.size == 0:
        return 0
    s = np.linalg.svd(M, compute_uv=False)
    return int(np.sum(s > RANK_TOL * max(1.0, s[0])))


def _unstable_eigs(A: np.ndarray) -> np.ndarray:
    lam = np.linalg.eigvals(A)
    return lam[np.abs(lam) >= SCHUR_MARGIN]


def _assumption_checks(i: int, f: Follower, S_v: np.ndarray, law: Law) -> list[Check]:
    n, p = f.n, f.p
    checks = []
    # Assumption 2: (A, B) stabilisable (PBH test on the non-Schur eigenvalues).
    bad = [lam for lam in _unstable_eigs(f.A) if _rank(np.hstack([f.A - lam * np.eye(n), f.B])) < n]
    checks.append(
        Check(
            "Assumption 2: (A, B) stabilisable",
            i,
            float(len(bad)),
            0.0,
            not bad,
            "" if not bad else f"uncontrollable unstable eigenvalues {np.round(bad, 6).tolist()}",
        )
    )
    bad = [lam for lam in _unstable_eigs(f.A) if _rank(np.vstack([f.A - lam * np.eye(n), f.C])) < n]
    if law == "output":
        checks.append(
            Check(
                "Assumption 3: (A, C) detectable",
                i,
                float(len(bad)),
                0.0,
                not bad,
                "" if not bad else f"unobservable unstable eigenvalues {np.round(bad, 6).tolist()}",
            )
        )
    worst = n + p
    for lam in np.unique(np.round(np.linalg.eigvals(S_v), 12)):
        M = np.block([[f.A - lam * np.eye(n), f.B], [f.C, f.D]])
        worst = min(worst, _rank(M))
    checks.append(
        Check(
            "Assumption 5: rank [A - lam I, B; C, D] = n + p (14)",
            i,
            float(worst),
            float(n + p),
            worst == n + p,
            "" if worst == n + p else "transmission zero at a leader eigenvalue",
        )
    )
    return checks


def _schur_check(name: str, agent: int | None, M: np.ndarray, detail: str = "") -> Check:
    rho = spectral_radius(M)
    return Check(name, agent, rho, 1.0, rho < SCHUR_MARGIN, detail)


def _check_given(idx: int, f: Follower, h: int) -> None:
    """DesignError naming the field unless every gain given for follower ``idx`` has its
    shape: K1 m x n, K2 m x h, K3 m x p (law 16), Gamma n x p (law 50)."""
    for name, want in (
        ("K1", (f.m, f.n)),
        ("K2", (f.m, h)),
        ("K3", (f.m, f.p)),
        ("Gamma", (f.n, f.p)),
    ):
        given = getattr(f, name, None)
        if given is None:
            continue
        shape = np.shape(given)
        if shape != want:
            got = "x".join(str(d) for d in shape) or "a scalar"
            raise DesignError(
                f"followers[{idx}].{name} ({f.name}): expected {want[0]}x{want[1]}, got {got}"
            )


def _gain_k1(f: Follower, setting: GainSetting) -> np.ndarray:
    if f.K1 is not None:
        return np.asarray(f.K1, dtype=float)
    if setting.method == "lqr":
        Q = np.eye(f.n) if setting.Q is None else _weight(setting.Q, f.n, "design.K1.Q")
        R = np.eye(f.m) if setting.R is None else _weight(setting.R, f.m, "design.K1.R")
        return lqr_gain(f.A, f.B, Q, R)
    if setting.method == "place":
        if setting.poles is None or len(setting.poles) != f.n:
            raise DesignError(
                f"design.K1.poles: expected {f.n} poles for {f.name}, got "
                f"{0 if setting.poles is None else len(setting.poles)}"
            )
        return place_gain(f.A, f.B, setting.poles)
    raise DesignError(f"{f.name}: design.K1.method = {setting.method!r} but no K1 given")


def _gain_gamma(f: Follower, setting: GainSetting) -> np.ndarray:
    if f.Gamma is not None:
        return np.asarray(f.Gamma, dtype=float)
    if setting.method == "dare":
        Q = np.eye(f.n) if setting.Q is None else _weight(setting.Q, f.n, "design.Gamma.Q")
        R = np.eye(f.p) if setting.R is None else _weight(setting.R, f.p, "design.Gamma.R")
        return filter_gain(f.A, f.C, Q, R)
    if setting.method == "place":
        if setting.poles is None or len(setting.poles) != f.n:
            raise DesignError(f"design.Gamma.poles: expected {f.n} poles for {f.name}")
        return -place_gain(f.A.T, f.C.T, setting.poles).T
    raise DesignError(f"{f.name}: design.Gamma.method = {setting.method!r} but no Gamma given")


def _weight(W: np.ndarray, k: int, where: str) -> np.ndarray:
    W = np.asarray(W, dtype=float)
    if W.ndim == 0:
        return float(W) * np.eye(k)
    if W.ndim == 1 and W.size == k:
        return np.diag(W)
    if W.shape != (k, k):
        raise DesignError(
            f"{where}: expected a scalar, {k} diagonal entries or {k}x{k}, got {W.shape}"
        )
    return W


def design(scenario: Scenario, law: Law | None = None) -> Design:
    """Design every gain of ``scenario`` and compute the certificate.

    Parameters
    ----------
    scenario : the problem; per-follower given gains override the design settings.
    law : ``"state"`` (16) or ``"output"`` (50); default ``scenario.run.law``.
    """
    law = law or scenario.run.law
    leader = scenario.leader
    graph = analyse(scenario.N, scenario.links)
    S_v, C_v = exosystem(leader)
    obs = scenario.design.observer
    H = leader.C if obs.H is None else np.asarray(obs.H, dtype=float)
    if obs.F is not None:
        F = np.asarray(obs.F, dtype=float)
    else:
        Q = np.eye(leader.h) if obs.Q is None else _weight(obs.Q, leader.h, "design.observer.Q")
        R = np.eye(H.shape[0]) if obs.R is None else _weight(obs.R, H.shape[0], "design.observer.R")
        try:
            F = filter_gain(leader.S, H, Q, R)
        except (np.linalg.LinAlgError, ValueError) as exc:
            raise DesignError(
                f"design.observer: the DARE (19) for F has no solution ({exc})"
            ) from None

    checks: list[Check] = []
    lam_r = np.linalg.eigvals(leader.S)
    inside = lam_r[np.abs(lam_r) < SCHUR_MARGIN]
    checks.append(
        Check(
            "Assumption 4: |eig(S_r)| >= 1",
            None,
            float(np.min(np.abs(lam_r))),
            1.0,
            inside.size == 0,
            "" if inside.size == 0 else f"stable leader modes {np.round(inside, 6).tolist()}",
        )
    )
    agents: list[AgentGains] = []
    notes: list[str] = []
    for idx, f in enumerate(scenario.followers):
        i = idx + 1
        if f.needs_model:
            raise DesignError(
                f"followers[{idx}] ({f.name}): the linear model of {f.fmu.path if f.fmu else '?'} "
                "is not identified yet (identify it first: bipform.orchestrator.plants.thirdparty)"
            )
        _check_given(idx, f, leader.h)
        assumption = _assumption_checks(i, f, S_v, law)
        for c in assumption:
            if not c.passed:
                raise DesignError(
                    f"agent {i} ({f.name}): {c.name} fails" + (f": {c.detail}" if c.detail else "")
                )
        checks += assumption
        try:
            K1 = _gain_k1(f, scenario.design.K1)
        except (np.linalg.LinAlgError, ValueError) as exc:
            raise DesignError(f"followers[{idx}] ({f.name}): K1 design failed: {exc}") from None
        X, U, res_eq = solve_regulator(f.A, f.B, f.C, f.D, S_v, C_v)
        K23 = U - K1 @ X
        h = leader.h
        K2 = np.asarray(f.K2, dtype=float) if f.K2 is not None else K23[:, :h]
        K3 = np.asarray(f.K3, dtype=float) if f.K3 is not None else K23[:, h:]
        if f.m > f.p:
            notes.append(
                f"agent {i}: m > p, the regulator equations have many solutions; minimum norm taken"
            )
        # Residual of (47) with the gains actually used (B_c = 0 and D_c = 0 of (46)).
        K23u = np.hstack([K2, K3])
        res47 = max(
            float(np.max(np.abs(X @ S_v - (f.A + f.B @ K1) @ X - f.B @ K23u))),
            float(np.max(np.abs((f.C + f.D @ K1) @ X + f.D @ K23u - C_v))),
        )
        checks.append(Check("regulator equations (15) residual", i, res_eq, 1e-8, res_eq < 1e-8))
        checks.append(Check("B_c, D_c of (46) with the gains used", i, res47, 1e-3, res47 < 1e-3))
        checks.append(_schur_check("rho(A + B K1)", i, f.A + f.B @ K1))
        if law == "output":
            try:
                Gamma = _gain_gamma(f, scenario.design.Gamma)
            except (np.linalg.LinAlgError, ValueError) as exc:
                raise DesignError(
                    f"followers[{idx}] ({f.name}): Gamma design failed: {exc}"
                ) from None
        else:
            Gamma = np.zeros((f.n, f.p)) if f.Gamma is None else np.asarray(f.Gamma, dtype=float)
        gamma = scenario.design.gamma if f.gamma is None else float(f.gamma)
        if law == "output":
            checks.append(_schur_check("rho(A - gamma Gamma C)", i, f.A - gamma * Gamma @ f.C))
        mu = float(graph.mu[idx]) if f.mu is None else float(f.mu)
        agents.append(
            AgentGains(
                i=i,
                name=f.name,
                K1=K1,
                K2=K2,
                K3=K3,
                X=X,
                U=U,
                Gamma=Gamma,
                gamma=gamma,
                mu=mu,
                d=float(graph.d[idx]),
                g=float(graph.g[idx]),
                regulator_residual=res47,
            )
        )

    mu_vec = np.array([a.mu for a in agents])
    muL = mu_vec[:, None] * graph.Lbar
    phis = np.linalg.eigvals(muL)
    FH = F @ H
    worst_phi = max(spectral_radius(leader.S - phi * FH) for phi in phis)
    checks.append(
        Check(
            "rho(S_r - phi F H) over eig(mu Lbar) (37)",
            None,
            worst_phi,
            1.0,
            worst_phi < SCHUR_MARGIN,
            f"{len(phis)} eigenvalues phi, |phi - 1| <= {float(np.max(np.abs(phis - 1))):.3g}",
        )
    )
    if scenario.N * leader.h <= 800:
        M = np.kron(np.eye(scenario.N), leader.S) - np.kron(muL, FH)
        checks.append(_schur_check("rho(I (x) S_r - mu Lbar (x) F H) (33)", None, M))
    else:
        notes.append(
            "observer error matrix (33) not formed (N h > 800): its spectrum is the union of "
            "eig(S_r - phi F H) over phi, which is checked"
        )
    for arr_owner in agents:
        for arr in (
            arr_owner.K1,
            arr_owner.K2,
            arr_owner.K3,
            arr_owner.X,
            arr_owner.U,
            arr_owner.Gamma,
        ):
            arr.setflags(write=False)
    return Design(
        law=law,
        graph=graph,
        F=F,
        H=H,
        agents=tuple(agents),
        checks=tuple(checks),
        phis=phis,
        notes=tuple(notes),
    )
