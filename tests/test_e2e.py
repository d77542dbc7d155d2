"""End to end: real FMUs, real Zenoh peer processes, real MCAP files, compared bit for bit."""

from __future__ import annotations

import numpy as np
import pytest
from bipform.agents.control.generate import generate_scenario
from bipform.orchestrator.log.mcaplog import McapLogger, read_log
from bipform.orchestrator.log.verify import verify_log
from bipform.orchestrator.master import run
from bipform.orchestrator.transport import LocalTransport
from bipform.orchestrator.transports.zenoh import ZenohTransport

pytestmark = [pytest.mark.fmu, pytest.mark.zenoh]


def _signals(path):
    """{topic: (steps, values)} of every channel of a log."""
    log = read_log(path)
    assert not log.truncated
    return {t: (ch.steps.copy(), ch.values.copy()) for t, ch in log.channels.items()}


def assert_same_signals(a, b):
    sa, sb = _signals(a), _signals(b)
    assert set(sa) == set(sb)
    for topic in sa:
        assert np.array_equal(sa[topic][0], sb[topic][0]), topic
        # bit for bit: the same float64 values, not merely close
        assert sa[topic][1].tobytes() == sb[topic][1].tobytes(), topic


def _run(sc, path, transport, tmp_path, steps):
    res = run(
        sc,
        steps=steps,
        transport=transport,
        observers=[McapLogger(path)],
        fmu_dir=tmp_path / "fmus",
    )
    assert res.status == "ok", res.error
    return res


@pytest.mark.parametrize("law", ["state", "output"])
def test_paper_example_over_zenoh_equals_in_process_bit_for_bit(paper, law, tmp_path):
    from dataclasses import replace

    sc = replace(paper, run=replace(paper.run, law=law))
    local, zen = tmp_path / "local.mcap", tmp_path / "zenoh.mcap"
    _run(sc, local, LocalTransport(), tmp_path, 100)
    res = _run(sc, zen, ZenohTransport(timeout=10), tmp_path, 100)
    assert res.stats["transport"] == "zenoh"
    assert_same_signals(local, zen)
    rep = verify_log(zen)  # replay against the reference simulation: 1e-9 relative
    assert rep.ok, rep.table()
    assert rep["replay"].value < 1e-9
    assert read_log(zen).run["transport"] == "zenoh"


@pytest.mark.slow
def test_generated_48_agents_packed_processes_equal_in_process(tmp_path):
    sc = generate_scenario(48, seed=7, feedthrough=3, law="output")
    local, zen = tmp_path / "local.mcap", tmp_path / "zenoh.mcap"
    _run(sc, local, LocalTransport(), tmp_path, 60)
    tr = ZenohTransport(agents_per_process=24, timeout=20)
    _run(sc, zen, tr, tmp_path, 60)
    assert len(tr.processes) == 2  # 48 controller peers packed into two processes
    assert_same_signals(local, zen)
    rep = verify_log(zen, tol=1e9)  # 60 steps: not yet converged; everything else must hold
    bad = [c.name for c in rep.checks if not c.passed and c.name not in ("formation",)]
    assert not bad, rep.table()
