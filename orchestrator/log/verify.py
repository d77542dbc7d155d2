"""``bipform verify RUN.mcap``: check a recorded run against what the paper proves.

Only the log is read (:func:`~bipform.orchestrator.log.mcaplog.read_log`): the recorded signals,
the design in its metadata and the scenario embedded as an attachment. Each check has a name,
pass/fail, the measured figure and a detail line:

=================  ==========================================================================
integrity          the file's CRC-32s (data section in Data End, summary in the footer; chunk
                   and attachment CRCs as records are read) match, and every embedded
                   document (design, result stats, FMU records, numbers) parses.
completeness       every step 0..K-1 of every channel, no gap, no duplicate, sequence = k,
                   log_time = publish_time = k Ts, log time monotone; a truncated file is
                   "complete up to step k". K = ``bipform.result`` completed, else run steps.
run_status         the run ended "ok" after all its planned steps.
certificate        the design's certificate (Theorem 1/2) passed; figure: slowest mode.
formation          max_i |e_i(K-1)| < tol, and the decay rate fitted to log max_i |e_i(k)|
                   over the decaying part is <= slowest mode + margin (or already round-off).
                   The margin (default 0.1) is needed: repeated, defective modes (the paper's
                   acyclic graph makes mu Lbar = I + nilpotent) add a factor k^q, so a finite
                   window decays at about rho (1 + q / k): 0.63 measured for rho = 0.574.
bipartite_signs    y_i - delta_i -> d_i y_r: the least-squares factor c_i of y_i - delta_i on
                   y_r over the last quarter of the run is d_i (group V1: +1, V2: -1).
observer           max_i |eta_i - d_i r| at the last step < tol (Lemma 5 / (33)).
estimator          max_i |xhat_i - x_i| at the last step < tol (law (50); skipped for (16)).
consistency        u_i(k) = K1 x_i (or xhat_i) + K2 eta_i + K3 delta_i (affine plants: u_i - u_op
                   and delta_i - y_op, the deviations), eta_i(k+1) from the
                   recorded eta_j(k) on the signed links (design Lbar, d, g), and for law (50)
                   xhat_i(k+1): recorded data and the log's gains, relative residual <= 1e-12.
derived_signals    recorded e_i, y_r and max_error equal their definitions from y_i and r.
plant_model        x_i(k+1) = A x + B u, y_i = C x + D u, r(k+1) = S_r r (embedded scenario).
design             the design in the metadata equals a fresh design of the embedded scenario.
replay             the reference simulation with the log's gains reproduces every recorded
                   signal (relative 1e-9).
hashes             the spec attachment and every FMU model description match their recorded
                   SHA-256; an .fmu file found at its recorded path or next to the log is
                   hashed again.
transport          rejected / late / duplicate counts of the run's transport; fails if a
                   rejected message was used.
authentic          with the run's key (``--key FILE``): every seal of the log verifies (the
                   HMAC chain of ``seal.py`` over every record, in order), nothing follows the
                   last seal, and a complete file ends with the final seal; a truncated file
                   is "authentic up to step k". Without a key: skipped, "unchecked".
=================  ==========================================================================

Relative residuals are taken against the sum of the absolute values of the terms (the
floating-point error bound), so cancellation near convergence does not inflate them.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import math
import os
import sys
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ...agents.control.design import AgentGains, Design
from ...agents.control.design import design as make_design
from ...agents.control.graph import SignedGraph
from ...agents.control.refsim import simulate
from ...argtypes import nonnegative_float, positive_float
from ..observers import FORMATION_TOL, THIRDPARTY_TOL
from .mcaplog import LogData, LogError, expected_topics, read_log
from .seal import check_seals, log_key

__all__ = [
    "Check",
    "Report",
    "verify_log",
    "verify_data",
    "verify_main",
    "design_from_json",
    "decay_rate",
    "CHECK_NAMES",
]

CHECK_NAMES = (
    "integrity",
    "completeness",
    "run_status",
    "certificate",
    "formation",
    "bipartite_signs",
    "observer",
    "estimator",
    "consistency",
    "derived_signals",
    "plant_model",
    "design",
    "replay",
    "hashes",
    "transport",
    "authentic",
)
EPS = float(np.finfo(float).eps)


@dataclass(frozen=True)
class Check:
    """One verified property: ``figure`` is the measured number in words, ``value`` raw,
    ``extra`` further named figures (formation: rate, window, slowest_mode, bound)."""

    name: str
    passed: bool
    figure: str
    detail: str = ""
    value: float | None = None
    skipped: bool = False
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def status(self) -> str:
        return "skip" if self.skipped else ("pass" if self.passed else "FAIL")


@dataclass
class Report:
    """All checks of one log. ``complete_up_to`` = last step k with 0..k complete (-1: none)."""

    path: str
    checks: list[Check]
    complete_up_to: int
    steps_expected: int
    truncated: bool
    run: dict[str, Any] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return all(c.passed for c in self.checks)

    @property
    def failed(self) -> list[str]:
        return [c.name for c in self.checks if not c.passed]

    def __getitem__(self, name: str) -> Check:
        for c in self.checks:
            if c.name == name:
                return c
        raise KeyError(f"no check named {name!r} (checks: {', '.join(CHECK_NAMES)})")

    def to_json(self) -> dict[str, Any]:
        return {
            "path": self.path,
            "ok": self.ok,
            "failed": self.failed,
            "complete_up_to": self.complete_up_to,
            "steps_expected": self.steps_expected,
            "truncated": self.truncated,
            "run": self.run,
            "checks": [
                {
                    **asdict(c),
                    "value": _json_float(c.value),
                    "extra": {
                        k: _json_float(v) if isinstance(v, float) else v for k, v in c.extra.items()
                    },
                    "status": c.status,
                }
                for c in self.checks
            ],
        }

    def table(self) -> str:
        r = self.run
        law = {"state": "(16) state feedback", "output": "(50) output feedback"}.get(
            str(r.get("law")), str(r.get("law"))
        )
        lines = [
            f"{self.path}: run {r.get('run_id', '?')}, law {law}, {r.get('N', '?')} agents, "
            f"{self.steps_expected} steps, transport {r.get('transport', '?')}",
        ]
        wn = max(len(c.name) for c in self.checks)
        wf = min(48, max(len(c.figure) for c in self.checks))
        lines.append(f"  {'check':<{wn}}  {'result':<6}  {'figure':<{wf}}  detail")
        for c in self.checks:
            lines.append(f"  {c.name:<{wn}}  {c.status:<6}  {c.figure:<{wf}}  {c.detail}".rstrip())
        if self.ok:
            lines.append(f"verdict: PASS ({len(self.checks)} checks)")
        else:
            lines.append("verdict: FAIL (" + ", ".join(self.failed) + ")")
        return "\n".join(lines)


def _json_float(v: float | None) -> float | str | None:
    if v is None or math.isfinite(v):
        return v
    return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf")


# --------------------------------------------------------------------------- design I/O


def _mat(v: Any, rows: int | None = None, cols: int = 0) -> np.ndarray:
    a = np.array(v, dtype=float)
    if a.ndim == 1 and rows is not None:
        # an empty matrix (a static plant: K1 (m, 0), Gamma (0, p)) needs its column count
        a = a.reshape(rows, cols) if a.size == 0 else a.reshape(rows, -1)
    if a.ndim < 2:
        a = a.reshape(1, -1) if a.ndim == 1 else a.reshape(1, 1)
    return a


def design_from_json(obj: dict[str, Any]) -> Design:
    """A :class:`Design` holding the gains of ``Design.to_json()`` (X, U, checks not kept)."""
    gj = obj["graph"]
    Lbar = np.array(gj["Lbar"], dtype=float)
    N = Lbar.shape[0]
    g = np.array(gj["g"], dtype=float)
    d = np.array(gj["d"], dtype=float)
    A = -(Lbar - np.diag(np.diag(Lbar)))
    Ls = Lbar - np.diag(g)
    in_links = tuple(
        tuple((j + 1, float(A[i, j])) for j in range(N) if A[i, j] != 0.0) for i in range(N)
    )
    groups = (
        tuple([0] + [i + 1 for i in range(N) if d[i] > 0]),
        tuple(i + 1 for i in range(N) if d[i] < 0),
    )
    graph = SignedGraph(
        N=N,
        A=A,
        g=g,
        d=d,
        Ls=Ls,
        Lbar=Lbar,
        mu=np.array(gj["mu"], dtype=float),
        in_links=in_links,
        groups=groups,
    )
    agents = []
    for a in obj["agents"]:
        K1 = _mat(a["K1"])
        agents.append(
            AgentGains(
                i=int(a["i"]),
                name=str(a["name"]),
                K1=K1,
                K2=_mat(a["K2"], K1.shape[0]),
                K3=_mat(a["K3"], K1.shape[0]),
                X=np.zeros((0, 0)),
                U=np.zeros((0, 0)),
                Gamma=_mat(a["Gamma"], K1.shape[1], np.shape(a["K3"])[-1]),
                gamma=float(a["gamma"]),
                mu=float(a["mu"]),
                d=float(a["d"]),
                g=float(a["g"]),
                regulator_residual=float(a.get("regulator_residual", 0.0)),
            )
        )
    phis = np.array([complex(re, im) for re, im in obj.get("phis", [])])
    return Design(
        law=obj["law"],
        graph=graph,
        F=_mat(obj["F"]),
        H=_mat(obj["H"]),
        agents=tuple(agents),
        checks=(),
        phis=phis,
    )


# ---------------------------------------------------------------------------- numerics


def decay_rate(m: np.ndarray, floor: float) -> tuple[float | None, tuple[int, int] | None]:
    """Per-step decay factor of the sequence ``m`` (> 0) fitted on its decaying part.

    The fit is a least-squares line through ``log`` of the upper envelope
    ``env(k) = max_{j >= k} m(j)`` (oscillating modes make ``m`` itself dip), on the window
    from where ``log env`` is half-way between its peak and the last value above
    ``10 * floor`` (round-off) down to that last value. A sequence that does not decay is
    fitted whole (its growth rate). Returns (rate, (k_start, k_end)) or (None, None) when
    there is nothing to fit (the sequence starts at round-off).
    """
    m = np.asarray(m, dtype=float)
    ok = np.isfinite(m) & (m > 0)
    idx = np.flatnonzero(ok)
    if idx.size < 2:
        return None, None
    vals = m[idx]
    thr = 10.0 * floor
    p = int(np.argmax(vals))
    if vals[p] <= thr:
        return None, None
    env = np.maximum.accumulate(vals[::-1])[::-1]
    above = np.flatnonzero(env > thr)
    e = int(above[-1])
    if e - p < 3:  # no decaying part (growing, or too short): fit everything
        sel = np.arange(idx.size)
        y = np.log(vals)
    else:
        lo, hi = math.log(env[e]), math.log(env[p])
        mid = 0.5 * (lo + hi)
        s = p + int(np.flatnonzero(np.log(env[p : e + 1]) <= mid)[0])
        if e - s < 2:
            s = p
        sel = np.arange(s, e + 1)
        y = np.log(env)
    slope = np.polyfit(idx[sel].astype(float), y[sel], 1)[0]
    return float(math.exp(slope)), (int(idx[sel[0]]), int(idx[sel[-1]]))


def _rel_residual(diff: np.ndarray, scale: np.ndarray) -> np.ndarray:
    return np.abs(diff) / (np.abs(scale) + 1e-300)


@dataclass
class _Worst:
    """Track the largest residual and where it occurred."""

    value: float = 0.0
    where: str = ""
    evaluated: int = 0
    skipped: int = 0

    def update(self, res: np.ndarray, label: str, valid: np.ndarray, offset: int = 0) -> None:
        """res: (K, dim) residuals; valid: (K,) usable steps; ``label`` formats ``{k}``
        (the row index + ``offset``: 1 for residuals of step k + 1 stored at row k)."""
        self.skipped += int((~valid).sum())
        if not valid.any() or res.size == 0:  # nothing to compare (a static plant's xhat)
            return
        r = np.where(valid[:, None], res, 0.0)
        r = np.where(np.isnan(r), np.inf, r)
        self.evaluated += int(valid.sum())
        flat = int(np.argmax(r))
        k = flat // r.shape[1] if r.shape[1] else 0
        v = float(r.reshape(-1)[flat]) if r.size else 0.0
        if v > self.value or (not self.where and v >= self.value):
            self.value, self.where = v, label.format(k=k + offset)


def _finite_rows(*arrs: np.ndarray) -> np.ndarray:
    """(K,) True where every array's row is fully finite (missing steps are NaN)."""
    ok = np.ones(arrs[0].shape[0], dtype=bool)
    for a in arrs:
        ok &= np.isfinite(a.reshape(a.shape[0], -1)).all(axis=1)
    return ok


# ------------------------------------------------------------------------------ context


class _Ctx:
    """Everything the checks share: the log, arrays by step, the scenario, the gains."""

    def __init__(
        self,
        log: LogData,
        tol: float,
        rate_margin: float,
        rel: float,
        law_tol: float,
        tol_thirdparty: float = THIRDPARTY_TOL,
        secret: bytes | None = None,
    ) -> None:
        self.log = log
        self.secret = secret
        self.tol = tol
        self.tol_thirdparty = tol_thirdparty
        self.rate_margin = rate_margin
        self.rel = rel
        self.law_tol = law_tol
        self.N = log.N
        self.law = log.law
        self.K = max(log.steps_seen, 0)
        self.Kexp = log.steps_expected
        self.Kc = log.complete_steps()
        self.design_json = log.design
        self._scenario: Any = None
        self._scenario_error: str | None = None
        self._dsg: Design | None = None
        self._sig: dict[tuple[int, str], np.ndarray] = {}
        self._mask: dict[tuple[int, str], np.ndarray] = {}

    # signals --------------------------------------------------------------------------
    def _load(self, key: tuple[int, str], topic: str) -> np.ndarray:
        if key not in self._sig:
            ch = self.log.channels.get(topic)
            if ch is None:
                self._sig[key] = np.full((self.K, 0), np.nan)
                self._mask[key] = np.zeros(self.K, dtype=bool)
            else:
                self._sig[key] = ch.series(self.K)
                self._mask[key] = ch.present(self.K)
        return self._sig[key]

    def sig(self, i: int, s: str) -> np.ndarray:
        """(K, size) recorded values of agent i's signal s by step (NaN where missing)."""
        return self._load((i, s), f"/agent/{i}/{s}")

    def leader(self, s: str) -> np.ndarray:
        return self._load((0, s), f"/leader/{s}")

    def has(self, i: int, s: str) -> np.ndarray:
        """(K,) which steps of agent i's (i = 0: leader's) signal s were recorded."""
        if i == 0:
            self.leader(s)
        else:
            self.sig(i, s)
        return self._mask[(i, s)]

    def max_error(self) -> np.ndarray:
        ch = self.log.channels.get("/formation/max_error")
        return ch.series(self.K)[:, 0] if ch is not None and ch.size else np.full(self.K, np.nan)

    def last_step(self, keys: Sequence[tuple[int, str]]) -> int | None:
        """Largest k recorded in every one of the signals ``keys`` ((i, s); i = 0: leader)."""
        present = np.ones(self.K, dtype=bool)
        for i, s in keys:
            present &= self.has(i, s)
        idx = np.flatnonzero(present)
        return int(idx[-1]) if idx.size else None

    # model ----------------------------------------------------------------------------
    @property
    def scenario(self):
        if self._scenario is None and self._scenario_error is None:
            try:
                self._scenario = self.log.scenario()
            except Exception as exc:  # noqa: BLE001 - reported by the checks that need it
                self._scenario_error = str(exc)
        if self._scenario is None:
            raise _Unavailable(f"no usable embedded scenario: {self._scenario_error}")
        return self._scenario

    @property
    def dsg(self) -> Design:
        if self._dsg is None:
            if self.design_json is None:
                raise _Unavailable("the log has no bipform.design metadata")
            self._dsg = design_from_json(self.design_json)
        return self._dsg

    @property
    def d(self) -> np.ndarray:
        return self.dsg.graph.d

    def delta(self, i: int) -> np.ndarray:
        return np.asarray(self.scenario.followers[i - 1].delta, dtype=float)

    @property
    def third_party(self) -> set[int]:
        """Agents whose plant is a third-party FMU: no recorded state, no exact model."""
        try:
            return {i for i, f in enumerate(self.scenario.followers, 1) if f.fmu is not None}
        except _Unavailable:
            return set()

    def own(self) -> list[int]:
        tp = self.third_party
        return [i for i in range(1, self.N + 1) if i not in tp]

    def tol_of(self, i: int) -> float:
        return self.tol_thirdparty if i in self.third_party else self.tol


class _Unavailable(Exception):
    """A check cannot run because the log lacks what it needs (the check fails)."""


# ------------------------------------------------------------------------------- checks


def _check_completeness(c: _Ctx) -> Check:
    log = c.log
    topics = expected_topics(c.N, c.law)
    Kexp = c.Kexp
    Tns = log.Ts_ns
    problems: list[str] = []
    missing_topics = [t for t in topics if t not in log.channels]
    if missing_topics:
        problems.append(
            f"missing channels {missing_topics[:4]}"
            + (f" (+{len(missing_topics) - 4})" if len(missing_topics) > 4 else "")
        )
    gaps = dups = bad_time = bad_seq = extra = 0
    first: list[str] = []
    for t in topics:
        ch = log.channels.get(t)
        if ch is None:
            continue
        ks = ch.steps
        uniq, counts = np.unique(ks, return_counts=True)
        nd = int((counts > 1).sum())
        if nd:
            dups += nd
            first.append(f"{t}: step {int(uniq[counts > 1][0])} twice")
        want = np.arange(Kexp)
        miss = np.setdiff1d(want, uniq)
        if miss.size:
            gaps += int(miss.size)
            if not log.truncated or miss[0] < c.Kc:
                first.append(f"{t}: step {int(miss[0])} missing")
        ex = int((uniq >= Kexp).sum() + (uniq < 0).sum())
        if ex:
            extra += ex
            first.append(f"{t}: {ex} steps beyond the {Kexp} completed")
        if ks.size:
            bt = (ch.log_times != ks * Tns) | (ch.publish_times != ch.log_times)
            if bt.any():
                bad_time += int(bt.sum())
                j = int(np.flatnonzero(bt)[0])
                first.append(
                    f"{t}: step {int(ks[j])} log time {int(ch.log_times[j])} ns, "
                    f"expected {int(ks[j]) * Tns}"
                )
            bs = ch.sequences != ks
            if bs.any():
                bad_seq += int(bs.sum())
                j = int(np.flatnonzero(bs)[0])
                first.append(f"{t}: sequence {int(ch.sequences[j])} on step {int(ks[j])}")
    unexpected = sorted(set(log.channels) - set(topics))
    if not log.log_time_order_ok:
        problems.append(f"log time not monotone ({log.first_disorder})")
    for name, n in (
        ("gaps", gaps),
        ("duplicates", dups),
        ("bad times", bad_time),
        ("bad sequence numbers", bad_seq),
        ("extra steps", extra),
    ):
        if n and not (name == "gaps" and log.truncated and not dups):
            problems.append(f"{n} {name}")
    if log.truncated:
        problems.insert(
            0,
            "log truncated: "
            + "; ".join(log.problems or ["no footer"])
            + f" (bipform recover {log.path} --out FIXED.mcap rewrites its readable part "
            "as a complete, indexed log)",
        )
    elif log.problems:
        problems.insert(0, "unreadable records: " + "; ".join(log.problems[:3]))
    up_to = c.Kc - 1
    passed = not problems and c.Kc >= Kexp and not missing_topics
    if log.truncated or c.Kc < Kexp:
        figure = f"complete up to step {up_to} ({c.Kc}/{Kexp} steps)"
    else:
        figure = f"{c.Kc}/{Kexp} steps x {len(topics)} channels"
    detail = "; ".join(problems + first[:3])
    if unexpected:
        detail += ("; " if detail else "") + f"unexpected channels {unexpected[:3]}"
    return Check("completeness", passed, figure, detail, value=float(c.Kc))


def _check_run_status(c: _Ctx) -> Check:
    res = c.log.result
    planned = int(c.log.run.get("steps", c.Kexp))
    if res is None:
        return Check(
            "run_status",
            False,
            "no result record",
            "the run did not finish its log (killed or still running)",
        )
    status = res.get("status")
    done = res.get("completed")
    figure = f"{status}, {done}/{planned} steps"
    detail = res.get("error") or ""
    logged = res.get("logged_steps")
    if logged is not None and done is not None and logged != done:
        detail = (detail + "; " if detail else "") + f"{logged} steps logged, {done} completed"
    passed = status == "ok" and done == planned and (logged is None or logged == done)
    return Check("run_status", passed, figure, detail, value=None if done is None else float(done))


def _check_certificate(c: _Ctx) -> Check:
    dj = c.design_json
    if dj is None:
        return Check("certificate", False, "no design metadata")
    bad = [ch for ch in dj.get("checks", []) if not ch.get("passed")]
    forced = c.log.run.get("forced")
    figure = f"slowest mode {dj.get('slowest_mode', float('nan')):.6g}"
    detail = "; ".join(
        f"{'agent ' + str(ch['agent']) if ch.get('agent') is not None else 'graph'}: "
        f"{ch['name']} = {ch['value']:.6g}"
        for ch in bad[:4]
    )
    if forced:
        detail = "forced run; " + detail
    return Check(
        "certificate",
        bool(dj.get("ok")) and not bad,
        figure,
        detail,
        value=float(dj.get("slowest_mode", float("nan"))),
    )


def _output_scale(c: _Ctx) -> float:
    ys = [np.nanmax(np.abs(c.sig(i, "y")), initial=0.0) for i in range(1, c.N + 1)]
    ys = [v for v in ys if math.isfinite(v)]
    return max([1.0, *ys])


def _check_formation(c: _Ctx) -> Check:
    k = c.last_step([(i, "e") for i in range(1, c.N + 1)])
    if k is None:
        return Check("formation", False, "no formation error recorded")
    tp = sorted(c.third_party)
    tp_fail = []
    tp_final: dict[int, float] = {}
    for i in tp:
        e = c.sig(i, "e")
        v = float(np.max(np.abs(e[k]))) if e.shape[1] else 0.0
        tp_final[i] = v
        if not (math.isfinite(v) and v < c.tol_thirdparty):
            tp_fail.append((i, v))
    own = c.own() or list(range(1, c.N + 1))
    only_tp = not c.own()
    es = [c.sig(i, "e") for i in own]
    with np.errstate(invalid="ignore"):
        m = np.full(c.K, np.nan)
        for e in es:
            mi = np.max(np.abs(e), axis=1) if e.shape[1] else np.zeros(c.K)
            m = np.where(np.isnan(m), mi, np.where(np.isnan(mi), m, np.maximum(m, mi)))
    final = float(m[k])
    slow = float(c.design_json.get("slowest_mode", float("nan"))) if c.design_json else math.nan
    floor = 1e3 * EPS * _output_scale(c)
    rate, window = decay_rate(m[: k + 1], floor)
    bound = slow + c.rate_margin
    # every agent third-party: the figure is theirs, judged by --tol-thirdparty (not --tol)
    conv = math.isfinite(final) and final < (c.tol_thirdparty if only_tp else c.tol)
    if rate is None:
        rate_ok = True
        rate_txt = "at round-off from the start"
    else:
        assert window is not None
        rate_ok = math.isfinite(slow) and rate <= bound
        rate_txt = f"decay rate {rate:.4g}/step over k = {window[0]}..{window[1]}"
    figure = f"max|e(k={k})| = {final:.3g}"
    detail = f"{rate_txt}; slowest mode {slow:.4g} (+ margin {c.rate_margin:g}); tol {c.tol:g}"
    if tp:
        where = "all agents: the figure" if only_tp else "not in the figure"
        detail += (
            f"; third-party agents {tp} ({where}): tol {c.tol_thirdparty:g}, max|e_i| "
            + ", ".join(f"{i}: {v:.3g}" for i, v in tp_final.items())
            + (f", FAIL {[(i, round(v, 4)) for i, v in tp_fail]}" if tp_fail else ", pass")
        )
    if not conv:
        detail = (
            f"not converged: {final:.3g} >= tol {c.tol_thirdparty if only_tp else c.tol:g}; "
            + detail
        )
    elif not rate_ok:
        detail = f"decays slower than the certificate: {rate:.4g} > {bound:.4g}; " + detail
    extra = {
        "rate": rate,
        "window": list(window) if window else None,
        "slowest_mode": slow,
        "bound": bound,
        "final_step": k,
        "third_party": {str(i): _json_float(v) for i, v in tp_final.items()},
        "tol": c.tol,
        "tol_thirdparty": c.tol_thirdparty,
    }
    return Check(
        "formation", conv and rate_ok and not tp_fail, figure, detail, value=final, extra=extra
    )


def _coef_tol(c: _Ctx, i: int) -> float:
    """How far c_i may be from d_i: 0.05, or --tol-thirdparty for a third-party plant."""
    return max(0.05, c.tol_thirdparty if i in c.third_party else 0.0)


def _check_bipartite(c: _Ctx) -> Check:
    d = c.d
    yr = c.leader("y_r")
    if yr.shape[1] == 0:
        r = c.leader("r")
        yr = r @ np.asarray(c.scenario.leader.C).T
    ys = [c.sig(i, "y") for i in range(1, c.N + 1)]
    k = c.last_step([(i, "y") for i in range(1, c.N + 1)] + [(0, "r")])
    if k is None:
        return Check("bipartite_signs", False, "no outputs recorded")
    k0 = max(0, (k + 1) * 3 // 4)
    coef = []
    for i in range(1, c.N + 1):
        z = ys[i - 1][k0 : k + 1] - c.delta(i)[None, :]
        w = yr[k0 : k + 1]
        ok = np.isfinite(z).all(axis=1) & np.isfinite(w).all(axis=1)
        den = float(np.sum(w[ok] ** 2))
        coef.append(float(np.sum(z[ok] * w[ok]) / den) if den > 0 else math.nan)
    coef_a = np.array(coef)
    if not np.isfinite(coef_a).any():
        return Check(
            "bipartite_signs", True, "y_r = 0: signs undetermined", f"steps {k0}..{k}", skipped=True
        )
    wrong = [
        i + 1
        for i in range(c.N)
        if not (
            abs(coef_a[i] - d[i]) <= max(0.05, c.tol_thirdparty if i + 1 in c.third_party else 0)
        )
    ]
    sign = "".join("+" if v > 0 else ("-" if v < 0 else "?") for v in np.nan_to_num(coef_a))
    want = "".join("+" if v > 0 else "-" for v in d)
    g1 = [i + 1 for i in range(c.N) if d[i] > 0]
    g2 = [i + 1 for i in range(c.N) if d[i] < 0]
    figure = f"signs {sign} (d: {want})"
    detail = (
        f"V1 = {{0, {', '.join(map(str, g1))}}}, V2 = {{{', '.join(map(str, g2))}}}; "
        f"c_i over k = {k0}..{k}: " + ", ".join(f"{v:.4g}" for v in coef_a)
    )
    if wrong:
        detail = f"agents {wrong} do not track d_i y_r; " + detail
    err = float(np.nanmax(np.abs(coef_a - d))) if np.isfinite(coef_a).any() else math.nan
    return Check("bipartite_signs", not wrong, figure, detail, value=err)


def _final_gap(
    c: _Ctx, name: str, keys: list[tuple[int, str]], pairs: list[tuple[np.ndarray, np.ndarray]]
) -> Check:
    k = c.last_step(keys)
    if k is None:
        return Check(name, False, "nothing recorded")
    with np.errstate(invalid="ignore", over="ignore"):
        gaps = [float(np.max(np.abs(a[k] - b[k]))) if a.shape[1] else 0.0 for a, b in pairs]
    gaps = [math.inf if math.isnan(v) else v for v in gaps]
    worst = max(gaps)
    agent = int(np.argmax(gaps)) + 1
    passed = math.isfinite(worst) and worst < c.tol
    return Check(
        name,
        passed,
        f"{name} error at k={k}: {worst:.3g}",
        f"worst agent {agent}; tol {c.tol:g}",
        value=worst,
    )


def _check_observer(c: _Ctx) -> Check:
    r = c.leader("r")
    d = c.d
    keys = [(i, "eta") for i in range(1, c.N + 1)] + [(0, "r")]
    pairs = [(c.sig(i, "eta"), d[i - 1] * r) for i in range(1, c.N + 1)]
    return _final_gap(c, "observer", keys, pairs)


def _check_estimator(c: _Ctx) -> Check:
    if c.law != "output":
        return Check("estimator", True, "law (16): no estimator", skipped=True)
    own = c.own()
    if not own:
        return Check("estimator", True, "third-party plants only: no recorded state", skipped=True)
    keys = [(i, s) for i in own for s in ("xhat", "x")]
    pairs = [(c.sig(i, "xhat"), c.sig(i, "x")) for i in own]
    chk = _final_gap(c, "estimator", keys, pairs)
    if c.third_party:
        note = f"; third-party agents {sorted(c.third_party)} have no recorded state"
        chk = dataclasses.replace(chk, detail=chk.detail + note)
    return chk


def _abs(M: np.ndarray) -> np.ndarray:
    return np.abs(np.asarray(M, dtype=float))


def _check_consistency(c: _Ctx) -> Check:
    dsg = c.dsg
    sc = c.scenario
    N, K = c.N, c.K
    S = np.asarray(sc.leader.S, dtype=float)
    FH = dsg.F @ dsg.H
    Lbar = dsg.graph.Lbar
    gd = dsg.graph.g * dsg.graph.d
    mu = np.array([a.mu for a in dsg.agents])
    law = c.law
    held = _held_values(c)
    wu, we, wx = _Worst(), _Worst(), _Worst()
    with np.errstate(all="ignore"):
        # u_i(k) = K1 x_i (xhat_i) + K2 eta_i + K3 delta_i  (16)/(50)
        for a in dsg.agents:
            i = a.i
            xm = c.sig(i, "xhat" if law == "output" else "x")
            eta = c.sig(i, "eta")
            u = c.sig(i, "u")
            dl = c.delta(i)
            f = sc.followers[i - 1]
            if f.affine:  # u = u_op + K1 x + K2 eta + K3 (delta - y_op): deviations
                dl = dl - f.y_offset
                u = u - f.u_offset[None, :]
            pred = xm @ a.K1.T + eta @ a.K2.T + (a.K3 @ dl)[None, :]
            scale = _abs(xm) @ _abs(a.K1).T + _abs(eta) @ _abs(a.K2).T + (_abs(a.K3) @ _abs(dl))
            valid = _finite_rows(xm, eta, u)
            wu.update(_rel_residual(u - pred, scale), f"u of agent {i} at k={{k}}", valid)
        # eta_i(k+1) = S eta_i(k) - mu_i F H xi_i(k), xi = Lbar eta - g d r  (16)
        if K >= 2:
            eta = np.stack([c.sig(i, "eta") for i in range(1, N + 1)], axis=1)  # (K, N, h)
            r = c.leader("r")
            # Missing data (NaN) must not leak into other agents' rows through 0 * NaN: zero it
            # here; the validity masks below skip every step that needs it.
            eta_v = np.where(np.isfinite(eta), eta, 0.0)
            r_v = np.where(np.isfinite(r), r, 0.0)
            xi = np.einsum("ij,kjh->kih", Lbar, eta_v) - gd[None, :, None] * r_v[:, None, :]
            xi_s = (
                np.einsum("ij,kjh->kih", _abs(Lbar), np.abs(eta_v))
                + np.abs(gd)[None, :, None] * np.abs(r_v)[:, None, :]
            )
            # a hold-last link j -> i that held at step k used eta_j(k') (k' < k), not the
            # recorded eta_j(k): the log's stats name both steps (protocol.md section 10)
            for i, j, k, kp in held:
                if 1 <= i <= N and 1 <= j <= N and 0 <= kp < k < K:
                    a_ij = Lbar[i - 1, j - 1]
                    xi[k, i - 1] += a_ij * (eta_v[kp, j - 1] - eta_v[k, j - 1])
                    xi_s[k, i - 1] += abs(a_ij) * np.abs(eta_v[kp, j - 1])
            pred = eta @ S.T - mu[None, :, None] * (xi @ FH.T)
            scale = np.abs(eta) @ _abs(S).T + mu[None, :, None] * (xi_s @ _abs(FH).T)
            for idx in range(N):
                nb = [j for j in range(N) if Lbar[idx, j] != 0.0 or j == idx]
                valid = _finite_rows(eta[:-1, nb], eta[1:, idx])
                if gd[idx] != 0.0:
                    valid &= _finite_rows(r[:-1])
                res = _rel_residual(eta[1:, idx] - pred[:-1, idx], scale[:-1, idx])
                we.update(res, f"eta of agent {idx + 1} at k={{k}}", valid, 1)
        # xhat_i(k+1) = A xhat + B u - gamma Gamma (C xhat + D u - y)  (50)
        if law == "output" and K >= 2:
            for a, f in zip(dsg.agents, sc.followers, strict=True):
                i = a.i
                xh, u, y = c.sig(i, "xhat"), c.sig(i, "u"), c.sig(i, "y")
                if f.affine:  # the observer of an affine plant works in deviations
                    u = u - f.u_offset[None, :]
                    y = y - f.y_offset[None, :]
                gG = a.gamma * a.Gamma
                yt = xh @ f.C.T + u @ f.D.T - y
                pred = xh @ f.A.T + u @ f.B.T - yt @ gG.T
                yts = _abs(xh) @ _abs(f.C).T + _abs(u) @ _abs(f.D).T + np.abs(y)
                scale = _abs(xh) @ _abs(f.A).T + _abs(u) @ _abs(f.B).T + yts @ _abs(gG).T
                valid = _finite_rows(xh[:-1], u[:-1], y[:-1], xh[1:])
                wx.update(
                    _rel_residual(xh[1:] - pred[:-1], scale[:-1]),
                    f"xhat of agent {i} at k={{k}}",
                    valid,
                    1,
                )
    parts = [("u", wu), ("eta", we)] + ([("xhat", wx)] if law == "output" else [])
    worst = max(parts, key=lambda p: p[1].value)
    passed = all(w.value <= c.law_tol for _, w in parts) and wu.evaluated > 0
    figure = ", ".join(f"{n} {w.value:.2g}" for n, w in parts)
    detail = f"max relative residual (tol {c.law_tol:g})"
    if not passed:
        detail = f"worst: {worst[1].where} ({worst[1].value:.3g}); " + detail
    skipped = sum(w.skipped for _, w in parts)
    if skipped:
        detail += f"; {skipped} step checks skipped (missing data)"
    if held:
        by_link: dict[tuple[int, int], list[int]] = {}
        for i, j, k, _ in held:
            by_link.setdefault((j, i), []).append(k)
        detail += "; held eta_j (hold-last, from the stats): " + ", ".join(
            f"link {j} -> {i} at k = {', '.join(map(str, ks[:10]))}"
            + (" ..." if len(ks) > 10 else "")
            for (j, i), ks in sorted(by_link.items())
        )
    return Check("consistency", passed, figure, detail, value=worst[1].value)


def _held_values(c: _Ctx) -> list[tuple[int, int, int, int]]:
    """(i, j, k, k') of every step k at which agent i used eta_j(k') instead of eta_j(k): the
    ``links`` of the result's stats (hold-last link policies)."""
    res = c.log.result or {}
    links = (res.get("stats") or {}).get("links")
    out: list[tuple[int, int, int, int]] = []
    if not isinstance(links, dict):
        return out
    for v in links.values():
        if not isinstance(v, dict):
            continue
        try:
            i, j = int(v["to"]), int(v["from"])
            out += [(i, j, int(k), int(kp)) for k, kp in zip(v["steps"], v["used"], strict=True)]
        except (KeyError, TypeError, ValueError):
            continue
    return out


def _check_derived(c: _Ctx) -> Check:
    sc = c.scenario
    d = c.d
    Cr = np.asarray(sc.leader.C, dtype=float)
    r = c.leader("r")
    yr = c.leader("y_r")
    w = _Worst()
    with np.errstate(all="ignore"):
        if yr.shape[1]:
            w.update(
                _rel_residual(yr - r @ Cr.T, np.abs(r) @ _abs(Cr).T),
                "y_r at k={k}",
                _finite_rows(r, yr),
            )
        emax = np.zeros(c.K)
        for i in range(1, c.N + 1):
            y, e = c.sig(i, "y"), c.sig(i, "e")
            dl = c.delta(i)
            pred = y - d[i - 1] * (r @ Cr.T) - dl[None, :]
            scale = np.abs(y) + np.abs(r) @ _abs(Cr).T + np.abs(dl)[None, :]
            w.update(
                _rel_residual(e - pred, scale),
                f"e of agent {i} at k={{k}}",
                _finite_rows(y, r, e),
            )
            emax = np.maximum(emax, np.max(np.abs(e), axis=1) if e.shape[1] else 0.0)
        m = c.max_error()
        valid = np.isfinite(m) & np.isfinite(emax)
        w.update(
            _rel_residual((m - emax)[:, None], (np.abs(emax) + 1e-300)[:, None]),
            "max_error at k={k}",
            valid,
        )
    passed = w.value <= c.law_tol and w.evaluated > 0
    detail = f"e, y_r, max_error; tol {c.law_tol:g}"
    if not passed:
        detail = f"worst: {w.where}; " + detail
    return Check(
        "derived_signals", passed, f"max relative residual {w.value:.2g}", detail, value=w.value
    )


def _check_plant(c: _Ctx) -> Check:
    sc = c.scenario
    w = _Worst()
    w_tp: dict[int, _Worst] = {}
    with np.errstate(all="ignore"):
        for i, f in enumerate(sc.followers, start=1):
            if f.fmu is not None:
                # a third-party plant: its model (given, with mapped states) is checked
                # within --tol-thirdparty; without recorded states there is nothing to check
                if f.n and c.sig(i, "x").shape[1] == f.n:
                    w_tp[i] = _plant_residual(c, i, f, _Worst())
                continue
            _plant_residual(c, i, f, w)
        r = c.leader("r")
        S = np.asarray(sc.leader.S, dtype=float)
        if c.K >= 2:
            w.update(
                _rel_residual(r[1:] - r[:-1] @ S.T, np.abs(r[:-1]) @ _abs(S).T),
                "leader r at k={k}",
                _finite_rows(r[:-1], r[1:]),
                1,
            )
    tp_ok = all(wi.value <= c.tol_thirdparty for wi in w_tp.values())
    passed = w.value <= c.law_tol and w.evaluated > 0 and tp_ok
    detail = f"x(k+1) = A x + B u, y = C x + D u, r(k+1) = S_r r; tol {c.law_tol:g}"
    if w_tp:
        detail += (
            f"; third-party agents with mapped states against their given model (affine: "
            f"u - u_op, y - y_op) within {c.tol_thirdparty:g}: "
            + ", ".join(f"{i}: {wi.value:.2g}" for i, wi in sorted(w_tp.items()))
        )
        if not tp_ok:
            worst_tp = max(w_tp.values(), key=lambda wi: wi.value)
            detail = f"worst: {worst_tp.where}; " + detail
    rest = sorted(c.third_party - set(w_tp))
    if rest:
        detail += f"; third-party agents {rest} not checked (no recorded state)"
    if not passed:
        detail = f"worst: {w.where}; " + detail
    return Check(
        "plant_model", passed, f"max relative residual {w.value:.2g}", detail, value=w.value
    )


def _plant_residual(c: _Ctx, i: int, f: Any, w: _Worst) -> _Worst:
    """x(k+1) = A x + B (u - u_op), y = C x + D (u - u_op) + y_op on agent i's records."""
    x, u, y = c.sig(i, "x"), c.sig(i, "u"), c.sig(i, "y")
    du, dy = (u - f.u_offset[None, :], y - f.y_offset[None, :]) if f.affine else (u, y)
    if c.K >= 2:
        pred = x @ f.A.T + du @ f.B.T
        scale = _abs(x) @ _abs(f.A).T + _abs(du) @ _abs(f.B).T
        w.update(
            _rel_residual(x[1:] - pred[:-1], scale[:-1]),
            f"x of agent {i} at k={{k}}",
            _finite_rows(x[:-1], u[:-1], x[1:]),
            1,
        )
    pred = x @ f.C.T + du @ f.D.T
    scale = _abs(x) @ _abs(f.C).T + _abs(du) @ _abs(f.D).T
    w.update(_rel_residual(dy - pred, scale), f"y of agent {i} at k={{k}}", _finite_rows(x, u, y))
    return w


def _cmp(name: str, a: Any, b: Any, rel: float, out: list[tuple[float, str]]) -> None:
    A = np.asarray(a, dtype=float)
    B = np.asarray(b, dtype=float)
    if A.size != B.size:
        out.append((math.inf, f"{name}: shape {A.shape} vs {B.shape}"))
        return
    A, B = A.reshape(-1), B.reshape(-1)
    with np.errstate(invalid="ignore"):
        dev = float(np.max(np.abs(A - B) / np.maximum(1.0, np.abs(B)), initial=0.0))
    if not math.isfinite(dev) and np.array_equal(A, B, equal_nan=True):
        dev = 0.0
    out.append((dev, name))


def _check_design(c: _Ctx) -> Check:
    sc = c.scenario
    logged = c.dsg
    fresh = make_design(sc, c.law)  # type: ignore[arg-type]
    devs: list[tuple[float, str]] = []
    _cmp("F", logged.F, fresh.F, c.rel, devs)
    _cmp("H", logged.H, fresh.H, c.rel, devs)
    _cmp("Lbar", logged.graph.Lbar, fresh.graph.Lbar, c.rel, devs)
    _cmp("d", logged.graph.d, fresh.graph.d, c.rel, devs)
    _cmp("g", logged.graph.g, fresh.graph.g, c.rel, devs)
    if len(logged.agents) != len(fresh.agents):
        devs.append((math.inf, f"{len(logged.agents)} agents vs {len(fresh.agents)}"))
    for a, b in zip(logged.agents, fresh.agents, strict=False):
        for key in ("K1", "K2", "K3", "Gamma", "gamma", "mu"):
            _cmp(f"agent {a.i} {key}", getattr(a, key), getattr(b, key), c.rel, devs)
    worst = max(devs)
    passed = worst[0] <= c.rel
    detail = f"metadata vs design of the embedded spec, law {c.law}; tol {c.rel:g}"
    if not passed:
        detail = f"{worst[1]} differs; " + detail
    return Check("design", passed, f"max relative deviation {worst[0]:.2g}", detail, value=worst[0])


def _check_replay(c: _Ctx) -> Check:
    sc = c.scenario
    dsg = c.dsg
    K = c.K
    if K == 0:
        return Check("replay", False, "no steps recorded")
    with np.errstate(all="ignore"):
        tr = simulate(sc, dsg, K)
    w = _Worst()

    def cmp(rec: np.ndarray, sim: np.ndarray, label: str, present: np.ndarray) -> None:
        with np.errstate(all="ignore"):
            diff = np.abs(rec - sim)
            same = (rec == sim) | (np.isnan(rec) & np.isnan(sim))
            diff = np.where(same, 0.0, diff)
            scale = 1.0 + np.max(np.abs(np.where(np.isfinite(sim), sim, 0.0)), axis=1)
        w.update(diff / scale[:, None], label + " at k={k}", present)

    cmp(c.leader("r"), tr.r, "leader r", c.has(0, "r"))
    tp = c.third_party
    # third-party agents: eta replays exactly (observers do not see plants); their plant
    # signals against their (identified or given) model, within --tol-thirdparty
    w_tp: dict[int, _Worst] = {}

    def cmp_tp(i: int, rec: np.ndarray, sim: np.ndarray, label: str) -> None:
        wi = w_tp.setdefault(i, _Worst())
        if rec.shape != sim.shape or rec.shape[1] == 0:
            return  # not recorded (no mapped state) or empty (a static plant's xhat)
        with np.errstate(all="ignore"):
            diff = np.where(np.isfinite(rec) | np.isfinite(sim), np.abs(rec - sim), 0.0)
            scale = 1.0 + np.max(np.abs(np.where(np.isfinite(sim), sim, 0.0)), axis=1)
        wi.update(diff / scale[:, None], label + " at k={k}", c.has(i, label.split()[0]))

    for i in range(1, c.N + 1):
        if i in tp:
            cmp(c.sig(i, "eta"), tr.eta[:, i - 1], f"eta of agent {i}", c.has(i, "eta"))
            sims_tp = {"u": tr.agent_u(i), "y": tr.y[:, i - 1], "e": tr.e[:, i - 1]}
            if c.sig(i, "x").shape[1]:
                sims_tp["x"] = tr.agent_x(i)
            if tr.xhat is not None:
                sims_tp["xhat"] = tr.agent_xhat(i)
            for s, sim in sims_tp.items():
                cmp_tp(i, c.sig(i, s), sim, f"{s} of agent {i}")
            continue
        sims = {
            "x": tr.agent_x(i),
            "u": tr.agent_u(i),
            "y": tr.y[:, i - 1],
            "eta": tr.eta[:, i - 1],
            "e": tr.e[:, i - 1],
        }
        if tr.xhat is not None:
            sims["xhat"] = tr.agent_xhat(i)
        for s, sim in sims.items():
            rec = c.sig(i, s)
            if rec.shape != sim.shape:
                msg = f"{s} of agent {i}: size {rec.shape[1]} recorded, {sim.shape[1]} simulated"
                w.update(np.full((K, 1), np.inf), msg, c.has(i, s))
                continue
            cmp(rec, sim, f"{s} of agent {i}", c.has(i, s))
    tp_ok = all(wi.value <= c.tol_thirdparty for wi in w_tp.values())
    passed = w.value <= c.rel and w.evaluated > 0 and tp_ok
    detail = f"reference simulation with the log's gains, {K} steps; tol {c.rel:g}"
    if tp:
        detail += (
            f"; third-party agents {sorted(tp)}: eta exactly, u, y, e, xhat (x if mapped) "
            f"against their models within {c.tol_thirdparty:g}: "
            + ", ".join(f"{i}: {wi.value:.2g}" for i, wi in sorted(w_tp.items()))
        )
    if not passed:
        worst_tp = max(w_tp.values(), key=lambda wi: wi.value, default=None)
        where = w.where if w.value > c.rel or worst_tp is None else worst_tp.where
        detail = f"worst: {where}; " + detail
    extra = {"third_party": {str(i): _json_float(wi.value) for i, wi in sorted(w_tp.items())}}
    return Check(
        "replay",
        passed,
        f"max relative deviation {w.value:.2g}",
        detail,
        value=w.value,
        extra=extra,
    )


def _sha256_file(p: Path) -> str:
    h = hashlib.sha256()
    with open(p, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _check_hashes(c: _Ctx) -> Check:
    log = c.log
    problems: list[str] = []
    spec = log.spec_name
    want = log.scenario_info.get("spec_sha256")
    if spec is None:
        problems.append("no spec attachment")
    elif want and log.attachments[spec].sha256 != want:
        problems.append(f"spec attachment {spec} does not match its recorded SHA-256")
    fmus = log.fmus
    rehashed = 0
    for part, meta in fmus.items():
        sha = str(meta.get("sha256", ""))
        if len(sha) != 64 or any(ch not in "0123456789abcdef" for ch in sha.lower()):
            problems.append(f"{part}: no valid FMU SHA-256 recorded")
            continue
        att = log.attachments.get(str(meta.get("attachment", "")))
        if att is None:
            problems.append(f"{part}: modelDescription.xml attachment missing")
        elif (
            meta.get("model_description_sha256") and att.sha256 != meta["model_description_sha256"]
        ):
            problems.append(f"{part}: modelDescription.xml does not match its SHA-256")
        for cand in (Path(str(meta.get("path", ""))), log.path.parent / str(meta.get("file", ""))):
            if cand.name and cand.is_file():
                rehashed += 1
                if _sha256_file(cand) != sha:
                    problems.append(f"{part}: {cand} has changed since the run")
                break
    if not fmus:
        figure = "spec ok, no FMUs in this run" if not problems else "spec"
    else:
        figure = f"{len(fmus)} FMUs, {rehashed} re-hashed"
    return Check("hashes", not problems, figure, "; ".join(problems), value=float(len(problems)))


def _count(v: Any) -> int:
    if isinstance(v, bool):
        return int(v)
    if isinstance(v, (int, float)):
        return int(v)
    if isinstance(v, dict):
        return sum(_count(x) for x in v.values())
    if isinstance(v, list):
        return len(v)
    return 0


def _check_transport(c: _Ctx) -> Check:
    res = c.log.result
    transport = c.log.run.get("transport", "?")
    if res is None:
        return Check(
            "transport", True, "unknown (no result record)", f"transport {transport}", skipped=True
        )
    stats = res.get("stats") or {}
    counts = {}
    for key in ("rejected", "late", "duplicate", "duplicates", "stale", "forged", "foreign"):
        if key in stats:
            counts[key] = _count(stats[key])
    used = _count(stats.get("used_rejected", 0)) + _count(stats.get("rejected_used", 0))
    by_reason = stats.get("rejected") if isinstance(stats.get("rejected"), dict) else {}
    figure = ", ".join(f"{k} {v}" for k, v in counts.items()) or "no counts recorded"
    detail = f"transport {transport}"
    if by_reason:
        detail += "; rejected by reason: " + ", ".join(f"{k} {v}" for k, v in by_reason.items())
    if "accepted" in stats:
        detail += f"; accepted {stats['accepted']}"
    if used:
        detail = f"{used} rejected messages were used; " + detail
    return Check("transport", used == 0, figure, detail, value=float(sum(counts.values())))


def _check_authentic(c: _Ctx) -> Check:
    sealed = f"the log holds {c.log.seals} seals" if c.log.seals else "the log holds no seal"
    if c.secret is None:
        return Check(
            "authentic",
            True,
            "unchecked (no key)",
            f"authenticity unchecked: {sealed}; give --key FILE (the run's key file)",
            skipped=True,
        )
    run_id = c.log.run.get("run_id")
    if not run_id:
        return Check("authentic", False, "no run id", "bipform.run has no run_id: no log key")
    try:
        data = c.log.path.read_bytes()
    except OSError as exc:
        raise _Unavailable(f"{c.log.path}: {exc.strerror or exc}") from None
    rep = check_seals(data, log_key(c.secret, str(run_id)))
    figure, detail = rep.verdict()
    return Check("authentic", rep.ok, figure, detail, value=float(rep.steps - 1))


def _check_integrity(c: _Ctx) -> Check:
    bad = list(c.log.integrity)
    bad += [p for p in c.log.problems if "CRC" in p or "crc" in p]
    rec = c.log.metadata.get("bipform.recovered")
    if rec is not None:
        bad.append(
            f"rewritten by bipform recover from {rec.get('source', '?')}"
            + (f" ({rec['problems']})" if rec.get("problems") else "")
            + ": its bytes are not the run's own"
        )
    if bad:
        return Check("integrity", False, f"{len(bad)} problems", "; ".join(bad[:4]))
    return Check("integrity", True, "CRCs match, metadata parses")


_CHECKS: dict[str, Callable[[_Ctx], Check]] = {
    "integrity": _check_integrity,
    "completeness": _check_completeness,
    "run_status": _check_run_status,
    "certificate": _check_certificate,
    "formation": _check_formation,
    "bipartite_signs": _check_bipartite,
    "observer": _check_observer,
    "estimator": _check_estimator,
    "consistency": _check_consistency,
    "derived_signals": _check_derived,
    "plant_model": _check_plant,
    "design": _check_design,
    "replay": _check_replay,
    "hashes": _check_hashes,
    "transport": _check_transport,
    "authentic": _check_authentic,
}


#: the checks that still run on a file that fails its integrity check
_FRAMING_CHECKS = frozenset({"integrity", "run_status"})


def verify_data(
    log: LogData,
    *,
    tol: float = FORMATION_TOL,
    rate_margin: float = 0.1,
    rel: float = 1e-9,
    law_tol: float = 1e-12,
    tol_thirdparty: float = THIRDPARTY_TOL,
    secret: bytes | None = None,
    debug: bool = False,
) -> Report:
    """Run every check on an already read log (see the module docstring); ``secret``: the
    run secret, for the ``authentic`` check (None: unchecked)."""
    try:
        c = _Ctx(log, tol, rate_margin, rel, law_tol, tol_thirdparty, secret)
    except Exception as exc:  # noqa: BLE001 - a malformed log fails, it does not crash
        if debug:
            raise
        return Report(
            path=str(log.path),
            checks=[Check("log", False, "unreadable", f"{type(exc).__name__}: {exc}")],
            complete_up_to=-1,
            steps_expected=0,
            truncated=log.truncated,
            run={},
        )
    checks = []
    # A file whose CRCs or embedded documents are broken was changed after it was
    # written: its content proves nothing, so only integrity and the run's own status
    # are reported (bipform recover rewrites what is readable, to look at).
    damaged = bool(log.integrity)
    for name, fn in _CHECKS.items():
        if damaged and name not in _FRAMING_CHECKS:
            checks.append(
                Check(
                    name,
                    False,
                    "not checked",
                    "the file fails its integrity check; bipform recover rewrites its "
                    "readable part",
                    skipped=True,
                )
            )
            continue
        try:
            chk = fn(c)
        except _Unavailable as exc:
            chk = Check(name, False, "cannot check", str(exc))
        except Exception as exc:  # noqa: BLE001 - a malformed log fails the check, not verify
            if debug:
                raise
            chk = Check(name, False, "error", f"{type(exc).__name__}: {exc}")
        checks.append(chk)
    run = dict(log.run)
    run.setdefault("N", log.N)
    return Report(
        path=str(log.path),
        checks=checks,
        complete_up_to=c.Kc - 1,
        steps_expected=c.Kexp,
        truncated=log.truncated,
        run=run,
    )


def verify_log(path: str | os.PathLike[str], **options: Any) -> Report:
    """Read ``path`` and verify it; raises :class:`LogError` if it cannot be read at all.

    Options: ``tol`` (final |e|, |eta - d r|, |xhat - x|; default 1e-6), ``rate_margin``
    (allowed excess of the decay rate over the slowest mode, 0.1), ``rel`` (design and
    replay, 1e-9), ``law_tol`` (consistency, derived signals, plant model, 1e-12),
    ``secret`` (the run secret: check the seals).
    """
    return verify_data(read_log(path, skip_damaged=True), **options)


def verify_main(argv: Sequence[str] | None = None) -> int:
    """``bipform verify RUN.mcap [--key FILE] [--tol T] [--json]``: exit 0 all pass, 1 a
    failure, 2 usage (a key file that cannot be read)."""
    ap = argparse.ArgumentParser(
        prog="bipform verify",
        description="Check a recorded run (MCAP log) against the paper's properties.",
    )
    ap.add_argument("log", help="the run's .mcap file")
    ap.add_argument(
        "--tol",
        type=positive_float,
        default=FORMATION_TOL,
        help="final formation / observer / estimator error bound (default 1e-6)",
    )
    ap.add_argument(
        "--rate-margin",
        type=nonnegative_float,
        default=0.1,
        help="allowed excess of the decay rate over the slowest mode (default 0.1)",
    )
    ap.add_argument(
        "--rel",
        type=positive_float,
        default=1e-9,
        help="relative tolerance of the design and replay checks (default 1e-9)",
    )
    ap.add_argument(
        "--law-tol",
        type=positive_float,
        default=1e-12,
        help="relative tolerance of the consistency checks (default 1e-12)",
    )
    ap.add_argument(
        "--tol-thirdparty",
        type=positive_float,
        default=THIRDPARTY_TOL,
        help="final formation error bound of agents whose plant is a third-party FMU "
        "(identified, possibly nonlinear; default 0.1)",
    )
    ap.add_argument(
        "--key",
        metavar="FILE",
        help="the run's key file (the run secret in hex, written by bipform run): check that "
        "the log is the one the run's orchestrator sealed (the authentic check); without it "
        "authenticity is unchecked",
    )
    ap.add_argument("--json", action="store_true", help="print a machine-readable report")
    ap.add_argument("--debug", action="store_true", help="show tracebacks")
    try:
        args = ap.parse_args(list(argv) if argv is not None else None)
    except SystemExit as exc:
        return int(exc.code) if isinstance(exc.code, int) else 2
    secret = None
    if args.key is not None:
        try:
            secret = read_key_file(args.key)
        except (OSError, UnicodeDecodeError, ValueError) as exc:
            print(
                f"error: --key {args.key}: {getattr(exc, 'strerror', None) or exc}", file=sys.stderr
            )
            return 2
    try:
        report = verify_log(
            args.log,
            tol=args.tol,
            rate_margin=args.rate_margin,
            rel=args.rel,
            law_tol=args.law_tol,
            tol_thirdparty=args.tol_thirdparty,
            secret=secret,
            debug=args.debug,
        )
    except (LogError, OSError) as exc:
        if args.debug:
            raise
        print(f"error: {exc}", file=sys.stderr)
        return 1
    except Exception as exc:  # noqa: BLE001 - a damaged log is named, never a traceback
        if args.debug:
            raise
        print(
            f"error: {args.log}: cannot verify: {type(exc).__name__}: {exc} "
            "(the file is damaged; --debug shows the traceback)",
            file=sys.stderr,
        )
        return 1
    if args.json:
        print(json.dumps(report.to_json(), indent=2))
    else:
        print(report.table())
    return 0 if report.ok else 1


def read_key_file(path: str | os.PathLike[str]) -> bytes:
    """The run secret in a key file (hex, as ``bipform run`` writes it); ValueError if it is
    not a hex secret, OSError if it cannot be read."""
    from ...agents.peer.wire import secret_from_hex

    return secret_from_hex(Path(path).read_text(encoding="ascii"), source="key file")
