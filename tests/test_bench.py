"""bench/run.py's FMU-step timing (issue 23, goal 4): the ``libcosim`` row and the FMU part of
the ``local`` row are timed by one protocol (``_chunk_timing``) on the same FMUs and the same
number of steps, pinned to one CPU; a preempted chunk does not move the figure."""

from __future__ import annotations

import importlib.util
import os
import threading
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def bench():
    spec = importlib.util.spec_from_file_location("bipform_bench_run", ROOT / "bench" / "run.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


class _FakeClock:
    """perf_counter for _chunk_timing: each step costs 1 s per FMU, one chunk is preempted."""

    def __init__(self, n_fmus: int, slow_call: int) -> None:
        self.now = 0.0
        self.n_fmus = n_fmus
        self.calls: list[int] = []
        self.slow_call = slow_call

    def __call__(self) -> float:
        return self.now

    def step(self, n: int) -> None:
        self.calls.append(n)
        self.now += n * self.n_fmus
        if len(self.calls) == self.slow_call:
            self.now += 1e6  # the scheduler ran something else meanwhile


@pytest.mark.parametrize("n_fmus", [1, 7, 25, 97, 385])
def test_chunk_timing_takes_the_fastest_chunk_and_times_the_same_fmu_steps(
    bench, monkeypatch, n_fmus
):
    clock = _FakeClock(n_fmus, slow_call=3)
    monkeypatch.setattr(bench.time, "perf_counter", clock)
    out = bench._chunk_timing(clock.step, n_fmus, prefix="fmu_")
    warmup, *chunks = clock.calls
    chunk = out["fmu_chunk_steps"]
    assert chunks == [chunk] * out["fmu_chunks"]
    assert chunk == max(1, bench.CHUNK_FMU_STEPS // n_fmus)
    # the same FMU-steps whatever the scenario (to a chunk), a tenth as many to warm up first
    timed = len(chunks) * chunk * n_fmus
    assert bench.TIMED_FMU_STEPS - chunk * n_fmus < timed <= bench.TIMED_FMU_STEPS
    assert warmup == max(1, len(chunks) * chunk // 10)
    # one FMU-step costs 1 s here: the preempted chunk moves neither the fastest nor the median
    assert out["fmu_step_us"] == pytest.approx(1e6)
    assert out["fmu_step_us_median"] == pytest.approx(1e6)


def test_pinning_holds_for_the_threads_started_after_it(bench):
    if not hasattr(os, "sched_getaffinity"):
        pytest.skip("no CPU affinity on this platform")
    seen: dict[str, object] = {}

    def pinned() -> None:  # in a thread of its own: the test process stays unpinned
        seen["cpu"] = bench._pin_one_cpu()
        seen["self"] = os.sched_getaffinity(0)
        child = threading.Thread(target=lambda: seen.update(child=os.sched_getaffinity(0)))
        child.start()
        child.join()

    allowed = os.sched_getaffinity(0)
    t = threading.Thread(target=pinned)
    t.start()
    t.join()
    assert seen["cpu"] == max(allowed)
    assert seen["self"] == seen["child"] == {max(allowed)}
    assert os.sched_getaffinity(0) == allowed


def test_local_and_libcosim_rows_time_the_same_fmus_alike(bench):
    pytest.importorskip("libcosimpy")
    # each in a process of its own, as make bench runs them (a row pins its process)
    loc = bench._child("local", "paper", 20)
    lc = bench._child("libcosim", "paper", 20)
    assert "error" not in loc and "error" not in lc, (loc, lc)
    for key in ("fmu_chunks", "fmu_chunk_steps", "cpu"):
        assert loc[key] == lc[key]
    for r in (loc, lc):
        assert 0 < r["fmu_step_us"] <= r["fmu_step_us_median"]
        assert r["fmu_step_cpu_us"] > 0
    # libcosim's rate is its fastest chunk's, the figure its spread is pinned on
    assert lc["steps_per_s"] == pytest.approx(1e6 / (lc["fmu_step_us"] * 7))
