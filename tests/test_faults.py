"""Fault injection, end to end: real FMUs, real Zenoh peers, real MCAP logs, real processes.

Run alone with ``pytest -m faults``. Every test starts ``tests/faults/harness.py`` as its own
process: the paper's example (six agents, 120 steps) co-simulated by the lock-step master
with FMU plants, one Zenoh peer process per controller (127.0.0.1, multicast scouting off)
and an MCAP log written step by step. The harness injects one fault when step k is complete
(or the spec brings a faulty FMU, ``tests/faults/faultyplant.py``, or an intruder peer,
``tests/faults/intruder.py``, joins the run). Each test then asserts, from outside:

- the run ends (or, for forged / replayed / malformed traffic, continues to the end) within
  the stated bound, and the error names the participant, the link or host, and the step;
- the MCAP log is readable and ``bipform verify --json`` reports it complete up to the last
  finished step; what is in it is bit-identical to the clean run's log;
- forged, replayed and malformed messages: none is used (trajectory bit-identical to the
  clean run, every check of ``bipform verify`` passes) and every copy delivered to a
  receiver is counted under its reason in the log's ``bipform.result`` stats -- exactly as
  many as the intruder sent times the receivers of the key, so 0 were accepted;
- no process of the run (agents, intruder, harness) is left behind.

Transport-level faults without FMUs or logs are in ``tests/test_zenoh.py``. The last test
collects what the others measured into a summary (JSON at ``$BIPFORM_FAULTS_SUMMARY`` or
``<pytest basetemp>/faults_summary.json``, and a table on the terminal).
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytest.importorskip("zenoh")

pytestmark = [pytest.mark.faults, pytest.mark.zenoh, pytest.mark.fmu, pytest.mark.slow]

ROOT = Path(__file__).resolve().parent.parent
FAULTS = Path(__file__).resolve().parent / "faults"
HARNESS = FAULTS / "harness.py"
SPEC = ROOT / "specs" / "paper_example.toml"
STEPS = 120
TIMEOUT = 2.0  # s: the transport's per-step timeout in every run here
# s: what the agents get to exit after stop / abort before being terminated. An upper bound,
# not a wait: agents exit at once when told; a loaded 2-core machine once took 4.8 s, so a
# run's ending does not hinge on a few seconds (issue 22)
GRACE = 20.0
# Bounds, from the transport's documented behaviour (transports/zenoh/: stats wait <= 1 s
# after a failure, then grace, then terminate and <= 2 s, then kill), plus 2 s of slack for
# this shared 2-core machine.
END_BOUND = TIMEOUT + 1.0 + GRACE + 2.0 + 2.0
LEASE = 10.0  # s: Zenoh's default lease: the latest a peer may notice a vanished session
RUN_TIMEOUT = 120.0  # s: hard bound on one harness process
SECRETS = {
    name: bytes([n]) * 32 for n, name in enumerate(("clean", "dup", "out", "ins", "kill"), 1)
}
TAG = f"{os.getpid()}"

_SUMMARY: dict[str, dict[str, Any]] = {}


# -- helpers ----------------------------------------------------------------------------------
def _bipform_cli() -> list[str]:
    exe = shutil.which("bipform", path=str(Path(sys.executable).parent))
    return [exe] if exe else [sys.executable, "-m", "bipform.orchestrator.cli"]


def _state(pid: int) -> str | None:
    """The /proc state letter of ``pid`` (None: no such process)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError, IndexError):
        return None


def _gone(pid: int) -> bool:
    """Exited (a zombie whose parent died is as good as gone: nobody is left to reap it)."""
    return _state(pid) in (None, "Z", "X")


def leftovers(run_id: str) -> list[str]:
    """Live processes of this run: agent peers, the intruder, the harness (by command line)."""
    out = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit() or int(d.name) == os.getpid():
            continue
        try:
            args = (d / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        text = b" ".join(args).decode("utf-8", "replace")
        if run_id in text and any(
            s in text for s in ("bipform.agents.peer.main", "intruder.py", "harness.py")
        ):
            if not _gone(int(d.name)):
                out.append(f"{d.name}: {text[:160]}")
    return out


class Outcome:
    """What one harness process did, seen from outside."""

    def __init__(
        self,
        name: str,
        run_id: str,
        log: Path,
        proc: subprocess.Popen,
        out: str,
        err: str,
        status_path: Path,
        t_exit: float,
    ) -> None:
        self.name = name
        self.run_id = run_id
        self.log = log
        self.returncode = proc.returncode
        self.stdout = out
        self.stderr = err
        self.t_exit = t_exit
        text = status_path.read_text() if status_path.exists() else ""
        self.events = []
        for line in text.splitlines():
            try:
                self.events.append(json.loads(line))
            except json.JSONDecodeError:  # a line cut by the kill
                pass
        last = out.strip().splitlines()[-1] if out.strip() else ""
        self.result: dict[str, Any] | None = json.loads(last) if last.startswith("{") else None
        started = [e for e in self.events if e["event"] == "started"]
        self.started = started[0] if started else {}
        self.steps = [e for e in self.events if e["event"] == "step"]
        faults = [e for e in self.events if e["event"] == "fault"]
        self.fault = faults[0] if faults else None
        pids = list(self.started.get("pids", []))
        if self.started.get("intruder_pid"):
            pids.append(self.started["intruder_pid"])
        self.pids = pids
        # bounded wait for every process of the run to be gone
        deadline = time.monotonic() + LEASE + 5.0
        while not all(_gone(p) for p in pids) and time.monotonic() < deadline:
            time.sleep(0.01)
        self.t_gone = time.monotonic()
        self.alive = [p for p in pids if not _gone(p)]
        self.leftovers = leftovers(run_id)
        for p in self.alive:  # never leave them to the next test
            try:
                os.kill(p, signal.SIGKILL)
            except ProcessLookupError:
                pass

    def describe(self) -> str:
        return (
            f"{self.name}: harness exit {self.returncode}\n--- stdout\n{self.stdout[-3000:]}"
            f"\n--- stderr\n{self.stderr[-3000:]}"
        )

    @property
    def flushed(self) -> int:
        return self.steps[-1]["flushed"] if self.steps else -1

    @property
    def last_step(self) -> int:
        return self.steps[-1]["k"] if self.steps else -1


def run_harness(
    tmp: Path,
    name: str,
    *args: str,
    spec: Path = SPEC,
    run_id: str | None = None,
    secret: bytes | None = None,
    fmu_dir: Path,
) -> Outcome:
    run_id = run_id or f"faults-{TAG}-{name}"
    log = tmp / f"{name}.mcap"
    status = tmp / f"{name}.status.jsonl"
    argv = [
        sys.executable,
        str(HARNESS),
        str(spec),
        str(log),
        "--status",
        str(status),
        "--steps",
        str(STEPS),
        "--run-id",
        run_id,
        "--timeout",
        f"{TIMEOUT:g}",
        "--grace",
        f"{GRACE:g}",
        "--fmu-dir",
        str(fmu_dir),
        *(["--secret", secret.hex()] if secret is not None else []),
        *args,
    ]
    proc = subprocess.Popen(
        argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT
    )
    try:
        out, err = proc.communicate(timeout=RUN_TIMEOUT)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
        for line in leftovers(run_id):
            os.kill(int(line.split(":")[0]), signal.SIGKILL)
        pytest.fail(f"{name}: the harness did not end within {RUN_TIMEOUT:g} s\n{err[-3000:]}")
    t_exit = time.monotonic()
    return Outcome(name, run_id, log, proc, out, err, status, t_exit)


def verify_cli(path: Path, *, secret: bytes | None = None) -> dict[str, Any]:
    """``bipform verify --json PATH [--key KEYFILE]``: exit 0 (all pass) or 1 (a check
    failed), never 2+. ``secret``: the run's secret, written to a key file for ``--key``."""
    key: list[str] = []
    if secret is not None:
        from bipform.orchestrator.log.seal import write_key_file

        write_key_file(path.with_suffix(".key"), secret)
        key = ["--key", str(path.with_suffix(".key"))]
    r = subprocess.run(
        [*_bipform_cli(), "verify", "--json", str(path), *key],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode in (0, 1), f"bipform verify {path}: exit {r.returncode}\n{r.stderr}"
    rep = json.loads(r.stdout)
    assert (r.returncode == 0) == rep["ok"]
    rep["by_name"] = {c["name"]: c for c in rep["checks"]}
    return rep


def assert_same_signals(ref_path: Path, path: Path, steps: int) -> None:
    """Every signal of steps 0..steps-1 is bit-identical in both logs."""
    from bipform.orchestrator.log.mcaplog import expected_topics, read_log

    ref, got = read_log(ref_path), read_log(path)
    assert got.complete_steps() >= steps
    for topic in expected_topics(ref.N, ref.law):
        a, b = ref.series(topic, steps), got.series(topic, steps)
        assert a.tobytes() == b.tobytes(), (
            f"{topic} differs from the clean run at step "
            f"{int(np.flatnonzero((a != b).any(axis=1))[0])}"
        )


def record(name: str, **row: Any) -> None:
    _SUMMARY[name] = {"fault": name, **row}


def _no_orphans(o: Outcome) -> None:
    assert o.pids, f"{o.name}: the harness reported no processes\n{o.describe()}"
    assert not o.alive, f"{o.name}: processes {o.alive} still alive"
    assert not o.leftovers, f"{o.name}: left behind: {o.leftovers}"


# -- fixtures ---------------------------------------------------------------------------------
@pytest.fixture(scope="session")
def work(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("faults")


@pytest.fixture(scope="session")
def fmu_dir(work) -> Path:
    return work / "fmus"


@pytest.fixture(scope="session")
def clean(work, fmu_dir) -> Outcome:
    """The reference: the same run without a fault; a passive intruder records genuine
    messages for the replay tests (it only listens)."""
    o = run_harness(
        work,
        "clean",
        "--intruder",
        "record",
        "--connect-at",
        "20",
        "--attack-at",
        "60",
        "--capture",
        str(work / "clean.capture.jsonl"),
        secret=SECRETS["clean"],
        fmu_dir=fmu_dir,
    )
    assert o.returncode == 0 and o.result is not None, o.describe()
    assert o.result["status"] == "ok", o.describe()
    return o


@pytest.fixture(scope="session")
def faulty_fmu(work) -> Path:
    """tests/faults/faultyplant.py built with pythonfmu."""
    pythonfmu = pytest.importorskip("pythonfmu")
    out = work / "faultyplant"
    out.mkdir(exist_ok=True)
    return Path(pythonfmu.FmuBuilder.build_FMU(FAULTS / "faultyplant.py", dest=out))


def faulty_spec(faulty_fmu: Path, mode: int, step: int) -> Path:
    """specs/paper_example.toml with vehicle 3's plant the faulty pythonfmu FMU (the same
    dynamics, ``model = "given"``), failing in ``mode`` at ``step``."""
    mapping = (
        f'fmu = {{ path = "{faulty_fmu.name}", inputs = ["u1", "u2"], outputs = ["y1", "y2"], '
        'states = ["x1", "x2", "x3", "x4"], model = "given", identify_steps = 20, '
        "parameters = { a = 1.3, b = 1.0, px0 = 1.0, py0 = -2.0, "
        f"fault_step = {step}, fault_mode = {mode} }} }}"
    )
    text, n = re.subn(
        r'(?m)^(name = "vehicle3"\n)',
        lambda m: m.group(1) + mapping + "\n",
        SPEC.read_text(encoding="utf-8"),
    )
    assert n == 1, "specs/paper_example.toml: no follower named vehicle3"
    path = faulty_fmu.parent / f"faulty_mode{mode}_step{step}.toml"
    path.write_text(text, encoding="utf-8")
    return path


# -- the reference ----------------------------------------------------------------------------
def test_clean_run_verifies_and_rejects_nothing(clean):
    rep = verify_cli(clean.log, secret=SECRETS["clean"])
    assert rep["ok"], [
        (c["name"], c["figure"], c["detail"]) for c in rep["checks"] if c["status"] == "FAIL"
    ]
    assert rep["complete_up_to"] == STEPS - 1
    assert rep["by_name"]["authentic"]["figure"] == f"authentic up to step {STEPS - 1}, final seal"
    stats = _log_stats(clean.log)
    assert stats["rejected"] == {}, stats["rejected"]  # the listening intruder sent nothing
    assert set(stats["direct_from"]) == {str(i) for i in range(1, 7)}  # callbacks from k <= 1
    assert max(stats["direct_from"].values()) <= 1
    saved = clean.result["intruder"]["saved"]
    # r, eta of 1-4 and 6 (agent 5 has no out-neighbour: it puts no ETA, protocol v2),
    # u_1..6, meas_1..6
    assert len(saved["seen"]) == 1 + 5 + 6 + 6, saved
    _no_orphans(clean)
    assert all(rc == 0 for rc in clean.result["returncodes"])


def _log_stats(path: Path) -> dict[str, Any]:
    from bipform.orchestrator.log.mcaplog import read_log

    res = read_log(path).result
    assert res is not None, f"{path}: no bipform.result record"
    return res["stats"]


# -- agent processes --------------------------------------------------------------------------
def test_agent_killed_at_step_k(work, fmu_dir, clean):
    k, victim = 40, 2
    o = run_harness(
        work,
        "agent-sigkill",
        "--fault",
        "kill-agent",
        "--at",
        str(k),
        "--victim",
        str(victim),
        fmu_dir=fmu_dir,
    )
    res = o.result
    assert o.returncode == 0 and res is not None, o.describe()
    detect = res["t_error"] - res["t_fault"] if res["t_error"] else None
    end = res["t_end"] - res["t_fault"]
    rep = verify_cli(o.log)
    record(
        "agent SIGKILL",
        step=k,
        detected=detect is not None,
        detect_s=detect,
        bound_s=TIMEOUT,
        end_s=end,
        end_bound_s=END_BOUND,
        error=res["error"],
        complete_up_to=rep["complete_up_to"],
        expected_up_to=k,
        log_intact=not rep["truncated"],
        orphans=len(o.alive) + len(o.leftovers),
    )
    assert res["status"] == "error" and res["completed"] == k + 1
    err = res["error"]
    assert f"agent {victim} (vehicle{victim})" in err and f"step {k + 1}" in err, err
    assert f"pid {res['victim_pid']}" in err or f"/alive/agent/{victim}" in err, err
    assert res["error_type"] == "PeerError"
    assert detect is not None and detect <= TIMEOUT, f"detected after {detect} s"
    assert end <= END_BOUND
    # the log: finished (footer + result), complete up to step k, identical to the clean run
    assert rep["complete_up_to"] == k and not rep["truncated"]
    assert rep["by_name"]["completeness"]["status"] == "pass"
    assert rep["by_name"]["run_status"]["status"] == "FAIL"
    assert err in rep["by_name"]["run_status"]["detail"]
    assert_same_signals(clean.log, o.log, k + 1)
    assert res["returncodes"][victim - 1] == -signal.SIGKILL
    assert all(rc is not None for rc in res["returncodes"])
    _no_orphans(o)


def test_agent_hangs_sigstop(work, fmu_dir, clean):
    """A stopped peer keeps its sockets and liveliness token: only the step timeout sees it."""
    k, victim = 40, 4
    o = run_harness(
        work,
        "agent-sigstop",
        "--fault",
        "stop-agent",
        "--at",
        str(k),
        "--victim",
        str(victim),
        fmu_dir=fmu_dir,
    )
    res = o.result
    assert o.returncode == 0 and res is not None, o.describe()
    detect = res["t_error"] - res["t_fault"] if res["t_error"] else None
    end = res["t_end"] - res["t_fault"]
    rep = verify_cli(o.log)
    record(
        "agent SIGSTOP (hang)",
        step=k,
        detected=detect is not None,
        detect_s=detect,
        bound_s=TIMEOUT + 1.0,
        end_s=end,
        end_bound_s=END_BOUND,
        error=res["error"],
        complete_up_to=rep["complete_up_to"],
        expected_up_to=k,
        log_intact=not rep["truncated"],
        orphans=len(o.alive) + len(o.leftovers),
    )
    assert res["status"] == "error" and res["completed"] == k + 1
    err = res["error"]
    link = f"bipform/{o.run_id}/agent/{victim}/u"
    assert f"agent {victim} (vehicle{victim})" in err and f"step {k + 1}" in err, err
    assert link in err and f"within {TIMEOUT:g} s" in err, err
    assert res["error_type"] == "TransportTimeout"
    assert detect is not None and TIMEOUT - 0.05 <= detect <= TIMEOUT + 1.0, detect
    assert end <= END_BOUND
    assert rep["complete_up_to"] == k and not rep["truncated"]
    assert_same_signals(clean.log, o.log, k + 1)
    assert res["returncodes"][victim - 1] == -signal.SIGKILL  # close() had to kill it
    _no_orphans(o)


# -- the orchestrator -------------------------------------------------------------------------
def test_orchestrator_killed_at_step_k(work, fmu_dir, clean):
    """No finish(): the log is cut where the last chunk ended; the agents leave by themselves
    when the orchestrator's liveliness token goes."""
    k = 60
    o = run_harness(
        work,
        "orchestrator-sigkill",
        "--fault",
        "kill-orchestrator",
        "--at",
        str(k),
        secret=SECRETS["kill"],
        fmu_dir=fmu_dir,
    )
    assert o.returncode == -signal.SIGKILL, o.describe()
    assert o.fault is not None and o.fault["k"] == k
    gone = o.t_gone - o.fault["t"]
    rep = verify_cli(o.log, secret=SECRETS["kill"])
    flushed = o.fault["flushed"]
    record(
        "orchestrator SIGKILL",
        step=k,
        detected=not o.alive,
        detect_s=gone,
        bound_s=LEASE,
        end_s=gone,
        end_bound_s=LEASE,
        error="(killed: agents exit on liveliness loss)",
        complete_up_to=rep["complete_up_to"],
        expected_up_to=flushed,
        log_intact=True,
        orphans=len(o.alive) + len(o.leftovers),
    )
    assert rep["truncated"]
    assert flushed <= rep["complete_up_to"] <= k, (flushed, rep["complete_up_to"])
    up = rep["complete_up_to"]
    assert rep["by_name"]["completeness"]["figure"].startswith(f"complete up to step {up} ")
    assert rep["by_name"]["run_status"]["figure"] == "no result record"
    # the cut log is authentic up to its last sealed step: the last complete chunk's
    authentic = rep["by_name"]["authentic"]
    assert authentic["status"] == "pass", authentic
    assert authentic["figure"] == f"authentic up to step {up} (truncated)", authentic
    assert_same_signals(clean.log, o.log, up + 1)
    assert gone <= LEASE
    _no_orphans(o)


# -- sealed logs ------------------------------------------------------------------------------
def test_edited_logs_fail_authentic(work, fmu_dir, clean):
    """The clean run's log (real FMUs, Zenoh peers), edited by someone without the run's key:
    every edit fails the authentic check of ``bipform verify --key``; the 1-ulp edits and the
    re-simulated log pass every other check (only the seal tells them apart)."""
    import random

    from bipform.orchestrator.log.seal import check_seals, log_key
    from bipform.orchestrator.log.testing import rewrite_log

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from logtamper import Chunk, content_positions, explode, implode, one_ulp, uncompressed

    key = log_key(SECRETS["clean"], clean.run_id)
    data = clean.log.read_bytes()
    items = explode(data)
    assert check_seals(implode(items), key).ok  # the tool itself breaks no seal
    edits: dict[str, bytes] = {}
    for topic, k, entry in (("/agent/1/u", 10, 0), ("/agent/4/u", 77, 1), ("/agent/6/y", 119, 0)):
        edits[f"1 ulp {topic} k={k}"] = implode(one_ulp(items, topic, k, entry))
    chunks = [i for i, it in enumerate(items) if isinstance(it, Chunk)]

    def edited(fn) -> bytes:
        copy = [
            Chunk(it.compression, list(it.records)) if isinstance(it, Chunk) else it for it in items
        ]
        fn(copy)
        return implode(copy)

    def swap(it):
        r = it[chunks[1]].records
        r[10], r[11] = r[11], r[10]

    edits["two messages swapped"] = edited(swap)
    edits["a message removed"] = edited(lambda it: it[chunks[1]].records.pop(12))
    edits["a chunk removed"] = edited(lambda it: it.pop(chunks[1]))
    metadata = [i for i, it in enumerate(items) if isinstance(it, bytes) and it[0] == 0x0C]
    attachments = [i for i, it in enumerate(items) if isinstance(it, bytes) and it[0] == 0x09]

    def replace_in(index: int, old: bytes, new: bytes):
        def fn(it):
            assert old in it[index], old
            it[index] = it[index].replace(old, new, 1)

        return fn

    edits["design gain changed"] = edited(replace_in(metadata[2], b'"K1"', b'"K2"'))
    edits["result status changed"] = edited(replace_in(metadata[-1], b"ok", b"OK"))
    edits["spec attachment changed"] = edited(replace_in(attachments[0], b"vehicle", b"Vehicle"))
    edits["FMU description changed"] = edited(replace_in(attachments[1], b"fmiModel", b"fmiMOdel"))
    copy = rewrite_log(clean.log, work / "clean_mcap_writer_copy.mcap")
    edits["copied by the mcap package's Writer"] = copy.read_bytes()
    # single-byte edits of message data, metadata and attachments (sampled)
    flat = uncompressed(data)
    assert check_seals(flat, key).ok
    rng = random.Random(18)
    flips = 0
    for region, positions in content_positions(flat).items():
        for pos in rng.sample(positions, min(100, len(positions))):
            b = bytearray(flat)
            b[pos] ^= 0x01
            edits[f"byte {pos} ({region})"] = bytes(b)
            flips += 1
    accepted = [name for name, d in edits.items() if check_seals(d, key).ok]
    # the same edits through bipform verify: the 1-ulp logs pass every check but authentic
    for name in [n for n in edits if n.startswith("1 ulp")]:
        path = work / f"clean_{name.replace(' ', '_').replace('/', '_')}.mcap"
        path.write_bytes(edits[name])
        rep = verify_cli(path, secret=SECRETS["clean"])
        assert rep["failed"] == ["authentic"], (name, rep["failed"])
        assert verify_cli(path)["ok"]  # without the key nothing is caught
    # a re-simulation from other initial conditions, with the real tool, claiming the run id
    spec = work / "resimulated.toml"
    spec.write_text(
        SPEC.read_text().replace("x0 = [2.0, 1.0, 0.0, 0.0]", "x0 = [2.5, 1.0, 0.0, 0.0]")
    )
    fake = work / "resimulated.mcap"
    r = subprocess.run(
        [*_bipform_cli(), "run", str(spec), "-o", str(fake), "--steps", str(STEPS)]
        + ["--transport", "local", "--run-id", clean.run_id, "--no-progress"]
        + ["--fmu-dir", str(fmu_dir / "resimulated")],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr
    rep = verify_cli(fake, secret=SECRETS["clean"])
    assert rep["failed"] == ["authentic"], rep["failed"]
    tried = len(edits) + 1
    record(
        "log edited without the run's key",
        step=None,
        detected=not accepted,
        detect_s=None,
        bound_s=None,
        end_s=None,
        end_bound_s=None,
        error=f"authentic FAIL on {tried - len(accepted)} of {tried} edited logs "
        f"({flips} single-byte edits)",
        complete_up_to=STEPS - 1,
        expected_up_to=STEPS - 1,
        log_intact=True,
        orphans=0,
        forged_sent=tried,
        forged_deliveries=tried,
        forged_accepted=len(accepted),
    )
    assert not accepted, accepted[:5]


# -- FMUs -------------------------------------------------------------------------------------
@pytest.fixture(scope="session")
def dostep_failure(work, fmu_dir, faulty_fmu) -> tuple[Outcome, int]:
    k = 50
    spec = faulty_spec(faulty_fmu, 1, k)
    return run_harness(work, "fmu-dostep-fails", spec=spec, fmu_dir=fmu_dir), k


def test_fmu_dostep_fails_at_step_k(dostep_failure, clean):
    o, k = dostep_failure
    res = o.result
    assert o.returncode == 0 and res is not None, o.describe()
    end = res["t_end"] - res["t_last_step"]
    rep = verify_cli(o.log)
    record(
        "FMU doStep fails",
        step=k,
        detected=res["status"] == "error",
        detect_s=None,
        bound_s=None,
        end_s=end,
        end_bound_s=END_BOUND,
        error=res["error"],
        complete_up_to=rep["complete_up_to"],
        expected_up_to=k - 1,
        log_intact=not rep["truncated"],
        orphans=len(o.alive) + len(o.leftovers),
    )
    assert res["status"] == "error" and res["completed"] == k
    err = res["error"]
    assert "vehicle3" in err and "doStep" in err and f"step {k}" in err, err
    assert end <= END_BOUND
    assert rep["complete_up_to"] == k - 1 and not rep["truncated"]
    assert rep["by_name"]["completeness"]["status"] == "pass"
    assert err in rep["by_name"]["run_status"]["detail"]
    assert_same_signals(clean.log, o.log, k)  # the pythonfmu plant computes the same numbers
    _no_orphans(o)


def test_fmu_failure_aborts_the_agents(dostep_failure):
    """The master tells the transport (``fail(reason)``) that the run failed outside it: the
    agents are aborted (exit 1), not told that the run completed."""
    o, _ = dostep_failure
    assert o.result is not None
    assert o.result["returncodes"] == [1] * 6  # CONTROL abort -> exit 1, as after an agent fault


def test_fmu_failure_carries_the_fmus_own_log(dostep_failure):
    """vehicle3 is not the last FMU set up: its log must not go to another plant (fmpy's
    FMI 2 logger proxy is process-wide)."""
    o, k = dostep_failure
    assert o.result is not None
    assert f"FMU log: faultyplant: injected doStep failure at step {k}" in o.result["error"]


@pytest.mark.parametrize(
    "mode, sig", [(2, signal.SIGABRT), (3, signal.SIGSEGV)], ids=["abort", "segv"]
)
def test_fmu_crashes_its_host_process(work, fmu_dir, faulty_fmu, clean, mode, sig):
    k = 50
    spec = faulty_spec(faulty_fmu, mode, k)
    name = f"fmu-crash-{signal.Signals(sig).name}"
    o = run_harness(work, name, spec=spec, fmu_dir=fmu_dir)
    assert o.returncode == -sig, o.describe()
    assert o.last_step == k - 1  # step k never completed
    gone = o.t_gone - o.steps[-1]["t"]
    rep = verify_cli(o.log)
    record(
        f"FMU crashes its host ({signal.Signals(sig).name})",
        step=k,
        detected=not o.alive,
        detect_s=gone,
        bound_s=LEASE,
        end_s=gone,
        end_bound_s=LEASE,
        error=f"(orchestrator died of {signal.Signals(sig).name}: agents exit on liveliness loss)",
        complete_up_to=rep["complete_up_to"],
        expected_up_to=o.flushed,
        log_intact=True,
        orphans=len(o.alive) + len(o.leftovers),
    )
    assert rep["truncated"]
    assert o.flushed <= rep["complete_up_to"] <= k - 1, (o.flushed, rep["complete_up_to"])
    assert rep["complete_up_to"] >= k - 1 - 40  # at most one chunk (~30 steps) or 1 s lost
    assert_same_signals(clean.log, o.log, rep["complete_up_to"] + 1)
    assert gone <= LEASE
    _no_orphans(o)


# -- duplicated, replayed, forged, malformed messages ---------------------------------------
def _receiver_counts(stats: dict[str, Any]) -> dict[str, dict[str, int]]:
    """{receiver: {reason: n}} from the logged stats (names as in harness.subscribers)."""
    out = {"orchestrator": dict(stats["orchestrator"]["rejected"])}
    for a, c in stats["agents"].items():
        out[f"agent {a}"] = dict(c["rejected"])
    for a, c in stats["processes"].items():
        out[f"process {a}"] = dict(c["rejected"])
    return {r: c for r, c in out.items() if c}


def _merge_replays(counts: dict[str, dict[str, int]]) -> dict[str, dict[str, int]]:
    """stale + duplicate -> replay (which of the two depends on when a copy arrives)."""
    out = {}
    for r, c in counts.items():
        c = dict(c)
        n = c.pop("stale", 0) + c.pop("duplicate", 0)
        if n:
            c["replay"] = n
        out[r] = c
    return out


def _attacked(o: Outcome, clean: Outcome, name: str, reasons: set[str]) -> None:
    res = o.result
    assert o.returncode == 0 and res is not None, o.describe()
    stats = _log_stats(o.log)  # the counts as the log recorded them
    expected = res["expected_rejections"]
    got = _merge_replays(_receiver_counts(stats))
    sent = sum(p["n"] for p in res["puts"])
    deliveries = sum(n for c in expected.values() for n in c.values())
    rejected = sum(n for c in got.values() for n in c.values())
    rep = verify_cli(o.log)
    record(
        name,
        step=None,
        detected=True,
        detect_s=None,
        bound_s=None,
        end_s=None,
        end_bound_s=None,
        error=None,
        complete_up_to=rep["complete_up_to"],
        expected_up_to=STEPS - 1,
        log_intact=rep["ok"],
        orphans=len(o.alive) + len(o.leftovers),
        forged_sent=sent,
        forged_deliveries=deliveries,
        forged_rejected=rejected,
        forged_accepted=deliveries - rejected,
        reasons={
            r: sum(c.get(r, 0) for c in got.values())
            for r in sorted({r for c in got.values() for r in c})
        },
    )
    assert res["status"] == "ok" and res["completed"] == STEPS, res["error"]
    assert sent > 0 and deliveries > 0
    # every copy the intruder's puts delivered is counted, under its reason, by its receiver
    assert got == expected, json.dumps({"got": got, "expected": expected}, sort_keys=True)
    for reason in reasons:
        assert any(c.get(reason, 0) > 0 for c in got.values()), f"no {reason} provoked"
    # ... and none was used: the trajectory is the clean run's, bit for bit
    assert_same_signals(clean.log, o.log, STEPS)
    assert rep["ok"], [(c["name"], c["detail"]) for c in rep["checks"] if c["status"] == "FAIL"]
    assert rep["complete_up_to"] == STEPS - 1
    transport = rep["by_name"]["transport"]
    assert transport["status"] == "pass" and "rejected by reason" in transport["detail"]
    assert res["intruder_status"] == 0
    assert all(rc == 0 for rc in res["returncodes"])
    _no_orphans(o)


def test_duplicated_and_replayed_messages(work, fmu_dir, clean):
    """From step 20 to 60 every genuine message (r, eta_i, u_i, measurements) arrives twice;
    at step 60 one genuine message per key of an earlier step is replayed."""
    o = run_harness(
        work,
        "duplicate-replay",
        "--intruder",
        "dup",
        "--connect-at",
        "20",
        "--attack-at",
        "60",
        secret=SECRETS["dup"],
        fmu_dir=fmu_dir,
    )
    _attacked(o, clean, "duplicated + replayed (earlier step)", {"replay"})
    stats = _log_stats(o.log)
    assert stats["rejected"].get("stale", 0) > 0 and stats["rejected"].get("duplicate", 0) > 0


def test_intruder_without_the_secret_forges_and_replays_an_earlier_run(work, fmu_dir, clean):
    """Forged eta / u / measurements / control (wrong secret, another run's tag, garbage) and
    the clean run's genuine messages replayed: the same run id, another secret."""
    o = run_harness(
        work,
        "intruder-outsider",
        "--intruder",
        "outsider",
        "--connect-at",
        "20",
        "--attack-at",
        "60",
        "--replay",
        str(work / "clean.capture.jsonl"),
        run_id=clean.run_id,
        secret=SECRETS["out"],
        fmu_dir=fmu_dir,
    )
    _attacked(
        o, clean, "intruder: forged + earlier run replayed", {"bad_mac", "foreign_run", "malformed"}
    )
    whats = {p["what"] for p in o.result["puts"]}
    assert any("of run " + clean.run_id in w for w in whats)  # the earlier run's messages


def test_insider_cannot_speak_for_others_and_its_malformed_messages_have_a_reason(
    work, fmu_dir, clean
):
    """A peer holding agent 2's keys (protocol v2: what a compromised agent process has)
    signs every message kind as someone else -- eta of the leader and of agents 1, 3-6, u,
    READY, ERROR, STATS and BEAT of other agents, measurements of other plants, a CONTROL
    abort -- and is rejected everywhere (bad_mac: it holds no key of those channels); with
    its own keys it sends wrong lengths, NaN / inf, another run id, protocol version 1, the
    wrong sender and kind, far-future steps, bad framing; and the clean run's messages
    moved onto this run's keys."""
    o = run_harness(
        work,
        "malformed-insider",
        "--intruder",
        "insider",
        "--connect-at",
        "20",
        "--attack-at",
        "60",
        "--replay",
        str(work / "clean.capture.jsonl"),
        secret=SECRETS["ins"],
        fmu_dir=fmu_dir,
    )
    _attacked(
        o,
        clean,
        "insider (agent 2's keys): forged as others + malformed",
        {"bad_mac", "malformed", "foreign_run", "version", "wrong_sender", "wrong_kind", "future"},
    )
    forged = [
        p for p in o.result["puts"] if "forged by agent 2" in p["what"] or " forged" in p["what"]
    ]
    kinds = {p["what"].split("(")[0].split(" of ")[0] for p in forged}
    assert len(forged) >= 20 and {"eta_0", "a CONTROL abort forged by agent 2"} <= kinds | {
        p["what"] for p in forged
    }, kinds
    assert all(p["reason"] == "bad_mac" and not p.get("reasons") for p in forged)


# -- attacks on the join and on liveliness (protocol v2, specs/protocol.md 9 and 12.1) --------
def test_outsider_queryable_cannot_block_the_join(work, fmu_dir, clean):
    """An outsider declares a queryable on config/agent/* before any agent starts and answers
    every JOIN with garbage, a plain-text refusal and a CONFIG MACed with a wrong key. The
    agents take every reply and use the one that verifies: the run is the clean run."""
    o = run_harness(
        work,
        "outsider-queryable",
        "--intruder",
        "squatter",
        "--grace",
        "5",  # an extra peer in the mesh: the agents' session close takes about 1.2 s
        run_id=f"faults-{TAG}-squat",
        secret=SECRETS["out"],
        fmu_dir=fmu_dir,
    )
    res = o.result
    assert o.returncode == 0 and res is not None, o.describe()
    queries = res["intruder"].get("squat_off", {}).get("queries", 0)
    forged = sum(_log_stats(o.log).get("forged_replies", {}).values())
    rep = verify_cli(o.log)
    record(
        "outsider config queryable (join)",
        step=0,
        detected=True,
        detect_s=None,
        bound_s=None,
        end_s=None,
        end_bound_s=None,
        error=res["error"],
        complete_up_to=rep["complete_up_to"],
        expected_up_to=STEPS - 1,
        log_intact=rep["ok"],
        orphans=len(o.alive) + len(o.leftovers),
        forged_sent=3 * queries,
        forged_deliveries=forged,
        forged_rejected=forged,
        forged_accepted=0,
        runs_ended_by_outsider=int(res["status"] != "ok"),
    )
    assert res["status"] == "ok" and res["completed"] == STEPS, res["error"]
    assert queries >= 1, res["intruder"]  # the squatter was asked ...
    assert forged >= 1, _log_stats(o.log)  # ... and its replies reached agents, counted
    assert_same_signals(clean.log, o.log, STEPS)
    assert rep["ok"], [(c["name"], c["detail"]) for c in rep["checks"] if c["status"] == "FAIL"]
    assert all(rc == 0 for rc in res["returncodes"])
    _no_orphans(o)


ALIVE_TIMEOUT = 2.0  # s: PeerProcess / ZenohTransport default (specs/protocol.md 12.1)


def test_fake_orchestrator_token_does_not_keep_agents_alive(work, fmu_dir):
    """An outsider's alive/orchestrator token masks the real token's disappearance (Zenoh
    reports a key gone only when every token on it is gone): the agents still leave, by the
    missing signed beats, within the alive timeout."""
    k = 60
    o = run_harness(
        work,
        "fake-orchestrator-token",
        "--intruder",
        "tokens",
        "--connect-at",
        "20",
        "--fault",
        "kill-orchestrator",
        "--at",
        str(k),
        "--victim",
        "3",
        fmu_dir=fmu_dir,
    )
    assert o.returncode == -signal.SIGKILL, o.describe()
    assert o.fault is not None and o.fault["k"] == k
    agents = [p for p in o.pids if p != o.started.get("intruder_pid")]
    gone = o.t_gone - o.fault["t"]
    bound = ALIVE_TIMEOUT + 3.0  # + the exit, on a loaded 2-core machine
    record(
        "orchestrator SIGKILL, fake orchestrator token",
        step=k,
        detected=not o.alive,
        detect_s=gone,
        bound_s=bound,
        end_s=gone,
        end_bound_s=bound,
        error="(killed: agents exit on missing signed beats)",
        complete_up_to=verify_cli(o.log)["complete_up_to"],
        expected_up_to=o.fault["flushed"],
        log_intact=True,
        orphans=len(o.alive) + len(o.leftovers),
    )
    assert agents and all(_gone(p) for p in agents)
    assert gone <= bound, gone  # 40 s before protocol v2 (issue 18)
    _no_orphans(o)


def test_fake_agent_token_does_not_hide_a_hung_agent(work, fmu_dir, clean):
    """A stopped agent keeps its liveliness token until Zenoh's lease (10 s) and an outsider
    declares alive/agent/4 too; with a 30 s step timeout, the missing signed beats end the run
    within the alive timeout, naming the agent, the step and the forged token."""
    k, victim = 40, 4
    o = run_harness(
        work,
        "fake-agent-token",
        "--intruder",
        "tokens",
        "--connect-at",
        "20",
        "--fault",
        "stop-agent",
        "--at",
        str(k),
        "--victim",
        str(victim),
        "--timeout",
        "30",
        fmu_dir=fmu_dir,
    )
    res = o.result
    assert o.returncode == 0 and res is not None, o.describe()
    detect = res["t_error"] - res["t_fault"] if res["t_error"] else None
    bound = ALIVE_TIMEOUT + 1.5
    rep = verify_cli(o.log)
    record(
        "agent SIGSTOP, fake agent token, 30 s step timeout",
        step=k,
        detected=detect is not None,
        detect_s=detect,
        bound_s=bound,
        end_s=res["t_end"] - res["t_fault"],
        end_bound_s=bound + 1.0 + GRACE + 2.0 + 2.0,
        error=res["error"],
        complete_up_to=rep["complete_up_to"],
        expected_up_to=k,
        log_intact=not rep["truncated"],
        orphans=len(o.alive) + len(o.leftovers),
    )
    assert res["status"] == "error" and res["completed"] == k + 1, res["error"]
    err = res["error"]
    assert f"agent {victim} (vehicle{victim})" in err and f"step {k + 1}" in err, err
    assert "silent" in err and "forged token" in err, err
    assert detect is not None and detect <= bound, detect  # 30 s (the step timeout) in v1
    assert rep["complete_up_to"] == k and not rep["truncated"]
    assert_same_signals(clean.log, o.log, k + 1)
    _no_orphans(o)


# -- injected delay, reordering and duplicates; link policies --------------------------------
INJECT = "delay=2,jitter=3,reorder=0.2,duplicate=0.1,seed=5"
LINK_TIMEOUT = 0.5  # s: agent 3's wait for eta_2(k); shorter than TIMEOUT (the step timeout)
STOP_AT, STOP_MS = 40, 1200  # agent 2 stops itself after putting u_2(40), for 1.2 s


def link_policy_spec(tmp: Path, name: str, policy: str | None) -> Path:
    """specs/paper_example.toml with a link policy on 2 -> 3 (``None``: the default, abort)."""
    block = "\n[[graph.link_policy]]\nfrom = 2\nto = 3\n"
    if policy is not None:
        block += f'on_timeout = "{policy}"\n'
    block += f"timeout = {LINK_TIMEOUT}\n"
    text, n = re.subn(
        r"(?m)^(pinned = \[1, 4\].*\n)", lambda m: m.group(1) + block, SPEC.read_text()
    )
    assert n == 1, "specs/paper_example.toml: no pinned line in [graph]"
    path = tmp / f"{name}.toml"
    path.write_text(text, encoding="utf-8")
    return path


def test_inject_spec_text_and_errors():
    from bipform.agents.peer.faults import InjectSpec

    spec = InjectSpec.parse(INJECT)
    assert spec is not None and spec.delay == 0.002 and spec.jitter == 0.003
    assert InjectSpec.parse(spec.text()) == spec
    assert InjectSpec.parse("off") is None and InjectSpec.parse("delay=0") is None
    assert InjectSpec.parse("stop=4,resume=10").resume == 0.01
    for bad, msg in [
        ("delay=x", "delay: expected a number"),
        ("lag=3", "expected delay=MS"),
        ("reorder=1.5", "probability"),
        ("resume=10", "resume needs stop=K"),
    ]:
        with pytest.raises(ValueError, match=msg):
            InjectSpec.parse(bad)


def test_link_policy_in_the_scenario(tmp_path):
    from bipform.agents.control.laws import AgentConfig, agent_configs
    from bipform.orchestrator.spec import SpecError, link_policy_of, load_scenario, loads_scenario

    sc = load_scenario(link_policy_spec(tmp_path, "hold", "hold-last"))
    assert link_policy_of(sc) == {(2, 3): ("hold-last", LINK_TIMEOUT)}
    assert link_policy_of(load_scenario(SPEC)) == {}  # default: no agent-side timeout
    text = SPEC.read_text()
    every = text.replace("pinned = [1, 4]", "pinned = [1, 4]\nlink_timeout = 0.3", 1)
    pol = link_policy_of(loads_scenario(every, "every.toml"))
    assert set(pol.values()) == {("abort", 0.3)} and (4, 5) in pol and (0, 1) not in pol
    # configurations carry it; a configuration without it is unchanged
    from dataclasses import replace

    from bipform.agents.control.design import design

    cfg = agent_configs(sc, design(sc))[2]
    assert "link_policy" not in cfg.to_json()
    cfg = replace(cfg, link_policy=((2, "hold-last", 0.5),))
    assert AgentConfig.from_json(cfg.to_json()).link_policy == ((2, "hold-last", 0.5),)
    for block, field, msg in [
        ("from = 5\nto = 3\ntimeout = 1", "graph.link_policy[0]", "no link 5 -> 3"),
        ("from = 0\nto = 1\ntimeout = 1", "graph.link_policy[0].from", "leader link"),
        ('from = 2\nto = 3\non_timeout = "hold-last"', "graph.link_policy[0]", "timeout"),
        ('from = 2\nto = 3\non_timeout = "skip"\ntimeout = 1', "on_timeout", "abort"),
    ]:
        bad = text.replace("pinned = [1, 4]", "pinned = [1, 4]\n[[graph.link_policy]]\n" + block, 1)
        with pytest.raises(SpecError, match=re.escape(field) + ".*" + msg):
            loads_scenario(bad, "bad.toml")


def test_delayed_reordered_duplicated_messages_change_nothing(work, fmu_dir, clean):
    """Every process (orchestrator and the six agents) puts its messages 2-5 ms late, holds
    back 20 % of them so that later ones overtake them, and puts 10 % twice: the log is the
    clean run's, bit for bit, and the copies are counted as rejected in the log's stats."""
    o = run_harness(work, "inject-delay-reorder-dup", "--inject", INJECT, fmu_dir=fmu_dir)
    res = o.result
    assert o.returncode == 0 and res is not None, o.describe()
    rep = verify_cli(o.log)
    stats = _log_stats(o.log)
    inj = stats["inject"]
    total = {k: sum(int(p.get(k, 0)) for p in inj.values()) for k in ("duplicated", "overtaken")}
    record(
        "injected delay + reordering + duplicates",
        step=None,
        detected=True,
        detect_s=None,
        bound_s=None,
        end_s=None,
        end_bound_s=None,
        error=None,
        complete_up_to=rep["complete_up_to"],
        expected_up_to=STEPS - 1,
        log_intact=rep["ok"],
        orphans=len(o.alive) + len(o.leftovers),
    )
    assert res["status"] == "ok" and res["completed"] == STEPS, res["error"]
    assert_same_signals(clean.log, o.log, STEPS)
    assert rep["ok"], [(c["name"], c["detail"]) for c in rep["checks"] if c["status"] == "FAIL"]
    assert set(inj) == {"orchestrator", "1", "2", "3", "4", "5", "6"}, inj
    assert all(p["spec"] == INJECT and p["messages"] > STEPS for p in inj.values()), inj
    assert all(p["max_delay_ms"] < 1000 * TIMEOUT for p in inj.values()), inj
    assert total["duplicated"] > 0 and total["overtaken"] > 0, total
    rejected = stats["rejected"]
    assert rejected.get("duplicate", 0) > 0, rejected  # the copies, counted and dropped
    assert set(rejected) <= {"duplicate", "stale"}, rejected  # nothing else went wrong
    assert all(rc == 0 for rc in res["returncodes"])
    # injection keeps direct mode (the Injector's thread does the puts): as in the clean run
    assert set(stats["direct_from"]) == {str(i) for i in range(1, 7)}, stats["direct_from"]
    _no_orphans(o)


def test_hold_last_link_rides_out_a_stopped_sender(work, fmu_dir, clean):
    """Agent 2 stops (SIGSTOP) after u_2(40) for 1.2 s: longer than the 0.5 s timeout of its
    link 2 -> 3 (hold-last), shorter than the 2 s step timeout. Agent 3 uses eta_2(40) at
    step 41, the run completes, and the log's stats name the link and the held step."""
    spec = link_policy_spec(work, "link-hold-last", "hold-last")
    o = run_harness(
        work,
        "link-hold-last",
        "--agent-inject",
        f"2:stop={STOP_AT},resume={STOP_MS}",
        spec=spec,
        fmu_dir=fmu_dir,
    )
    res = o.result
    assert o.returncode == 0 and res is not None, o.describe()
    rep = verify_cli(o.log)
    stats = _log_stats(o.log)
    record(
        "sender stopped, link hold-last",
        step=STOP_AT,
        detected=True,
        detect_s=None,
        bound_s=None,
        end_s=None,
        end_bound_s=None,
        error=None,
        complete_up_to=rep["complete_up_to"],
        expected_up_to=STEPS - 1,
        log_intact=rep["by_name"]["completeness"]["status"] == "pass",
        orphans=len(o.alive) + len(o.leftovers),
    )
    assert res["status"] == "ok" and res["completed"] == STEPS, res["error"]
    stopped = stats["inject"]["2"]
    assert stopped["stopped_at"] == STOP_AT
    assert LINK_TIMEOUT < stopped["stopped_s"] < TIMEOUT, stopped
    link = stats["links"]["2->3"]
    assert link["key"] == f"bipform/{o.run_id}/agent/2/eta"
    assert (link["on_timeout"], link["timeout"]) == ("hold-last", LINK_TIMEOUT)
    assert (link["held"], link["steps"], link["used"]) == (1, [STOP_AT + 1], [STOP_AT]), link
    assert stats["held"] == 1
    assert stats["agents"]["3"]["rejected"].get("stale", 0) >= 1  # eta_2(41), late
    # up to step 41 the clean run's numbers; eta_3(42) is computed from the held eta_2(40)
    assert_same_signals(clean.log, o.log, STOP_AT + 2)
    from bipform.orchestrator.log.mcaplog import read_log

    a = read_log(clean.log).series("/agent/3/eta", STOP_AT + 3)
    b = read_log(o.log).series("/agent/3/eta", STOP_AT + 3)
    assert (a[STOP_AT + 2] != b[STOP_AT + 2]).any()
    checks = rep["by_name"]
    # verify recomputes eta_3(42) from the recorded eta_2(40) the stats name; the re-simulation
    # of the clean algorithm (replay) flags that the run deviated from it
    assert checks["consistency"]["status"] == "pass", checks["consistency"]
    assert "link 2 -> 3 at k = 41" in checks["consistency"]["detail"]
    assert checks["replay"]["status"] == "FAIL"
    assert checks["formation"]["status"] == "pass" and checks["observer"]["status"] == "pass"
    assert all(rc == 0 for rc in res["returncodes"])
    _no_orphans(o)


def test_abort_link_ends_the_run_within_the_link_timeout(work, fmu_dir, clean):
    """The same stop with the default policy (abort): agent 3 ends the run 0.5 s after it put
    u_3(41), naming itself, the link 2 -> 3 and its key, and the step; long before the
    orchestrator's own 2 s step timeout."""
    spec = link_policy_spec(work, "link-abort", None)
    o = run_harness(
        work,
        "link-abort",
        "--agent-inject",
        f"2:stop={STOP_AT},resume={STOP_MS}",
        spec=spec,
        fmu_dir=fmu_dir,
    )
    res = o.result
    assert o.returncode == 0 and res is not None, o.describe()
    detect = res["t_error"] - res["t_last_step"] if res["t_error"] else None
    end = res["t_end"] - res["t_last_step"]
    rep = verify_cli(o.log)
    record(
        "sender stopped, link abort (default)",
        step=STOP_AT,
        detected=detect is not None,
        detect_s=detect,
        bound_s=LINK_TIMEOUT + 0.8,
        end_s=end,
        end_bound_s=END_BOUND,
        error=res["error"],
        complete_up_to=rep["complete_up_to"],
        expected_up_to=STOP_AT,
        log_intact=not rep["truncated"],
        orphans=len(o.alive) + len(o.leftovers),
    )
    assert res["status"] == "error" and res["completed"] == STOP_AT + 1, res["error"]
    err = res["error"]
    k = STOP_AT + 1
    assert f"agent 3 (vehicle3) failed at step {k}" in err, err
    assert f"no eta_2({k}) from agent 2 on link 2 -> 3" in err, err
    assert f"bipform/{o.run_id}/agent/2/eta" in err and f"within {LINK_TIMEOUT:g} s" in err, err
    assert res["error_type"] == "PeerError"
    assert detect is not None and LINK_TIMEOUT - 0.1 <= detect <= LINK_TIMEOUT + 0.8 < TIMEOUT
    assert end <= END_BOUND
    assert rep["complete_up_to"] == STOP_AT and not rep["truncated"]
    assert err in rep["by_name"]["run_status"]["detail"]
    assert_same_signals(clean.log, o.log, STOP_AT + 1)
    assert all(rc is not None for rc in res["returncodes"])
    _no_orphans(o)


# -- the summary (keep this test last) ------------------------------------------------------
def _fmt(v: Any) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.2f}"
    return str(v)


def test_summary_of_the_fault_campaign(tmp_path_factory, capsys):
    if not _SUMMARY:
        pytest.skip("no fault test ran")
    rows = list(_SUMMARY.values())
    summary = {
        "faults_tried": len(rows),
        "detected_within_bound": sum(
            1
            for r in rows
            if r["detected"]
            and (r["detect_s"] is None or r["detect_s"] <= r["bound_s"])
            and (r["end_s"] is None or r["end_s"] <= r["end_bound_s"])
        ),
        "logs_intact": sum(
            1 for r in rows if r["log_intact"] and r["complete_up_to"] >= r["expected_up_to"]
        ),
        "orphans": sum(r["orphans"] for r in rows),
        "forged_or_replayed_sent": sum(r.get("forged_sent", 0) for r in rows),
        "forged_or_replayed_deliveries": sum(r.get("forged_deliveries", 0) for r in rows),
        "forged_or_replayed_accepted": sum(r.get("forged_accepted", 0) for r in rows),
        "rows": rows,
    }
    path = Path(
        os.environ.get("BIPFORM_FAULTS_SUMMARY")
        or tmp_path_factory.getbasetemp() / "faults_summary.json"
    )
    path.write_text(json.dumps(summary, indent=2, default=str) + "\n", encoding="utf-8")
    lines = [
        "",
        f"fault-injection summary ({path}):",
        f"  {'fault':<50} {'k':>3} {'detect s':>8} {'end s':>6} {'log up to':>9} "
        f"{'orph':>4} {'forged sent/deliv/accepted':>26}",
    ]
    for r in rows:
        forged = (
            f"{r['forged_sent']}/{r['forged_deliveries']}/{r['forged_accepted']}"
            if "forged_sent" in r
            else "-"
        )
        lines.append(
            f"  {r['fault']:<50} {_fmt(r['step']):>3} {_fmt(r['detect_s']):>8} "
            f"{_fmt(r['end_s']):>6} {_fmt(r['complete_up_to']):>9} {r['orphans']:>4} "
            f"{forged:>26}"
        )
    lines.append(
        f"  tried {summary['faults_tried']}, detected within bound "
        f"{summary['detected_within_bound']}, logs intact {summary['logs_intact']}, orphans "
        f"{summary['orphans']}, forged/replayed accepted "
        f"{summary['forged_or_replayed_accepted']} of "
        f"{summary['forged_or_replayed_deliveries']} delivered"
    )
    text = "\n".join(lines)
    with capsys.disabled():  # on the terminal even without -s
        print(text)
    assert summary["detected_within_bound"] == summary["faults_tried"], text
    assert summary["logs_intact"] == summary["faults_tried"], text
    assert summary["orphans"] == 0, text
    assert summary["forged_or_replayed_accepted"] == 0, text
