"""Scale (issue 23 goal 3): what grows with N stays linear.

- generated scenarios at large N: the graph's degrees grow like log N (the per-agent message
  count and an agent's law do not grow with N), every scenario passes its certificate, and
  the generator's observer weight is the smallest candidate whose full design passes;
- many agents packed in agent processes join (one signed CONFIG query each) and step
  bit-identically to the in-memory reference.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest
from bipform.agents.control import generate as gen
from bipform.agents.control.design import design
from bipform.agents.control.graph import analyse
from bipform.agents.control.laws import agent_configs

sys.path.insert(0, str(Path(__file__).resolve().parent))


def _degrees(sc) -> tuple[np.ndarray, np.ndarray]:
    """(in-degree, out-degree) of every follower over follower -> follower links."""
    ins = np.zeros(sc.N, dtype=int)
    outs = np.zeros(sc.N, dtype=int)
    for ln in sc.links:
        if ln.src:
            ins[ln.dst - 1] += 1
            outs[ln.src - 1] += 1
    return ins, outs


@pytest.mark.slow
@pytest.mark.parametrize("N", [96, 768])
def test_generated_scenario_degrees_grow_like_log_n_and_it_passes(N):
    sc = gen.generate_scenario(N, seed=1, steps=50)
    g = analyse(sc.N, sc.links)  # structurally balanced, spanning tree (raises otherwise)
    assert sc.N == N and len(g.pinned) >= 1
    ins, outs = _degrees(sc)
    # tree (1 in-link each, except the pinned) + extra_links = 1 per agent: ~2N links
    assert len(sc.links) <= 2 * N + len(g.pinned)
    bound = 4 * math.log(N) + 4
    assert ins.max() <= bound, f"max in-degree {ins.max()} > {bound:.1f} at N={N}"
    assert outs.max() <= bound, f"max out-degree {outs.max()} > {bound:.1f} at N={N}"
    assert ins.mean() <= 2.0 and outs.mean() <= 2.0
    d = design(sc)
    assert d.ok, [c.label() for c in d.failures]
    assert np.max(np.abs(d.phis - 1)) > 1e-3  # it has cycles


def test_observer_weight_is_the_first_whose_design_passes(monkeypatch):
    """The generator checks (37) per weight R before designing: the R it keeps is the first
    candidate whose full design passes, as when every candidate was designed in full."""
    calls: list[tuple[float, bool]] = []
    real = gen._observer_passes

    def spy(S, H, R, phis):
        ok = real(S, H, R, phis)
        calls.append((R, ok))
        return ok

    monkeypatch.setattr(gen, "_observer_passes", spy)
    # (at the sizes tried, N <= 200, R = 1 passes, so no candidate is refused here; the
    # refusal side is pinned by the next test)
    sc = gen.generate_scenario(40, seed=2, steps=50)
    R_kept = float(np.asarray(sc.design.observer.R))
    assert calls and calls[-1] == (R_kept, True)
    assert all(not ok for _, ok in calls[:-1])
    assert design(sc).ok
    # every candidate the pre-check refused fails the full design's check (37) too
    import dataclasses

    from bipform.agents.control.model import frozen_array

    for R, _ in calls[:-1]:
        obs = dataclasses.replace(sc.design.observer, R=frozen_array(R))
        other = dataclasses.replace(sc, design=dataclasses.replace(sc.design, observer=obs))
        assert not design(other).ok


def test_observer_precheck_agrees_with_the_design_on_both_sides():
    """_observer_passes(R) is exactly the design's check (37): a weight it refuses makes the
    design's check (37) fail, one it accepts makes (37) pass, for weights far apart."""
    import dataclasses

    from bipform.agents.control.model import frozen_array

    sc = gen.generate_scenario(24, seed=1, steps=50)
    g = analyse(sc.N, sc.links)
    phis = np.linalg.eigvals(g.mu[:, None] * g.Lbar)
    S, H = np.asarray(sc.leader.S), np.asarray(sc.design.observer.H)
    for R in (1e-3, 1.0, 1e5):
        ok = gen._observer_passes(S, H, R, phis)
        obs = dataclasses.replace(sc.design.observer, R=frozen_array(R))
        d = design(dataclasses.replace(sc, design=dataclasses.replace(sc.design, observer=obs)))
        (check,) = [c for c in d.checks if c.name.startswith("rho(S_r - phi F H)")]
        assert check.passed == ok, R


@pytest.mark.zenoh
@pytest.mark.slow
def test_many_packed_agents_join_and_step_identically():
    """128 agents in 2 processes: more than 100 READY agents, so the join probes back off
    (probe_period > 50 ms) and every agent still joins and steps bit-identically."""
    from bipform.orchestrator.transport import RunSetup
    from bipform.orchestrator.transports.zenoh import ZenohTransport
    from test_zenoh import SECRET, assert_identical, closed_loop, reference

    N = 128
    sc = gen.generate_scenario(N, seed=1, steps=50)
    dsg = design(sc)
    ref = reference(sc, dsg, 5)
    tr = ZenohTransport(agents_per_process=N // 2, join_timeout=300)
    try:
        tr.start(RunSetup("many-1", agent_configs(sc, dsg), secret=SECRET, timeout=60))
        assert len(tr.processes) == 2
        got = closed_loop(sc, dsg, tr, 5)
        stats = tr.stats()
    finally:
        tr.close()
    assert_identical(ref, got)
    assert stats["rejected"] == {}
    assert len(stats["agents"]) == N
    assert all(p.poll() == 0 for p in tr.processes)


def test_join_probes_ask_for_a_bounded_ready_rate():
    """Every READY agent answers every probe: the probe period grows with them, so the join's
    READY traffic stays near 2,000 a second at any N (50 ms while few agents answer)."""
    from bipform.orchestrator.transports.zenoh.join import probe_period

    assert probe_period(0) == probe_period(100) == 0.05
    for n in (24, 101, 384, 768, 1536, 4000, 100000):
        period = probe_period(n)
        assert 0.05 <= period <= 1.0
        assert n / period <= max(2000.0, 100 / 0.05) or period == 1.0, n
    assert probe_period(1536) > probe_period(384) > probe_period(100)
