"""Design, certificate and reference simulation against the paper's printed numbers."""

from __future__ import annotations

import numpy as np
import pytest
from bipform.agents.control.design import design, exosystem, solve_regulator
from bipform.agents.control.generate import generate_scenario
from bipform.agents.control.laws import AgentController, agent_configs
from bipform.agents.control.refsim import simulate
from bipform.orchestrator.spec import load_scenario

# Section IV, per axis: K1 = [k_p, k_v], K2 = [k_r1, k_r2], K3 = k_r1 (kron with I_2)
PRINTED_K1 = [
    (-0.6169, -1.5909),
    (-0.8483, -2.3125),
    (-0.5220, -1.2692),
    (-0.4847, -1.3929),
    (-0.9694, -2.2143),
    (-0.7540, -1.6111),
]
PRINTED_K2 = [
    (0.6169, 1.5000),
    (0.8483, 2.0625),
    (0.5220, 1.2692),
    (0.4847, 1.1786),
    (0.9694, 2.3571),
    (0.7540, 1.8333),
]
PRINTED_K3 = [0.6169, 0.8483, 0.5220, 0.4847, 0.9694, 0.7540]
DA = (0.1, -0.2, 0.3, 0.4, -0.3, -0.1)
DB = (0.1, 0.2, 0.0, 0.3, -0.1, -0.2)


def _axis_plant(a_w, b_w):
    I2 = np.eye(2)
    return (
        np.kron([[1, 1], [0, a_w]], I2),
        np.kron([[0], [b_w]], I2),
        np.kron([[1, 0]], I2),
        np.zeros((2, 2)),
    )


def test_regulator_reproduces_printed_K2_K3_under_the_consistent_parameters(paper):
    S_v, C_v = exosystem(paper.leader)
    for i in range(6):
        A, B, C, D = _axis_plant(1 + DB[i], 1 + DA[i])  # the swapped (consistent) set
        sol = solve_regulator(A, B, C, D, S_v, C_v)
        X, U = sol.X, sol.U
        assert sol.residual < 1e-12 and sol.path == "exact"
        K1 = np.kron([PRINTED_K1[i]], np.eye(2))
        K23 = U - K1 @ X
        K2 = np.kron([PRINTED_K2[i]], np.eye(2))
        K3 = PRINTED_K3[i] * np.eye(2)
        np.testing.assert_allclose(K23[:, :4], K2, atol=1e-4)
        np.testing.assert_allclose(K23[:, 4:], K3, atol=1e-4)


def test_literal_parameters_do_not_reproduce_printed_K2(paper):
    S_v, C_v = exosystem(paper.leader)
    A, B, C, D = _axis_plant(1 + DA[1], 1 + DB[1])  # agent 2 as printed
    sol = solve_regulator(A, B, C, D, S_v, C_v)
    K23 = sol.U - np.kron([PRINTED_K1[1]], np.eye(2)) @ sol.X
    assert abs(K23[0, 2] - PRINTED_K2[1][1]) > 1e-2


def test_printed_gains_consistent_set_passes(specs_dir):
    sc = load_scenario(specs_dir / "paper_printed_gains.toml")
    for law in ("state", "output"):
        d = design(sc, law)
        assert d.ok, [c.label() for c in d.failures]
        # K1 is pole placement at {0.22, 0.13} per axis (ERRATA.md)
        lam = np.sort(
            np.linalg.eigvals(sc.followers[0].A + sc.followers[0].B @ d.agents[0].K1).real
        )
        np.testing.assert_allclose(lam, [0.13, 0.13, 0.22, 0.22], atol=1e-3)
        tr = simulate(sc, d, 150)
        # 4-decimal rounding of the printed gains leaves a small steady error (~1e-5)
        assert 1e-7 < tr.max_error()[-1] < 1e-4


def test_printed_gains_literal_parameters_fail_naming_agent_2(specs_dir):
    sc = load_scenario(specs_dir / "paper_printed_gains_literal.toml")
    d = design(sc, "state")
    assert not d.ok
    k1 = [c for c in d.failures if c.name == "rho(A + B K1)"]
    assert [c.agent for c in k1] == [2]
    assert k1[0].value == pytest.approx(1.58, abs=0.01)
    assert "agent 2" in d.report()
    d50 = design(sc, "output")
    est = [c for c in d50.failures if c.name == "rho(A - gamma Gamma C)"]
    assert [c.agent for c in est] == [3]
    assert est[0].value == pytest.approx(1.05, abs=0.01)
    assert (
        not np.isfinite(simulate(sc, d, 400).max_error()[-1])
        or simulate(sc, d, 150).max_error()[-1] > 1e3
    )


@pytest.mark.parametrize("law", ["state", "output"])
def test_recipe_gains_converge_by_step_100(paper, law):
    d = design(paper, law)
    assert d.ok
    assert d.graph.d.tolist() == [1, 1, 1, -1, -1, -1]
    tr = simulate(paper, d, 120)
    assert np.max(np.abs(tr.e[100])) < 1e-9
    assert np.max(np.abs(tr.e[0])) > 1.0  # it did have something to do
    # bipartite property: y_i - delta_i -> d_i y_r
    yr = tr.r[100] @ paper.leader.C.T
    for i, f in enumerate(paper.followers):
        np.testing.assert_allclose(tr.y[100, i] - f.delta, d.graph.d[i] * yr, atol=1e-9)
    # observer errors eta_i - d_i r -> 0
    obs = tr.eta[100] - d.graph.d[:, None] * tr.r[100][None, :]
    assert np.max(np.abs(obs)) < 1e-9
    if law == "output":
        assert np.max(np.abs(tr.xhat[100] - tr.x[100])) < 1e-9


def test_certificate_slowest_mode_bounds_observed_decay(paper):
    d = design(paper)
    tr = simulate(paper, d, 80)
    me = tr.max_error()
    rate = (me[60] / me[30]) ** (1 / 30)
    assert rate <= d.slowest_mode + 0.05


@pytest.mark.parametrize("law", ["state", "output"])
def test_per_agent_controllers_equal_reference_simulation(paper, law):
    """The transport-free per-agent arithmetic against the vectorised closed loop."""
    d = design(paper, law)
    tr = simulate(paper, d, 60)
    ctl = [AgentController(c) for c in agent_configs(paper, d)]
    xs = [np.array(f.x0, dtype=float) for f in paper.followers]
    r = np.array(paper.leader.r0, dtype=float)
    y_prev = [None] * 6
    for k in range(60):
        us = []
        for i, c in enumerate(ctl):
            meas = xs[i] if law == "state" else y_prev[i]
            us.append(c.control(k, meas))
            np.testing.assert_allclose(us[-1], tr.agent_u(i + 1)[k], rtol=1e-9, atol=1e-12)
        etas = {0: r, **{c.cfg.i: c.eta.copy() for c in ctl}}
        for c in ctl:
            c.observe(k, etas)
        y_prev = [f.C @ x + f.D @ u for f, x, u in zip(paper.followers, xs, us)]
        xs = [f.A @ x + f.B @ u for f, x, u in zip(paper.followers, xs, us)]
        r = paper.leader.S @ r


@pytest.mark.parametrize("N,seed", [(12, 0), (24, 3), (48, 5)])
def test_generated_scenarios_with_cycles_pass_their_certificate(N, seed):
    sc = generate_scenario(N, seed, feedthrough=2)
    d = design(sc)
    assert d.ok
    # it really has cycles: some eigenvalue phi of mu Lbar is off 1
    assert np.max(np.abs(d.phis - 1)) > 1e-3
    assert any(np.any(f.D != 0) for f in sc.followers)
    tr = simulate(sc, d, 600)
    assert tr.max_error()[-1] < 1e-3 * tr.max_error()[0]


@pytest.mark.parametrize(
    "change,law,match",
    [
        ("B", "state", r"agent 3 \(vehicle3\): Assumption 2: \(A, B\) stabilisable fails"),
        ("C", "output", r"agent 3 \(vehicle3\): Assumption 3: \(A, C\) detectable fails"),
        ("D", "state", r"agent 3 \(vehicle3\): Assumption 5"),
    ],
)
def test_failed_assumption_names_agent_and_assumption(paper, change, law, match):
    from dataclasses import replace

    from bipform.agents.control.design import DesignError

    f = paper.followers[2]
    if change == "B":
        bad = replace(f, B=np.kron([[0], [0]], np.eye(2)))
    elif change == "C":
        bad = replace(f, C=np.kron([[0, 1]], np.eye(2)))  # velocity only: position unobservable
    else:
        # a transmission zero at z = 1: y = velocity has no steady offset to follow
        bad = replace(f, C=np.kron([[0, 1]], np.eye(2)))
    sc = replace(paper, followers=paper.followers[:2] + (bad,) + paper.followers[3:])
    with pytest.raises(DesignError, match=match):
        design(sc, law)
