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
(specs/paper_notes.md: the Gershgorin argument alone does not).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from fractions import Fraction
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
    "RegulatorSolution",
    "EXACT_LIMIT",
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
    regulator_path: str = ""
    regulator_equations_residual: float = float("nan")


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
                    "regulator_path": a.regulator_path,
                    "regulator_equations_residual": a.regulator_equations_residual,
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


EXACT_LIMIT = 64
"""Decoupled blocks of the regulator equations up to this many unknowns are solved in exact
integer arithmetic (larger blocks: LU with iterative refinement on exact residuals)."""
REFINE_STEPS = 4

_Rows = list[dict[int, int]]


@dataclass(frozen=True)
class RegulatorSolution:
    """Solution (X, U) of the regulator equations (15) and how it was obtained.

    Attributes
    ----------
    X, U : (n, q) and (m, q) float arrays, q = h + p; correctly rounded on path ``"exact"``.
    residual : max-abs residual of (15) at the returned (rounded) X, U, evaluated exactly.
    path : ``"exact"`` (every decoupled block solved in exact arithmetic, rounded once),
        ``"refined"`` (a block above :data:`EXACT_LIMIT` unknowns: LU plus iterative
        refinement on exact residuals, rounded once) or ``"lstsq"`` (non-square or singular
        system: minimum-norm least squares).
    blocks : number of decoupled blocks the Kronecker system splits into (the connected
        components of its sparsity pattern).
    exact : the unrounded solution ``[vec X; vec U]`` as fractions (None on path ``"lstsq"``).
    """

    X: np.ndarray
    U: np.ndarray
    residual: float
    path: str
    blocks: int
    exact: tuple[Fraction, ...] | None = field(default=None, repr=False, compare=False)

    def feedforward(self, K1: np.ndarray) -> np.ndarray:
        """``[K2, K3] = U - K1 X`` (m, q), from the unrounded (X, U) and rounded once.

        Exact for the float ``K1`` given, so on path ``"exact"`` this is the correctly rounded
        value of ``U - K1 X`` (entries that are exactly zero are exact zeros). On path
        ``"lstsq"`` it is the float product.
        """
        K1 = np.asarray(K1, dtype=float)
        if self.exact is None:
            return self.U - K1 @ self.X
        n, q = self.X.shape
        m = self.U.shape[0]
        x = self.exact
        K1e = [[Fraction(float(v)) for v in row] for row in K1]
        out = np.empty((m, q))
        for i in range(m):
            for c in range(q):
                acc = x[n * q + c * m + i]
                for j in range(n):
                    if K1e[i][j] and x[c * n + j]:
                        acc -= K1e[i][j] * x[c * n + j]
                out[i, c] = float(acc)  # Fraction -> float rounds once, correctly
        return out


def _scaled_ints(mats: tuple[np.ndarray, ...]) -> tuple[list[list[list[int]]], int]:
    """Every entry of ``mats`` times ``2**T`` as an exact int, one T for all (dyadic floats)."""
    ratios = [[[float(v).as_integer_ratio() for v in row] for row in M] for M in mats]
    T = max((d.bit_length() - 1 for R in ratios for row in R for _, d in row), default=0)
    return [[[num << (T - d.bit_length() + 1) for num, d in row] for row in R] for R in ratios], T


def _regulator_rows(
    A: np.ndarray, B: np.ndarray, C: np.ndarray, D: np.ndarray, S_v: np.ndarray, C_v: np.ndarray
) -> tuple[_Rows, list[int], int]:
    """The equations (15) as exact integer sparse rows over ``vec X`` (column-major), ``vec U``.

    Row (r, c), r < n: ``sum_j X_rj S_jc - A_rj X_jc - B_rj U_jc = 0``; row (r, c), r < p:
    ``sum_j C_rj X_jc + D_rj U_jc = (C_v)_rc``. All inputs are scaled by one power of two, so
    every coefficient (e.g. ``S_cc - A_rr``) is an exact integer, never a rounded float.
    """
    n, m = B.shape
    p = C.shape[0]
    q = S_v.shape[0]
    (Ai, Bi, Ci, Di, Si, Cvi), T = _scaled_ints((A, B, C, D, S_v, C_v))
    rows: _Rows = []
    rhs: list[int] = []
    for c in range(q):
        for r in range(n):
            row: dict[int, int] = {}
            for j in range(q):
                if Si[j][c]:
                    row[j * n + r] = row.get(j * n + r, 0) + Si[j][c]
            for j in range(n):
                if Ai[r][j]:
                    row[c * n + j] = row.get(c * n + j, 0) - Ai[r][j]
            for j in range(m):
                if Bi[r][j]:
                    row[n * q + c * m + j] = -Bi[r][j]
            rows.append({k: v for k, v in row.items() if v})
            rhs.append(0)
        for r in range(p):
            row = {c * n + j: Ci[r][j] for j in range(n) if Ci[r][j]}
            row.update({n * q + c * m + j: Di[r][j] for j in range(m) if Di[r][j]})
            rows.append(row)
            rhs.append(Cvi[r][c])
    return rows, rhs, T


def _blocks(rows: _Rows, nvars: int) -> list[tuple[list[int], list[int]]]:
    """Connected components of the sparsity pattern: (equation indices, unknown indices)."""
    parent = list(range(nvars))

    def find(a: int) -> int:
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    for row in rows:
        keys = list(row)
        for k in keys[1:]:
            ra, rb = find(keys[0]), find(k)
            if ra != rb:
                parent[rb] = ra
    var: dict[int, list[int]] = {}
    for v in range(nvars):
        var.setdefault(find(v), []).append(v)
    eqs: dict[int, list[int]] = {root: [] for root in var}
    for e, row in enumerate(rows):
        if row:
            eqs[find(next(iter(row)))].append(e)
    return [(eqs[root], vs) for root, vs in var.items()]


def _bareiss(M: list[list[int]], b: list[int]) -> tuple[list[int], int] | None:
    """Exact solve of the square integer system ``M x = b`` (fraction-free elimination).

    Returns ``(N, det)`` with ``x = N / det`` exactly, or None when M is singular.
    """
    k = len(M)
    W = [row[:] + [bv] for row, bv in zip(M, b)]
    prev = 1
    for c in range(k):
        piv = next((r for r in range(c, k) if W[r][c]), None)
        if piv is None:
            return None
        W[c], W[piv] = W[piv], W[c]
        pc = W[c]
        for r in range(c + 1, k):
            wr = W[r]
            f = wr[c]
            for j in range(c + 1, k + 1):
                wr[j] = (wr[j] * pc[c] - f * pc[j]) // prev
            wr[c] = 0
        prev = pc[c]
    det = prev
    N = [0] * k
    for i in range(k - 1, -1, -1):
        acc = det * W[i][k] - sum(W[i][j] * N[j] for j in range(i + 1, k))
        N[i], rem = divmod(acc, W[i][i])
        if rem:  # Cramer: det * x_i is an integer; anything else is a bug
            raise ArithmeticError("fraction-free back substitution is not exact")
    return N, det


def _dense(rows: _Rows, vs: list[int]) -> list[list[int]]:
    pos = {v: t for t, v in enumerate(vs)}
    out = [[0] * len(vs) for _ in rows]
    for e, row in enumerate(rows):
        for key, val in row.items():
            out[e][pos[key]] = val
    return out


def _refine(rows: _Rows, rhs: list[int], vs: list[int]) -> list[Fraction]:
    """LU of a large block refined on exact residuals; the sum of corrections is kept exact."""
    Mi = _dense(rows, vs)
    scale = max(abs(v) for row in Mi for v in row)
    lu = sla.lu_factor(np.array([[v / scale for v in row] for row in Mi]))
    x = [Fraction(0)] * len(vs)
    for _ in range(REFINE_STEPS):
        res = [
            bv - sum((a * xv for a, xv in zip(row, x) if a), Fraction(0))
            for row, bv in zip(Mi, rhs)
        ]
        dx = sla.lu_solve(lu, np.array([float(r / scale) for r in res]))
        if not np.any(dx):
            break
        x = [xv + Fraction(float(d)) for xv, d in zip(x, dx)]
    return x


def _residual(rows: _Rows, rhs: list[int], T: int, x: np.ndarray) -> float:
    """Exact max-abs residual of (15) (rows scaled by ``2**T``) at the float vector ``x``."""
    (xs,), Tx = _scaled_ints((x.reshape(1, -1),))
    xi = xs[0]
    worst = max(
        (abs(sum(a * xi[k] for k, a in row.items()) - (bv << Tx)) for row, bv in zip(rows, rhs)),
        default=0,
    )
    return worst / (1 << (T + Tx))  # int / int rounds once, correctly


def _solve_blocks(
    rows: _Rows, rhs: list[int], blocks: list[tuple[list[int], list[int]]]
) -> tuple[list[Fraction], str] | None:
    """Unrounded solution block by block and the path; None if a block is non-square/singular."""
    if any(bv for row, bv in zip(rows, rhs) if not row):
        return None  # an equation 0 = b != 0
    x = [Fraction(0)] * sum(len(vs) for _, vs in blocks)
    path = "exact"
    for eqs, vs in blocks:
        if len(eqs) != len(vs):
            return None
        brows, brhs = [rows[e] for e in eqs], [rhs[e] for e in eqs]
        if len(vs) > EXACT_LIMIT:
            vals = _refine(brows, brhs, vs)
            path = "refined"
        else:
            sol = _bareiss(_dense(brows, vs), brhs)  # homogeneous blocks too: regular => 0
            if sol is None:
                return None
            vals = [Fraction(v, sol[1]) for v in sol[0]]
        for v, val in zip(vs, vals):
            x[v] = val
    return x, path


def solve_regulator(
    A: np.ndarray, B: np.ndarray, C: np.ndarray, D: np.ndarray, S_v: np.ndarray, C_v: np.ndarray
) -> RegulatorSolution:
    """Solve the output-regulation equations (15) for (X, U).

    ``X S_v = A X + B U`` and ``0 = C X + D U - C_v`` form, vectorised column-major, the
    Kronecker system ``[S_v^T (x) I - I (x) A, -I (x) B; I (x) C, I (x) D] [vec X; vec U] =
    [0; vec C_v]`` of ``(n + m) q`` unknowns, q = h + p. Its sparsity pattern splits into
    decoupled blocks (the p offset columns from the leader columns, and one block per axis
    when every matrix is ``kron(., I_2)``). For m = p every block is square and is solved
    exactly (integer fraction-free elimination of the inputs scaled to integers) and rounded
    once, so X and U are the correctly rounded solution and structural zeros are exact zeros;
    a block above :data:`EXACT_LIMIT` unknowns takes LU with iterative refinement on exact
    residuals. Non-square (m != p) or singular systems take minimum-norm least squares.

    Parameters
    ----------
    A, B, C, D : (n, n), (n, m), (p, n), (p, m) follower plant (5).
    S_v, C_v : (q, q), (p, q) exosystem of (11) (:func:`exosystem`).

    Returns
    -------
    RegulatorSolution: X (n, q), U (m, q), the exact residual at the rounded X, U, the path.
    """
    if not all(np.all(np.isfinite(M)) for M in (A, B, C, D, S_v, C_v)):
        raise DesignError(
            "regulator equations (15): A, B, C, D or the leader has non-finite entries"
        )
    n, m = B.shape
    q = S_v.shape[0]
    nvars = (n + m) * q
    rows, rhs, T = _regulator_rows(A, B, C, D, S_v, C_v)
    blocks = _blocks(rows, nvars)
    solved = _solve_blocks(rows, rhs, blocks) if m == C.shape[0] else None
    x, path = solved if solved is not None else (None, "lstsq")
    if x is None:
        M = np.zeros((len(rows), nvars))
        for e, row in enumerate(rows):
            for key, val in row.items():
                M[e, key] = val / (1 << T)
        xf, *_ = np.linalg.lstsq(M, np.array([bv / (1 << T) for bv in rhs]), rcond=None)
        path, exact = "lstsq", None
    else:
        xf = np.array([float(v) for v in x])  # Fraction -> float rounds once, correctly
        exact = tuple(x)
    X = xf[: n * q].reshape((n, q), order="F")
    U = xf[n * q :].reshape((m, q), order="F")
    return RegulatorSolution(
        X=X, U=U, residual=_residual(rows, rhs, T, xf), path=path, blocks=len(blocks), exact=exact
    )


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
    if A.size == 0:
        return np.zeros(0, dtype=complex)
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
    if f.n == 0:  # a static plant y = D u: no state to feed back
        return np.zeros((f.m, 0))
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
    if f.n == 0:  # a static plant: no state to estimate
        return np.zeros((0, f.p))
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
                f"followers[{idx}] ({f.name}): the linear model of its "
                f"{f.fmu.label if f.fmu else '?'} "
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
        reg = solve_regulator(f.A, f.B, f.C, f.D, S_v, C_v)
        X, U, res_eq = reg.X, reg.U, reg.residual
        K23 = reg.feedforward(K1)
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
            float(np.max(np.abs(X @ S_v - (f.A + f.B @ K1) @ X - f.B @ K23u), initial=0.0)),
            float(np.max(np.abs((f.C + f.D @ K1) @ X + f.D @ K23u - C_v), initial=0.0)),
        )
        checks.append(
            Check(
                "regulator equations (15) residual",
                i,
                res_eq,
                1e-8,
                res_eq < 1e-8,
                f"path {reg.path}, {reg.blocks} decoupled blocks",
            )
        )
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
                regulator_path=reg.path,
                regulator_equations_residual=res_eq,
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
