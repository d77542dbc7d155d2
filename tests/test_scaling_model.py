"""The step-period model of bench/msgcost.py (specs/scaling.md) and the parsing of
bench/netns_scale.py: arithmetic and text only, no timing."""

from __future__ import annotations

import json
import shlex
import sys
from dataclasses import asdict, replace
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "bench"))
import msgcost  # noqa: E402
import netns_scale  # noqa: E402

COSTS = msgcost.Costs(
    sign_meas=2.0,
    put=8.0,  # c_out = 10
    recv=30.0,
    verify_u=5.0,
    agent=60.0,
    handoff=10.0,
    wake=12.0,
    rtt={"lo": 250.0, "veth": 400.0},
    inject_overhead=700.0,
    plant=3.0,
    deg_remote=2.0,
)


def test_terms_of_a_latency_bound_layout():
    # N = 24, 12 per process, no delay, own cores: the path through the last process
    p = msgcost.predict(COSTS, msgcost.Layout(N=24, per_process=12, link="veth"))
    assert p["fanout"] == 24 * 10.0
    assert p["link"] == 400.0
    assert p["agent"] == 12 * 60.0
    assert p["fanin"] == 24 * (30.0 + 5.0) + 12.0
    # fanout + link + agent + recv (960 + 400 ... ) beats N (c_out + recv) = 960
    assert p["path"] == 240.0 + 400.0 + 720.0 + 30.0 + 24 * 5.0 + 12.0
    assert p["cpu"] == 0.0 and p["plants"] == 0.0
    assert p["T"] == p["path"]


def test_orchestrator_bound_when_fan_in_dominates():
    # 10,000 agents, 20 per process: the orchestrator's N (c_out + recv) is the longer branch
    p = msgcost.predict(COSTS, msgcost.Layout(N=10_000, per_process=20, link="lo"))
    assert 10_000 * (10.0 + 30.0) > 10_000 * 10.0 + 250.0 + 20 * 60.0 + 30.0
    assert p["path"] == 10_000 * (10.0 + 30.0) + 10_000 * 5.0 + 12.0
    assert p["T"] == pytest.approx(450_012.0)


def test_injected_delay_adds_two_delays_the_injector_and_worker_hand_offs():
    base = msgcost.predict(COSTS, msgcost.Layout(N=24, per_process=12, link="veth"))
    d = msgcost.predict(COSTS, msgcost.Layout(N=24, per_process=12, link="veth", delay_ms=5))
    assert d["link"] == 400.0 + 2 * 5000.0 + 700.0
    assert d["agent"] == 12 * (60.0 + 2 * 10.0)
    assert d["T"] - base["T"] == pytest.approx(10_000.0 + 700.0 + 12 * 20.0)


def test_shared_cores_bound_and_plants():
    lay = msgcost.Layout(N=384, per_process=192, link="veth", cores=2, plants=True)
    p = msgcost.predict(COSTS, lay)
    work = 384 * (10.0 + 30.0 + 5.0) + 384 * (60.0 + 2.0 * 30.0)
    assert p["cpu"] == pytest.approx(work / 2)
    assert p["plants"] == 384 * 3.0
    assert p["T"] == pytest.approx(max(p["path"], p["cpu"]) + 384 * 3.0)
    # with one core the CPU bound doubles
    assert msgcost.predict(COSTS, replace(lay, cores=1))["cpu"] == pytest.approx(work)


def test_layout_and_costs_are_checked():
    with pytest.raises(KeyError, match="wan"):
        msgcost.predict(COSTS, msgcost.Layout(N=6, per_process=1, link="wan"))
    with pytest.raises(ValueError, match="per_process"):
        msgcost.Layout(N=6, per_process=0)
    with pytest.raises(ValueError, match="delay_ms"):
        msgcost.Layout(N=6, per_process=1, delay_ms=-1)
    with pytest.raises(ValueError, match="Costs.recv"):
        replace(COSTS, recv=float("nan"))
    with pytest.raises(ValueError, match="rtt"):
        replace(COSTS, rtt={})
    lay = msgcost.Layout(N=10, per_process=4)
    assert (lay.K, lay.processes) == (4, 3)
    assert msgcost.Layout(N=3, per_process=8).K == 3


def test_costs_round_trip_through_the_json_of_msgcost():
    text = json.dumps({"agents": 24, "costs": asdict(COSTS)})
    assert msgcost.costs_from(json.loads(text)) == COSTS
    assert COSTS.out == 10.0


def test_parse_agent_command_and_result_lines():
    line = (
        "CMD bipform agent --run scale-1 --agent 1,2,3 --connect tcp/10.213.0.1:7501 "
        "--host-name B2 --inject delay=5 --key-file '/tmp/a b/run.agents-1,2,3.key'\n"
    )
    kind, (host, argv) = netns_scale.parse_line(line)
    assert kind == "cmd" and host == "B2"
    assert argv[: len(netns_scale.CLI)] == list(netns_scale.CLI)
    assert argv[len(netns_scale.CLI) :] == shlex.split(line[4:])[1:]
    assert argv[-1] == "/tmp/a b/run.agents-1,2,3.key"
    kind, (host, _) = netns_scale.parse_line("CMD bipform agent --run r --agent 4")
    assert kind == "cmd" and host is None
    res = {"N": 24, "per_process": 12, "hosts": 2, "delay_ms": 5.0, "periods_us": [1.0, 2.0]}
    assert netns_scale.parse_line("RESULT " + json.dumps(res)) == ("result", res)
    assert netns_scale.parse_line("bipform: run scale-1: start these ...") is None
    with pytest.raises(ValueError, match="periods_us"):
        netns_scale.parse_line('RESULT {"N": 24}')
    with pytest.raises(ValueError, match="not a bipform command"):
        netns_scale.parse_line("CMD rm -rf /")
    with pytest.raises(ValueError, match="--host-name without"):
        netns_scale.parse_line("CMD bipform agent --host-name")


def test_split_hosts_is_contiguous_and_even():
    got = netns_scale.split_hosts(list(range(1, 11)), ["B1", "B2", "B3"])
    assert [got[i] for i in range(1, 11)] == ["B1"] * 4 + ["B2"] * 3 + ["B3"] * 3
    assert netns_scale.split_hosts([1, 2], []) == {}


def test_summarize():
    s = netns_scale.summarize([4000.0, 1000.0, 2000.0, 3000.0, 10_000.0])
    assert s["median_us"] == 3000.0
    assert s["mean_us"] == 4000.0
    assert s["p90_us"] == 10_000.0
    assert s["steps_per_s"] == 250.0
    with pytest.raises(ValueError):
        netns_scale.summarize([])


def test_harness_skips_with_the_reason_without_network_namespaces(monkeypatch, capsys):
    import netns  # tests/netns.py, as the harness imports it

    monkeypatch.setattr(netns, "netns_unavailable", lambda: "needs root (ip netns, veth, bridge)")
    assert netns_scale.main(["--sizes", "24", "--hosts", "2", "--delays", "0"]) == 0
    out = capsys.readouterr().out
    assert out.strip() == "netns_scale: skipped: needs root (ip netns, veth, bridge)"
