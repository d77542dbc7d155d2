"""The Injector's delay, measured on each message's own put and send timestamps.

``--inject delay=d`` is the emulated one-way delay of the latency benchmark
(bench/latency.py, README "Performance"): every message must go out no earlier than d after
it was put, messages put together must go out together (one timer heap, not one sleep per
message, which would stretch a burst of n messages to n d), a key's messages keep their
order, and the lateness the Injector reports is the lateness its sends show.
"""

from __future__ import annotations

import random
import statistics
import sys
import threading
import time
from pathlib import Path

import pytest
from bipform.agents.peer.faults import Injector, InjectSpec

D = 0.020  # s
BURST = 100  # messages put at once; one sleep per message would need BURST * D = 2 s


def _burst_run(inj: Injector, keys: int, bursts: int) -> list[tuple[str, int, float, float]]:
    """``bursts`` bursts of ``BURST`` messages over ``keys`` keys; (key, n, put, sent) each."""
    sent: dict[tuple[str, int], float] = {}
    order: dict[str, list[int]] = {}
    lock = threading.Lock()
    puts: list[tuple[str, int, float]] = []

    def sender(key: str, n: int):
        def send() -> None:
            t = time.monotonic()
            with lock:
                sent[(key, n)] = t
                order.setdefault(key, []).append(n)

        return send

    for b in range(bursts):
        for m in range(BURST):
            key, n = f"k{m % keys}", b * BURST + m
            t = time.monotonic()
            inj.put(key, sender(key, n))
            puts.append((key, n, t))
        time.sleep(D / 2)  # the next burst while this one is still held
    assert inj.flush(30.0), "the Injector did not send everything within 30 s"
    for key, ns in order.items():
        assert ns == sorted(ns), f"{key}: messages of one key sent out of order"
    return [(key, n, t, sent[(key, n)]) for key, n, t in puts]


def test_each_message_goes_out_d_after_its_put_and_a_burst_goes_out_together():
    inj = Injector(InjectSpec(delay=D), "test")
    try:
        got = _burst_run(inj, keys=7, bursts=5)
    finally:
        inj.close()
    late = [sent - put - D for _, _, put, sent in got]
    assert len(got) == 5 * BURST and inj.counts["messages"] == 5 * BURST
    assert min(late) >= 0.0, f"a message went out {-min(late) * 1e3:.3f} ms early"
    # one sleep per message would put the last message of a burst (BURST - 1) * D late
    assert max(late) < (BURST - 1) * D / 4, f"a message went out {max(late) * 1e3:.1f} ms late"
    assert statistics.median(late) < D, f"median lateness {statistics.median(late) * 1e3:.1f} ms"
    # the reported lateness (this thread's wake-up) is the one the timestamps show
    assert inj.counts["late_max_ms"] <= max(late) * 1e3 + 1e-3
    assert 0.0 <= inj.counts["late_mean_ms"] <= statistics.fmean(late) * 1e3 + 1e-3
    assert inj.counts["delayed"] == 5 * BURST
    assert abs(inj.counts["max_delay_ms"] - D * 1e3) < 1e-6


def test_jitter_stays_within_delay_plus_jitter_and_keeps_each_keys_order():
    jitter = 0.010
    inj = Injector(InjectSpec(delay=D, jitter=jitter, seed=3), "test")
    try:
        got = _burst_run(inj, keys=3, bursts=2)
    finally:
        inj.close()
    delays = [sent - put for _, _, put, sent in got]
    assert min(delays) >= D, f"a message went out {(D - min(delays)) * 1e3:.3f} ms early"
    # a key's order can hold a message back to the due time of the one before it
    # (<= delay + jitter after that one's put), never more than a burst's own spread later
    assert inj.counts["max_delay_ms"] <= (D + jitter) * 1e3 + 1e-6
    assert statistics.median(delays) < D + jitter + D


def test_a_message_due_sooner_than_the_one_waited_for_goes_out_on_time():
    """The thread is woken only when a put changes the heap's head: a message due sooner
    than the one it sleeps for must still go out at its own due time."""
    delay = 0.5
    spec = None
    for seed in range(100):  # a seed whose first draw holds back and whose second does not
        rng = random.Random(f"bipform-inject/{seed}/test")
        if rng.random() < 0.5 <= rng.random():
            spec = InjectSpec(delay=delay, reorder=0.5, seed=seed)
            break
    assert spec is not None
    inj = Injector(spec, "test")
    out: dict[str, float] = {}
    try:
        t0 = time.monotonic()
        inj.put("a", lambda: out.setdefault("held", time.monotonic()))  # due 2 delay + 1 ms
        time.sleep(0.01)  # the thread now sleeps until then
        t1 = time.monotonic()
        inj.put("b", lambda: out.setdefault("next", time.monotonic()))  # due delay
        assert inj.flush(10.0)
    finally:
        inj.close()
    assert inj.counts["held_back"] == 1
    assert out["held"] - t0 >= 2 * delay + 0.001
    assert delay <= out["next"] - t1 < delay + 0.4, f"sent {out['next'] - t1:.3f} s after its put"
    assert out["next"] < out["held"]
    assert inj.counts["overtaken"] == 1  # "held" went out after a message put later


@pytest.mark.zenoh
def test_delayed_packed_run_is_bit_identical_and_stays_direct():
    """``--inject delay`` on the orchestrator and on agents packed three to a process (so
    ETAs between hosted agents are delayed in process too): the replies of every step are
    the reference's, bit for bit; every agent handles its steps in the Zenoh callback
    (direct mode); every message was held at least the delay."""
    pytest.importorskip("zenoh")
    sys.path.insert(0, str(Path(__file__).parent))
    from bipform.agents.control.laws import agent_configs
    from bipform.orchestrator.transport import RunSetup
    from bipform.orchestrator.transports.zenoh import ZenohTransport
    from test_zenoh import assert_identical, closed_loop, load, reference

    steps = 40
    scenario, dsg = load("paper_example.toml")
    ref = reference(scenario, dsg, steps)
    tr = ZenohTransport(
        agents="spawn",
        agents_per_process=3,
        inject="delay=3",
        agent_inject="delay=3,jitter=2,seed=5",
    )
    try:
        tr.start(RunSetup("delayed-packed", agent_configs(scenario, dsg), timeout=10))
        got = closed_loop(scenario, dsg, tr, steps)
        stats = tr.stats()
    finally:
        tr.close()
    assert_identical(ref, got)
    assert set(stats["direct_from"]) == {"1", "4"}, stats["direct_from"]  # both processes
    inj = stats["inject"]
    assert set(inj) == {"orchestrator", "1", "4"}, inj
    for who, counts in inj.items():
        assert counts["messages"] > steps and counts["delayed"] == counts["messages"], who
        assert counts["max_delay_ms"] >= 3.0 and counts["late_max_ms"] >= 0.0, who
    assert inj["orchestrator"]["max_delay_ms"] == 3.0
    assert 3.0 <= inj["1"]["max_delay_ms"] <= 5.0
