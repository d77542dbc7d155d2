"""Regulator gains correctly rounded (issue 16).

(K2, K3) = U - K1 X of the paper example are checked against an exact rational solution of the
regulator equations (15) computed here independently (dense Gauss-Jordan on the Kronecker
system in ``fractions``), and the formation error floor is checked over 1,000 steps.
"""

from __future__ import annotations

from dataclasses import replace
from fractions import Fraction

import numpy as np
import pytest
from bipform.agents.control.design import design, exosystem, solve_regulator
from bipform.agents.control.refsim import simulate

EPS = float(np.finfo(float).eps)


def _kron(P: list[list[Fraction]], Q: list[list[Fraction]]) -> list[list[Fraction]]:
    return [
        [P[i][j] * Q[k][l] for j in range(len(P[0])) for l in range(len(Q[0]))]  # noqa: E741
        for i in range(len(P))
        for k in range(len(Q))
    ]


def _frac(M) -> list[list[Fraction]]:
    return [[Fraction(float(v)) for v in row] for row in np.atleast_2d(np.asarray(M, float))]


def _eye(k: int) -> list[list[Fraction]]:
    return [[Fraction(int(i == j)) for j in range(k)] for i in range(k)]


def exact_regulator(A, B, C, D, S_v, C_v):
    """Exact (X, U) of (15): Gauss-Jordan on the full (n+m)q Kronecker system in fractions."""
    n, m = B.shape
    q = S_v.shape[0]
    St, Af, Bf, Cf, Df = _frac(S_v.T), _frac(A), _frac(B), _frac(C), _frac(D)
    k1, k2 = _kron(St, _eye(n)), _kron(_eye(q), Af)
    kb, kc, kd = _kron(_eye(q), Bf), _kron(_eye(q), Cf), _kron(_eye(q), Df)
    rows = [[a - b for a, b in zip(r1, r2)] + [-v for v in r3] for r1, r2, r3 in zip(k1, k2, kb)]
    rows += [r4 + r5 for r4, r5 in zip(kc, kd)]
    rhs = [Fraction(0)] * (n * q) + [Fraction(float(v)) for v in C_v.reshape(-1, order="F")]
    M = [row + [b] for row, b in zip(rows, rhs)]
    size = len(M)
    assert size == len(M[0]) - 1, "the paper example's system is square (m = p)"
    for col in range(size):
        piv = next(r for r in range(col, size) if M[r][col] != 0)
        M[col], M[piv] = M[piv], M[col]
        inv = 1 / M[col][col]
        M[col] = [v * inv for v in M[col]]
        for r in range(size):
            if r != col and M[r][col] != 0:
                f = M[r][col]
                M[r] = [a - f * b for a, b in zip(M[r], M[col])]
    sol = [M[r][size] for r in range(size)]
    X = [[sol[c * n + r] for c in range(q)] for r in range(n)]
    U = [[sol[n * q + c * m + j] for c in range(q)] for j in range(m)]
    return X, U


def _round(M: list[list[Fraction]]) -> np.ndarray:
    return np.array([[float(v) for v in row] for row in M])  # float(Fraction) rounds once


@pytest.mark.parametrize("which", ["paper", "paper_output"])
def test_K2_K3_are_the_correctly_rounded_exact_solution(which, request):
    sc = request.getfixturevalue(which)
    d = design(sc)
    S_v, C_v = exosystem(sc.leader)
    h = sc.leader.h
    zeros = 0
    for f, a in zip(sc.followers, d.agents):
        X, U = exact_regulator(f.A, f.B, f.C, f.D, S_v, C_v)
        K1 = _frac(a.K1)
        K23 = [
            [
                U[i][c] - sum((K1[i][j] * X[j][c] for j in range(f.n)), Fraction(0))
                for c in range(len(U[0]))
            ]
            for i in range(f.m)
        ]
        want = _round(K23)
        # bit for bit: the correctly rounded values, and the exact zeros are 0.0 exactly
        assert a.K2.tobytes() == np.ascontiguousarray(want[:, :h]).tobytes(), (
            a.name,
            a.K2 - want[:, :h],
        )
        assert a.K3.tobytes() == np.ascontiguousarray(want[:, h:]).tobytes(), (
            a.name,
            a.K3 - want[:, h:],
        )
        assert np.array_equal(a.X, _round(X)) and np.array_equal(a.U, _round(U))
        exact_zero = np.array([[v == 0 for v in row] for row in K23])
        assert np.all(np.hstack([a.K2, a.K3])[exact_zero] == 0.0)
        zeros += int(exact_zero.sum())
        # the x and y axes are decoupled: every cross-axis entry of K2 and K3 is exactly zero
        assert np.all(a.K2[0, 1::2] == 0.0) and np.all(a.K2[1, 0::2] == 0.0)
        assert a.K3[0, 1] == 0.0 and a.K3[1, 0] == 0.0
        assert a.regulator_path == "exact" and a.regulator_equations_residual < 1e-15
    assert zeros >= 6 * 6  # 4 cross-axis zeros in K2 and 2 in K3 per agent


def test_certificate_and_json_report_the_path_and_residual(paper):
    d = design(paper)
    checks = [c for c in d.checks if c.name == "regulator equations (15) residual"]
    assert len(checks) == 6 and all("path exact" in c.detail for c in checks)
    js = d.to_json()
    for a in js["agents"]:
        assert a["regulator_path"] == "exact"
        assert 0.0 <= a["regulator_equations_residual"] < 1e-15
    assert "path exact" in d.report()


def test_non_square_regulator_takes_the_least_squares_path(paper):
    """m = 3 > p = 2: many solutions, the minimum-norm one, and the path says so."""
    S_v, C_v = exosystem(paper.leader)
    f = paper.followers[0]
    B = np.hstack([f.B, f.B[:, :1]])
    D = np.zeros((2, 3))
    sol = solve_regulator(f.A, B, f.C, D, S_v, C_v)
    assert sol.path == "lstsq" and sol.residual < 1e-12
    assert np.max(np.abs(sol.X @ S_v - f.A @ sol.X - B @ sol.U)) < 1e-12


def test_singular_square_block_takes_the_least_squares_path(paper):
    """A transmission zero at a leader eigenvalue (Assumption 5 fails): no exact solve."""
    S_v, C_v = exosystem(paper.leader)
    A = np.eye(2)
    B = np.zeros((2, 1))  # input does not reach the plant: the block is singular
    C = np.array([[1.0, 0.0]])
    D = np.zeros((1, 1))
    sol = solve_regulator(A, B, C, D, S_v[[0, 2, 4]][:, [0, 2, 4]], C_v[:1, [0, 2, 4]])
    assert sol.path == "lstsq"


def _measure(tr) -> np.ndarray:
    """max_i |e_i(k)| / (eps max(1, max_i |y_i(k)|)) per step k."""
    scale = np.maximum(1.0, np.max(np.abs(tr.y), axis=(1, 2)))
    return tr.max_error() / (EPS * scale)


@pytest.mark.parametrize("law", ["state", "output"])
def test_formation_error_floor_is_round_off_over_1000_steps(paper, law):
    sc = replace(paper, run=replace(paper.run, law=law))
    tr = simulate(sc, design(sc), 1000)
    meas = _measure(tr)
    assert np.all(np.isfinite(meas))
    assert float(meas[200:].max()) <= 16.0, float(meas[200:].max())
    # the ramp grows (|y| ~ 100 at k = 999): the floor stays relative to it, it does not rise
    assert float(np.max(np.abs(tr.y[-1]))) > 50.0


class _Errors:
    """An observer keeping y and e of every step."""

    def __init__(self):
        self.y: list[np.ndarray] = []
        self.e: list[np.ndarray] = []

    def start(self, info):
        pass

    def step_complete(self, k, rec):
        assert k == len(self.e)
        self.y.append(np.concatenate(rec.y))
        self.e.append(np.concatenate(rec.e))

    def finish(self, result):
        pass


@pytest.mark.fmu
@pytest.mark.zenoh
def test_a_real_cosimulated_run_has_the_same_floor_and_agrees_with_the_reference(
    paper_output, tmp_path
):
    """FMU plants through fmpy, six Zenoh controller peers, 1,000 steps of law (50)."""
    from bipform.orchestrator.master import run
    from bipform.orchestrator.transports.zenoh import ZenohTransport

    obs = _Errors()
    res = run(
        paper_output,
        steps=1000,
        transport=ZenohTransport(timeout=30),
        observers=[obs],
        fmu_dir=tmp_path / "fmus",
    )
    assert res.status == "ok", res.error
    assert res.stats["transport"] == "zenoh"
    y, e = np.array(obs.y), np.array(obs.e)
    tr = simulate(paper_output, design(paper_output), 1000)
    # the reference orders the sums differently (block matrices): equal to round-off of y
    scale = np.maximum(1.0, np.max(np.abs(tr.y), axis=(1, 2)))
    dev = np.max(np.abs(y - tr.y.reshape(1000, -1)), axis=1) / scale
    assert float(dev.max()) <= 64 * EPS, float(dev.max() / EPS)
    meas = np.max(np.abs(e), axis=1) / (EPS * np.maximum(1.0, np.max(np.abs(y), axis=1)))
    assert float(meas[200:].max()) <= 16.0, float(meas[200:].max())


def test_a_block_above_the_exact_limit_is_refined_to_the_same_rounded_solution(paper, monkeypatch):
    import bipform.agents.control.design as dmod

    S_v, C_v = exosystem(paper.leader)
    for f in paper.followers:
        exact = solve_regulator(f.A, f.B, f.C, f.D, S_v, C_v)
        monkeypatch.setattr(dmod, "EXACT_LIMIT", 4)
        refined = solve_regulator(f.A, f.B, f.C, f.D, S_v, C_v)
        monkeypatch.undo()
        assert exact.path == "exact" and refined.path == "refined"
        assert refined.residual < 1e-15
        ulp = np.spacing(np.abs(exact.X)) + 1e-300
        assert np.max(np.abs(refined.X - exact.X) / ulp) <= 1.0
        assert np.max(np.abs(refined.U - exact.U) / (np.spacing(np.abs(exact.U)) + 1e-300)) <= 1.0


@pytest.mark.parametrize("spec", ["paper_example.toml", "paper_example_output.toml"])
def test_bipform_design_json_reports_path_and_residual(spec, specs_dir, capsys):
    import json

    from bipform.orchestrator.cli import main

    assert main(["design", "--json", str(specs_dir / spec)]) == 0
    out = json.loads(capsys.readouterr().out)
    assert [a["regulator_path"] for a in out["agents"]] == ["exact"] * 6
    assert all(0.0 <= a["regulator_equations_residual"] < 1e-15 for a in out["agents"])
    # the printed gains are the floats of the design, exact zeros included
    assert all(a["K2"][0][1] == 0.0 and a["K3"][0][1] == 0.0 for a in out["agents"])
    reg = [c for c in out["checks"] if c["name"] == "regulator equations (15) residual"]
    assert len(reg) == 6 and all(c["detail"].startswith("path exact") for c in reg)


def test_non_finite_plant_is_a_design_error(paper):
    from bipform.agents.control.design import DesignError

    S_v, C_v = exosystem(paper.leader)
    f = paper.followers[0]
    A = f.A.copy()
    A[0, 0] = np.nan
    with pytest.raises(DesignError, match="non-finite"):
        solve_regulator(A, f.B, f.C, f.D, S_v, C_v)
