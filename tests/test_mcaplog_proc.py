"""The log process (logproc.ProcessLogger): the bytes of the in-process logger, its errors with
the same text, and what a killed orchestrator leaves behind."""

from __future__ import annotations

import dataclasses
import os
import signal
import subprocess
import sys
import textwrap

import numpy as np
import pytest
from bipform.agents.control.design import design
from bipform.agents.control.refsim import simulate
from bipform.orchestrator.log.logproc import ProcessLogger
from bipform.orchestrator.log.mcaplog import LogError, McapLogger, read_log
from bipform.orchestrator.log.testing import records_from_trajectory, refsim_run_info
from bipform.orchestrator.observers import RunResult

STEPS = 80


@pytest.fixture(autouse=True)
def _pinned_clock(monkeypatch):
    # the log's started_utc / finished_utc: the same second in both writers
    monkeypatch.setenv("SOURCE_DATE_EPOCH", "1765000000")


def _write(cls, path, sc, recs, *, steps=STEPS, **options):
    lg = cls(path, flush_interval=None, chunk_size=16 * 1024, **options)
    lg.start(refsim_run_info(sc, design(sc), steps=steps, run_id="same-run"))
    for rec in recs:
        lg.step_complete(rec.k, rec)
    lg.finish(RunResult("ok", len(recs), stats={"transport": "refsim", "rejected": {}}))
    return lg


def _records(sc, steps=STEPS):
    d = design(sc)
    return records_from_trajectory(sc, d, simulate(sc, d, steps))


@pytest.mark.parametrize("views", [True, False])
@pytest.mark.parametrize("which", ["paper", "paper_output"])
def test_the_log_process_writes_the_bytes_of_the_in_process_logger(tmp_path, request, which, views):
    sc = request.getfixturevalue(which)
    recs = _records(sc)
    secret = b"s" * 32
    a = _write(McapLogger, tmp_path / "a.mcap", sc, recs, seal_secret=secret, views=views)
    b = _write(ProcessLogger, tmp_path / "b.mcap", sc, recs, seal_secret=secret, views=views)
    data = (tmp_path / "a.mcap").read_bytes()
    assert len(data) > 4 * 16 * 1024  # several chunks
    assert (tmp_path / "b.mcap").read_bytes() == data
    assert b.bytes_written == a.bytes_written == len(data)
    assert b.steps_logged == STEPS and b.final_path == tmp_path / "b.mcap"


def test_odd_steps_go_whole_and_read_back_the_same(tmp_path, paper):
    """A NaN (the packed buffer), a float32 vector and a short vector (pickled): the general
    encoder's bytes in both writers."""
    recs = _records(paper, 12)
    recs[3].y[1][0] = np.nan
    recs[4].x[0][1] = -np.inf
    recs[5] = dataclasses.replace(recs[5], u=[u.astype(np.float32) for u in recs[5].u])
    recs[6] = dataclasses.replace(recs[6], x=[recs[6].x[0][:2], *recs[6].x[1:]])
    _write(McapLogger, tmp_path / "a.mcap", paper, recs, steps=12)
    _write(ProcessLogger, tmp_path / "b.mcap", paper, recs, steps=12)
    assert (tmp_path / "b.mcap").read_bytes() == (tmp_path / "a.mcap").read_bytes()
    log = read_log(tmp_path / "b.mcap")
    assert np.isnan(log.agent(2, "y")[3][0]) and log.agent(1, "x")[4][1] == -np.inf


def test_a_start_error_is_the_in_process_text(tmp_path, paper):
    path = tmp_path / "taken.mcap"
    path.write_bytes(b"another run")
    info = refsim_run_info(paper, design(paper), steps=3)
    with pytest.raises(LogError) as inproc:
        McapLogger(path, overwrite=False).start(info)
    lg = ProcessLogger(path, overwrite=False)
    with pytest.raises(LogError) as proc:
        lg.start(info)
    assert str(proc.value) == str(inproc.value)
    assert lg.finished and lg._proc.poll() is not None  # the child is gone
    assert path.read_bytes() == b"another run"


_FULL_DISK = textwrap.dedent(
    """
    import os, resource, signal, sys
    from bipform.agents.control.design import design
    from bipform.agents.control.refsim import simulate
    from bipform.orchestrator.log.logproc import ProcessLogger
    from bipform.orchestrator.log.mcaplog import LogError, McapLogger
    from bipform.orchestrator.log.testing import records_from_trajectory, refsim_run_info
    from bipform.orchestrator.observers import RunResult
    from bipform.orchestrator.spec import load_scenario

    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # EFBIG instead of a kill
    cap = 256 * 1024
    resource.setrlimit(resource.RLIMIT_FSIZE, (cap, cap))
    sc = load_scenario(sys.argv[1])
    d = design(sc)
    recs = records_from_trajectory(sc, d, simulate(sc, d, 400))
    for cls in (McapLogger, ProcessLogger):
        path = os.path.join(sys.argv[2], cls.__name__ + ".mcap")
        lg = cls(path, flush_interval=None, chunk_size=16 * 1024, atomic=True)
        lg.start(refsim_run_info(sc, d, steps=400))
        err = None
        try:
            for rec in recs:
                lg.step_complete(rec.k, rec)
        except LogError as exc:
            err = str(exc)
        try:  # the log process may say it only here: the pipe held the steps after it
            lg.finish(RunResult("error", 400, error=err))
        except LogError as exc:
            assert err is None
            err = str(exc)
        print(repr(err.replace(path, "LOG") if err else None), str(lg.final_path) == path, flush=True)
    """
)


def test_a_full_disk_in_the_log_process_is_the_in_process_error(tmp_path, specs_dir):
    """RLIMIT_FSIZE (inherited by the log process): the same LogError text, naming the
    step and the steps on disk, and the log is published and readable up to them."""
    r = subprocess.run(
        [sys.executable, "-c", _FULL_DISK, str(specs_dir / "paper_example.toml"), str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert r.returncode == 0, r.stderr
    inproc, proc = r.stdout.splitlines()
    assert proc == inproc, r.stdout
    assert proc.endswith(" True")  # published under its name
    assert "LOG: cannot write step " in proc and "File too large [EFBIG]" in proc, proc
    assert "are on disk and readable" in proc
    log = read_log(tmp_path / "ProcessLogger.mcap")
    assert log.truncated and log.complete_steps() > 0
    assert not list(tmp_path.glob("*.partial"))


_KILLED = textwrap.dedent(
    """
    import sys
    from bipform.agents.control.design import design
    from bipform.agents.control.refsim import simulate
    from bipform.orchestrator.log.logproc import ProcessLogger
    from bipform.orchestrator.log.testing import records_from_trajectory, refsim_run_info
    from bipform.orchestrator.spec import load_scenario

    sc = load_scenario(sys.argv[1])
    d = design(sc)
    recs = records_from_trajectory(sc, d, simulate(sc, d, 100))
    lg = ProcessLogger(sys.argv[2], atomic=True, flush_interval=None)
    lg.start(refsim_run_info(sc, d, steps=100))
    for r in recs[:70]:
        lg.step_complete(r.k, r)
    print("logged", lg.steps_logged, lg._proc.pid, lg.writing_path, flush=True)
    sys.stdin.read()  # wait here, mid-run, until killed
    """
)


@pytest.mark.skipif(not hasattr(signal, "SIGKILL"), reason="needs SIGKILL")
def test_a_killed_orchestrator_leaves_every_handed_step_in_the_partial_log(tmp_path, specs_dir):
    """The log process outlives its parent's SIGKILL long enough to write every step it was
    handed (the in-process logger loses its open chunk) and leaves the .partial file."""
    path = tmp_path / "killed.mcap"
    proc = subprocess.Popen(
        [sys.executable, "-c", _KILLED, str(specs_dir / "paper_example.toml"), str(path)],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        _, logged, child, partial = proc.stdout.readline().split()
        assert logged == "70"
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.stdin.close()
        proc.stdout.close()
    _wait_gone(int(child))
    assert not path.exists()
    log = read_log(partial)
    assert log.truncated and log.result is None
    assert log.complete_steps() == 70
    for ch in log.channels.values():
        assert ch.steps.tolist() == list(range(70)), ch.topic


def _wait_gone(pid: int, timeout: float = 120.0) -> None:
    import time

    end = time.monotonic() + timeout
    while time.monotonic() < end:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return
        # a zombie (its parent was killed; init reaps it): gone for our purpose
        try:
            with open(f"/proc/{pid}/stat") as f:
                if f.read().split(") ")[-1].startswith("Z"):
                    return
        except FileNotFoundError:
            return
        time.sleep(0.1)
    raise AssertionError(f"the log process {pid} is still running")


def test_an_interrupted_hand_over_is_completed_not_repeated(tmp_path, paper):
    """The master calls step_complete(k) again after an interrupt inside it: a step already
    handed over is not sent twice, a half-written one is finished first."""
    recs = _records(paper, 10)
    a = _write(McapLogger, tmp_path / "a.mcap", paper, recs, steps=10)
    lg = ProcessLogger(tmp_path / "b.mcap", flush_interval=None, chunk_size=16 * 1024)
    lg.start(refsim_run_info(paper, design(paper), steps=10, run_id="same-run"))
    for rec in recs[:5]:
        lg.step_complete(rec.k, rec)
    real_write = os.write
    calls = []

    def cut(fd, data):  # a few bytes of the step written, then "Ctrl-C" before the rest
        calls.append(len(data))
        if len(calls) == 1:
            return real_write(fd, bytes(data[:7]))
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real_write(fd, data)

    os.write = cut  # type: ignore[assignment]
    try:
        with pytest.raises(KeyboardInterrupt):
            lg.step_complete(5, recs[5])
    finally:
        os.write = real_write  # type: ignore[assignment]
    lg.step_complete(5, recs[5])  # the master's retry
    lg.step_complete(4, recs[4])  # an old step: nothing
    for rec in recs[6:]:
        lg.step_complete(rec.k, rec)
    lg.finish(RunResult("ok", 10, stats={"transport": "refsim", "rejected": {}}))
    assert a.bytes_written == lg.bytes_written
    assert (tmp_path / "b.mcap").read_bytes() == (tmp_path / "a.mcap").read_bytes()


@pytest.mark.slow
def test_ctrl_c_while_the_pipe_is_full_lands_between_two_steps(tmp_path):
    """Backpressure: the log process is stopped, the pipe fills and the hand-over of a step
    (more than the pipe's atomic 4 KiB at N = 24) blocks part-written; a Ctrl-C then must
    not cut the frame (a partial count lost to the interrupt would make the retry write
    bytes twice): it is raised once the step is in the pipe, and the log is the in-process
    logger's byte for byte."""
    import threading
    import time

    from bipform.agents.control.generate import generate_scenario

    sc = generate_scenario(24, seed=1)
    recs = _records(sc, 400)
    _write(McapLogger, tmp_path / "a.mcap", sc, recs, steps=400)
    lg = ProcessLogger(tmp_path / "b.mcap", flush_interval=None, chunk_size=16 * 1024)
    lg.start(refsim_run_info(sc, design(sc), steps=400, run_id="same-run"))
    child = lg._proc.pid
    os.kill(child, signal.SIGSTOP)

    def interrupt() -> None:
        time.sleep(2.0)  # the pipe (1 MiB, ~6 KB a step) is full long before
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(0.5)
        os.kill(child, signal.SIGCONT)

    th = threading.Thread(target=interrupt)
    th.start()
    interrupted_at = None
    k = 0
    try:
        while k < len(recs):
            try:
                lg.step_complete(k, recs[k])
                k += 1
            except KeyboardInterrupt:
                assert interrupted_at is None
                interrupted_at = k  # the master's retry: the same step again
    finally:
        os.kill(child, signal.SIGCONT)
        th.join(10)
    lg.finish(RunResult("ok", len(recs), stats={"transport": "refsim", "rejected": {}}))
    assert interrupted_at is not None and 150 < interrupted_at < 400
    assert (tmp_path / "b.mcap").read_bytes() == (tmp_path / "a.mcap").read_bytes()


def test_an_interrupt_before_the_frame_is_written_leaves_the_step_to_the_retry(tmp_path, paper):
    """An interrupt can land as the hand-over's write begins (a Python call checks for
    signals on entry): the step must then not count as handed over, so the master's retry
    sends it (it was lost: the count went up before the frame was recorded)."""
    recs = _records(paper, 10)
    _write(McapLogger, tmp_path / "a.mcap", paper, recs, steps=10)
    lg = ProcessLogger(tmp_path / "b.mcap", flush_interval=None, chunk_size=16 * 1024)
    lg.start(refsim_run_info(paper, design(paper), steps=10, run_id="same-run"))
    for rec in recs[:5]:
        lg.step_complete(rec.k, rec)
    real_send = lg._send
    calls = []

    def interrupted(*args, **kwargs):
        calls.append(1)
        if len(calls) == 1:
            raise KeyboardInterrupt  # on entry, before anything is written
        return real_send(*args, **kwargs)

    lg._send = interrupted  # type: ignore[method-assign]
    with pytest.raises(KeyboardInterrupt):
        lg.step_complete(5, recs[5])
    for rec in recs[5:]:  # the master's retry of 5, then the rest
        lg.step_complete(rec.k, rec)
    lg.finish(RunResult("ok", 10, stats={"transport": "refsim", "rejected": {}}))
    assert (tmp_path / "b.mcap").read_bytes() == (tmp_path / "a.mcap").read_bytes()
