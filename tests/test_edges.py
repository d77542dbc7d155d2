"""Issue 22, "nothing lost, nothing confusing": the edges a new user and a fault round hit.

SIGTERM, two runs on one log name, a full disk, the FMU cache, temporary folders, recovery
of a truncated log, numbers on the command line, byte flips under ``verify``, bad FMUs and key
files, generated scenarios that converge within their steps, progress from the first second,
scenarios shipped with the package.
"""

from __future__ import annotations

import io
import os
import re
import signal
import subprocess
import sys
import tempfile
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest
from bipform.orchestrator import scratch
from bipform.orchestrator.cli import main as cli_main
from bipform.orchestrator.cli import resolve_spec
from bipform.orchestrator.log.mcaplog import McapLogger, read_log
from bipform.orchestrator.log.recover import recover_log
from bipform.orchestrator.log.testing import write_refsim_log
from bipform.orchestrator.log.verify import verify_data, verify_log
from bipform.orchestrator.spec import load_scenario

from bipform.errors import BipformError

ROOT = Path(__file__).resolve().parent.parent
SPEC = ROOT / "specs" / "paper_example.toml"


def _bipform(*args: str, **kw) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "bipform.orchestrator.cli", *args],
        capture_output=True,
        text=True,
        **kw,
    )


def _wait_for(pred, bound: float, what: str, poll: float = 0.1):
    """A bounded poll: the value of ``pred()`` once it is truthy; fails naming ``what``."""
    deadline = time.monotonic() + bound
    while time.monotonic() < deadline:
        v = pred()
        if v:
            return v
        time.sleep(poll)
    raise AssertionError(f"{what} within {bound:g} s")


@pytest.fixture(scope="module")
def small_scenario():
    """One follower, 30 steps (it converges): a small complete log that verifies."""
    from bipform.agents.control.generate import generate_scenario

    return generate_scenario(1, 0, steps=30)


# -- numbers on the command line --------------------------------------------------------------


@pytest.mark.parametrize(
    "argv, option",
    [
        (["run", str(SPEC), "--steps", "-3"], "--steps"),
        (["run", str(SPEC), "--steps", "0"], "--steps"),
        (["simulate", str(SPEC), "--steps", "0"], "--steps"),
        (["run", str(SPEC), "--timeout", "-1"], "--timeout"),
        (["run", str(SPEC), "--timeout", "nan"], "--timeout"),
        (["run", str(SPEC), "--agents-per-process", "0"], "--agents-per-process"),
        (["run", str(SPEC), "--join-timeout", "0"], "--join-timeout"),
        (["scenario", "generate", "--agents", "0"], "--agents"),
        (["scenario", "generate", "--agents", "3", "--steps", "-1"], "--steps"),
        (["verify", "x.mcap", "--tol", "-1e-6"], "--tol"),
        (["plot", "x.mcap", "--dpi", "0"], "--dpi"),
        (["agent", "--run", "r", "--agent", "1", "--join-timeout", "-5"], "--join-timeout"),
    ],
)
def test_numeric_options_are_usage_errors_at_parse_time(argv, option, capsys):
    assert cli_main(argv) == 2
    err = capsys.readouterr().err
    assert f"argument {option}" in err and "expected" in err, err


def test_run_refuses_a_non_positive_step_count_from_the_library(paper):
    from bipform.orchestrator.master import run
    from bipform.orchestrator.transport import LocalTransport

    with pytest.raises(BipformError, match="steps: expected a positive number of steps, got -3"):
        run(paper, steps=-3, transport=LocalTransport())


# -- atomic logs, never two runs in one file ---------------------------------------------------


def test_the_log_is_written_beside_its_name_and_renamed_at_the_end(tmp_path, small_scenario):
    path = tmp_path / "run.mcap"
    seen: dict[str, bool] = {}

    class Probe(McapLogger):
        def step_complete(self, k, rec):
            super().step_complete(k, rec)
            seen["final_absent"] = not path.exists()
            seen["partial_present"] = self.writing_path.is_file()
            seen["partial_name"] = self.writing_path.name.startswith("run.mcap.")

    import bipform.orchestrator.log.testing as testing

    real = testing.McapLogger
    testing.McapLogger = Probe  # type: ignore[misc]
    try:
        write_refsim_log(path, small_scenario, atomic=True, overwrite=False)
    finally:
        testing.McapLogger = real  # type: ignore[misc]
    assert seen == {"final_absent": True, "partial_present": True, "partial_name": True}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.mcap"]
    assert not read_log(path).truncated


def test_two_runs_finishing_on_one_name_keep_both_logs(tmp_path, small_scenario):
    """Both started before either finished (the race the CLI's check cannot see): the first
    to finish takes the name, the second goes to <stem>-<run id>.mcap; no byte is shared."""
    from bipform.agents.control.design import design
    from bipform.agents.control.refsim import simulate
    from bipform.orchestrator.log.testing import records_from_trajectory, refsim_run_info
    from bipform.orchestrator.observers import RunResult

    sc = small_scenario
    dsg = design(sc)
    path = tmp_path / "same.mcap"
    loggers = []
    for run_id, steps in (("run-a", 6), ("run-b", 3)):
        lg = McapLogger(path, atomic=True, overwrite=False)
        lg.start(refsim_run_info(sc, dsg, steps=steps, run_id=run_id))
        loggers.append((lg, steps))
    for lg, steps in loggers:
        for rec in records_from_trajectory(sc, dsg, simulate(sc, dsg, steps)):
            lg.step_complete(rec.k, rec)
    for lg, steps in loggers:
        lg.finish(RunResult("ok", steps))
    a, b = (lg.final_path for lg, _ in loggers)
    assert a == path and b == tmp_path / "same-run-b.mcap"
    for p, run_id, steps in ((a, "run-a", 6), (b, "run-b", 3)):
        log = read_log(p)
        assert not log.truncated and log.run["run_id"] == run_id
        assert log.complete_steps() == steps and log.result["completed"] == steps
    assert not list(tmp_path.glob("*.partial"))


def test_a_logger_refuses_an_existing_file_without_overwrite(tmp_path, small_scenario):
    path = write_refsim_log(tmp_path / "x.mcap", small_scenario)
    before = path.read_bytes()
    with pytest.raises(BipformError, match=r"x\.mcap: a log of that name exists"):
        write_refsim_log(path, small_scenario, atomic=True, overwrite=False)
    assert path.read_bytes() == before


# -- recovery ----------------------------------------------------------------------------------


def test_recover_rewrites_the_readable_part_of_a_cut_log(tmp_path, small_scenario):
    from mcap.reader import make_reader

    full = write_refsim_log(tmp_path / "full.mcap", small_scenario, steps=120, chunk_size=2048)
    cut = tmp_path / "cut.mcap"
    data = full.read_bytes()
    cut.write_bytes(data[: int(len(data) * 0.6)])
    log_cut = read_log(cut)
    assert log_cut.truncated and 0 < log_cut.complete_steps() < 120
    with open(cut, "rb") as f:  # what the issue saw: mcap's default reader gives nothing
        try:
            n_default = sum(1 for _ in make_reader(f).iter_messages())
        except Exception:  # noqa: BLE001 - it may also raise on the missing footer
            n_default = 0
    assert n_default == 0
    rep = verify_log(cut)
    assert "bipform recover" in rep["completeness"].detail

    rec = recover_log(cut, tmp_path / "fixed.mcap")
    # every message is kept: the signals, the Foxglove views and (in a sealed log) the seals
    kept = log_cut.message_count + sum(log_cut.views.values()) + log_cut.seals
    assert rec.messages == kept and rec.steps == log_cut.steps_seen
    with open(tmp_path / "fixed.mcap", "rb") as f:  # complete and indexed: every reader opens it
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.chunk_indexes
        msgs = list(reader.iter_messages())
    assert len(msgs) == kept
    fixed = read_log(tmp_path / "fixed.mcap")
    assert not fixed.truncated and not fixed.problems
    assert fixed.complete_steps() == log_cut.complete_steps()
    for topic, ch in log_cut.channels.items():
        np.testing.assert_array_equal(fixed.channels[topic].values, ch.values)
    assert fixed.spec_text == log_cut.spec_text and fixed.design == log_cut.design
    # a recovered log is never taken for the run's own: integrity and run_status fail
    rep = verify_log(tmp_path / "fixed.mcap")
    assert not rep.ok and not rep["integrity"].passed and not rep["run_status"].passed
    assert "bipform recover" in rep["integrity"].detail
    # the command line, and its refusal to overwrite
    out = _bipform("recover", str(cut), "--out", str(tmp_path / "fixed.mcap"))
    assert out.returncode == 1 and "exists" in out.stderr
    out = _bipform("recover", str(cut), "--out", str(tmp_path / "fixed2.mcap"))
    assert out.returncode == 0 and "recovered" in out.stdout, out.stderr


# -- verify under byte flips ------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.timeout(1800)
def test_verify_fails_every_single_byte_flip_and_never_crashes(tmp_path, small_scenario):
    """Every byte of a small log, flipped one at a time (one bit): verify reads it without
    an exception other than LogError (named, one line) and never passes it. The MCAP CRCs
    (data section, summary, chunks, attachments) catch what the parsers cannot."""
    path = write_refsim_log(tmp_path / "small.mcap", small_scenario)
    data = path.read_bytes()
    assert verify_log(path).ok  # the unflipped log passes
    flip = tmp_path / "flip.mcap"
    verdicts: dict[str, int] = {}
    passed: list[int] = []
    for i in range(len(data)):
        b = bytearray(data)
        b[i] ^= 0x01
        flip.write_bytes(b)
        try:
            rep = verify_data(read_log(flip, skip_damaged=True))  # what verify_log does
        except BipformError as exc:  # LogError: not MCAP, another log format
            assert "\n" not in str(exc)
            verdicts["error"] = verdicts.get("error", 0) + 1
            continue
        if rep.ok:
            passed.append(i)
        key = rep.failed[0]
        verdicts[key] = verdicts.get(key, 0) + 1
    assert not passed, f"flips at bytes {passed[:10]} passed verify"
    assert verdicts.get("integrity", 0) > len(data) * 0.9, verdicts


def test_verify_cli_names_a_flipped_design_and_shows_no_traceback(tmp_path, small_scenario):
    path = write_refsim_log(tmp_path / "x.mcap", small_scenario)
    data = bytearray(path.read_bytes())
    i = data.index(b'"slowest_mode"')  # inside the design's JSON text
    data[i] = ord("'")  # the JSONDecodeError
    path.write_bytes(data)
    out = _bipform("verify", str(path))
    assert out.returncode == 1
    assert "Traceback" not in out.stderr + out.stdout
    assert re.search(r"integrity\s+FAIL", out.stdout), out.stdout
    assert "data section CRC mismatch" in out.stdout
    assert "bipform.design.json is not a JSON object" in out.stdout


# -- FMU archives and key files ---------------------------------------------------------------


@pytest.mark.parametrize(
    "content, message",
    [
        ({"readme.txt": "hello"}, "the archive has no modelDescription.xml (it holds readme.txt)"),
        (
            {"modelDescription.xml": '<fmiModelDescription modelName="x"/>'},
            "is not an FMI 2.0 or 3.0 model description",
        ),
        (None, "not an FMU (an FMU is a zip archive"),
    ],
)
def test_a_file_that_is_not_an_fmu_is_named(tmp_path, content, message):
    from bipform.orchestrator.plants.fmu import FmuPlant

    bad = tmp_path / "bad.fmu"
    if content is None:
        bad.write_bytes(b"not a zip at all")
    else:
        with zipfile.ZipFile(bad, "w") as z:
            for name, text in content.items():
                z.writestr(name, text)
    with pytest.raises(BipformError, match=re.escape(message)):
        FmuPlant(bad, "agent1", inputs=["u"], outputs=["y"], states=[], Ts=0.1)
    out = _bipform("fmus", "inspect", str(bad))
    assert out.returncode == 1 and message in out.stderr and "unexpected" not in out.stderr


def test_key_files_binary_or_readable_by_others_are_refused(tmp_path):
    from bipform.agents.peer.keyring import ProcessKey
    from bipform.agents.peer.main import load_process_key

    key = ProcessKey("run1", "agents/1", bytes(range(32)))
    good = tmp_path / "run.key"
    good.write_text(key.to_text())
    good.chmod(0o600)
    assert load_process_key(good).secret == key.secret
    good.chmod(0o644)
    with pytest.raises(BipformError, match=r"permissions 0644 are too open.*chmod 600"):
        load_process_key(good)
    binary = tmp_path / "bin.key"
    binary.write_bytes(bytes(range(256)))
    binary.chmod(0o600)
    with pytest.raises(BipformError, match=r"not a key file: .*binary data \(byte 128 is 0x80\)"):
        load_process_key(binary)


# -- FMU cache and temporary folders ----------------------------------------------------------


@pytest.mark.fmu
def test_default_fmu_folders_are_content_addressed(paper, monkeypatch, tmp_path):
    """An edited scenario and an FMI 3 build land in other folders: the FMUs an earlier
    log points to keep their bytes (``verify``'s hashes check stays true)."""
    import dataclasses

    from bipform.fmus.builder import fmu_sha256
    from bipform.orchestrator.master import build_plants

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    first = build_plants(paper, None)
    hashes = {f.participant: (f.path, f.sha256) for f in first.fmus}
    assert all(Path(p).parent.parent == tmp_path / "bipform-fmus" for p, _ in hashes.values())
    f1 = paper.followers[0]
    edited = dataclasses.replace(
        paper,
        followers=(dataclasses.replace(f1, x0=f1.x0 + 1.0), *paper.followers[1:]),
    )
    second = build_plants(edited, None)
    third = build_plants(paper, None, fmi_version=3)
    again = {f.participant: f.path for f in second.fmus}
    assert again[f1.name] != hashes[f1.name][0]  # the edited follower: another folder
    assert all(again[n] == p for n, (p, _) in hashes.items() if n != f1.name)
    assert not {f.path for f in third.fmus} & {p for p, _ in hashes.values()}
    for name, (p, sha) in hashes.items():
        assert fmu_sha256(p) == sha, f"{name}: {p} changed"


def test_scratch_folders_are_removed_and_leftovers_of_dead_runs_swept(tmp_path, monkeypatch):
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    stale = tmp_path / f"{scratch.PREFIX}{dead.pid}-oldrun-x"
    (stale / "bipform-agent1-x").mkdir(parents=True)
    mine = tmp_path / f"{scratch.PREFIX}{os.getpid()}-other-x"  # a live process's: kept
    mine.mkdir()
    with scratch.run_scratch("run-1", announce=False) as root:
        sub = Path(scratch.mkdtemp("bipform-leader-"))
        assert sub.parent == root and root.parent == tmp_path
        assert not stale.exists() and mine.exists()
    assert not root.exists()
    with pytest.raises(KeyboardInterrupt):
        with scratch.run_scratch("run-2", announce=False) as root2:
            raise KeyboardInterrupt
    assert not root2.exists()
    assert scratch.scratch_root() is None
    assert Path(scratch.mkdtemp("x-")).parent == tmp_path


# -- generated scenarios ----------------------------------------------------------------------


def test_readmes_generated_scenario_takes_its_steps_from_the_certificate():
    """README: ``scenario generate --agents 24 --seed 1 --feedthrough 2``: slowest mode ~0.96,
    so 200 steps were too few; the steps now make the reference run converge."""
    from bipform.agents.control.design import design
    from bipform.agents.control.generate import generate_scenario
    from bipform.agents.control.refsim import simulate

    sc = generate_scenario(24, 1, feedthrough=2)
    dsg = design(sc)
    assert dsg.ok and dsg.slowest_mode > 0.9
    me = simulate(sc, dsg).max_error()
    assert me[-1] < 1e-9 and sc.run.steps > 200
    assert f"{sc.run.steps} steps: slowest mode" in sc.description
    assert generate_scenario(24, 1, feedthrough=2, steps=50).run.steps == 50  # if given


# -- progress ---------------------------------------------------------------------------------


@pytest.mark.fmu
def test_progress_shows_the_start_up_and_the_summarys_rate(paper, tmp_path):
    from bipform.orchestrator.master import run
    from bipform.orchestrator.progress import ProgressBar
    from bipform.orchestrator.transport import LocalTransport

    stream = io.StringIO()
    bar = ProgressBar(stream, force=True)
    bar.phase("load", "loading the scenario")
    res = run(
        paper,
        steps=300,
        transport=LocalTransport(),
        observers=[bar],
        fmu_dir=tmp_path / "fmus",
        on_phase=bar.phase,
    )
    text = stream.getvalue()
    first_step = text.index("steps/s")
    for said in ("loading the scenario", "building 7 FMUs", "starting 6 controllers (local)"):
        assert -1 < text.find(said) < first_step, text[:400]
    last = [float(v.replace(",", "")) for v in re.findall(r"([\d,]+) steps/s", text)][-1]
    # one definition: steps of the lock-step loop per second from its first step. The old
    # bar counted the start-up too (55 against the summary's 195); both end together here.
    assert res.steps_per_second is not None
    assert 0.5 * res.steps_per_second <= last <= 2.0 * res.steps_per_second, (
        last,
        res.steps_per_second,
    )


# -- shipped scenarios ------------------------------------------------------------------------


def test_readme_scenario_names_resolve_in_an_empty_folder(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    got = Path(resolve_spec("specs/paper_example.toml"))
    assert got.is_file() and got.read_bytes() == SPEC.read_bytes()
    assert "shipped with bipform" in capsys.readouterr().err
    assert Path(resolve_spec("paper_example_output")).name == "paper_example_output.toml"
    assert resolve_spec("specs/nothing.toml") == "specs/nothing.toml"  # named by load_scenario
    (tmp_path / "specs").mkdir()
    (tmp_path / "specs" / "paper_example.toml").write_text("# mine")
    assert resolve_spec("specs/paper_example.toml") == "specs/paper_example.toml"  # a user's own
    load_scenario(got)  # the shipped file is the scenario


# -- whole runs through the command line ------------------------------------------------------


def _env(tmp: Path) -> dict[str, str]:
    env = dict(os.environ)
    env["TMPDIR"] = str(tmp)  # the run's scratch folders land here, where the test looks
    return env


def _scratch_left(tmp: Path) -> list[str]:
    return sorted(p.name for p in tmp.iterdir() if p.name.startswith(("bipform-run-", "bipform-")))


def _processes_naming(text: str) -> list[int]:
    out = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if text in cmd and int(d.name) != os.getpid():
            out.append(int(d.name))
    return out


@pytest.mark.fmu
def test_cli_refuses_to_overwrite_a_log_and_leaves_nothing_behind(tmp_path):
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    out = tmp_path / "runs" / "x.mcap"
    base = ["run", str(SPEC), "--transport", "local", "--steps", "5", "--no-progress"]
    base += ["--fmu-dir", str(tmp_path / "fmus"), "--out", str(out)]
    first = _bipform(*base, "--run-id", "first-1", env=_env(tmp))
    assert first.returncode == 0, first.stderr
    assert f"log: {out}" in first.stdout
    before = out.read_bytes()
    second = _bipform(*base, "--run-id", "second-1", env=_env(tmp))
    assert second.returncode == 2
    assert f"error: {out}: a log of that name exists: --overwrite replaces it" in second.stderr
    assert out.read_bytes() == before
    third = _bipform(*base, "--run-id", "third-1", "--overwrite", env=_env(tmp))
    assert third.returncode == 0, third.stderr
    assert read_log(out).run["run_id"] == "third-1"
    # no .partial left: the log and the run's key file (its seal key)
    assert sorted(p.name for p in out.parent.iterdir()) == ["x.key", "x.mcap"]
    assert _scratch_left(tmp) == []  # unpacked FMUs and keys: removed


@pytest.mark.zenoh
@pytest.mark.fmu
@pytest.mark.slow
def test_sigterm_ends_a_run_like_ctrl_c(tmp_path):
    """kill / systemd / a container runtime: the controllers are stopped, the log is finished
    with its result record, the error line names the signal and the step, nothing is left."""
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    run_id = f"sigterm-{os.getpid()}-{time.monotonic_ns() % 10**6}"
    out = tmp_path / "sig.mcap"
    proc = subprocess.Popen(
        [sys.executable, "-m", "bipform.orchestrator.cli", "run", str(SPEC), "--steps", "1000000"]
        + ["--out", str(out), "--run-id", run_id, "--no-progress"]
        + ["--fmu-dir", str(tmp_path / "fmus")],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=_env(tmp),
    )
    try:

        def stepping() -> bool:
            parts = list(tmp_path.glob("sig.mcap.*.partial"))
            return bool(parts) and read_log(parts[0]).complete_steps() >= 5

        _wait_for(stepping, 240, "the run to log its first steps")
        agents = _processes_naming(run_id)
        assert agents, "no agent process found for the run"
        proc.send_signal(signal.SIGTERM)
        stdout, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 1, stderr
    m = re.search(r"error: terminated by SIGTERM at step (\d+)", stderr)
    assert m, stderr
    assert "status: interrupted" in stdout and f"log: {out}" in stdout
    log = read_log(out)
    assert not log.truncated and log.result is not None
    assert log.result["status"] == "interrupted" and "SIGTERM" in log.result["error"]
    assert log.complete_steps() == log.result["completed"] == int(m.group(1))
    _wait_for(lambda: not _processes_naming(run_id), 60, "the agent processes to exit")
    assert _scratch_left(tmp) == []


def _mount_tmpfs(where: Path, size: str) -> bool:
    if os.geteuid() != 0:
        return False
    where.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(where)])
    return r.returncode == 0


@pytest.mark.fmu
@pytest.mark.slow
@pytest.mark.parametrize("limit", ["tmpfs", "rlimit"])
def test_a_full_disk_is_named_with_the_step_and_what_is_readable(tmp_path, limit):
    """A real limit: a 512 KiB tmpfs (as root), or RLIMIT_FSIZE (anyone). The run ends with
    the summary, an error naming the log, the step and the readable steps; the log reads as a
    truncated log and ``bipform recover`` makes it whole."""
    import resource

    fmus = tmp_path / "fmus"
    build = _bipform("fmus", "build", str(SPEC), "--out", str(fmus))
    assert build.returncode == 0, build.stderr
    preexec = None
    if limit == "tmpfs":
        disk = tmp_path / "disk"
        if not _mount_tmpfs(disk, "512k"):
            pytest.skip("mounting a tmpfs needs root")
    else:
        disk = tmp_path / "disk"
        disk.mkdir()
        cap = 512 * 1024

        def preexec():  # a file may not grow beyond 512 KiB; EFBIG instead of SIGXFSZ
            signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
            resource.setrlimit(resource.RLIMIT_FSIZE, (cap, cap))

    out = disk / "full.mcap"
    try:
        r = subprocess.run(
            [sys.executable, "-m", "bipform.orchestrator.cli", "run", str(SPEC)]
            + ["--transport", "local", "--steps", "1000000", "--no-progress"]
            + ["--fmu-dir", str(fmus), "--out", str(out)],
            capture_output=True,
            text=True,
            timeout=600,
            preexec_fn=preexec,
        )
        assert r.returncode == 1, (r.stdout, r.stderr)
        why = "No space left on device" if limit == "tmpfs" else "File too large"
        m = re.search(
            rf"error: {re.escape(str(out))}: cannot write step (\d+): {why} .*; steps 0\.\.(\d+) "
            r"are on disk and readable \(bipform verify .*bipform recover",
            r.stderr,
        )
        assert m, r.stderr
        assert "Traceback" not in r.stderr
        assert "steps completed:" in r.stdout and f"log: {out}" in r.stdout  # the summary
        assert out.is_file() and not list(disk.glob("*.partial"))
        log = read_log(out)
        readable = int(m.group(2)) + 1
        assert log.truncated and log.complete_steps() >= readable > 0
        fixed = recover_log(out, tmp_path / "fixed.mcap")  # written outside the full disk
        assert fixed.steps >= readable
    finally:
        if limit == "tmpfs":
            subprocess.run(["umount", str(disk)])


@pytest.mark.slow
@pytest.mark.fmu
@pytest.mark.zenoh
@pytest.mark.timeout(1800)
def test_the_installed_wheel_runs_the_demo_in_an_empty_folder(tmp_path):
    """Build the wheel from the repository's files, install it into a fresh venv (no index:
    the dependencies come from the test environment's site-packages), run ``bipform demo``
    in an empty folder: the shipped scenarios are found, both runs verify."""
    import sysconfig

    src = tmp_path / "src"
    files = subprocess.run(
        ["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True
    ).stdout.split(b"\0")
    for name in filter(None, files):
        dst = src / name.decode()
        dst.parent.mkdir(parents=True, exist_ok=True)
        if (ROOT / name.decode()).is_file():
            dst.write_bytes((ROOT / name.decode()).read_bytes())
    dist = tmp_path / "dist"
    w = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "--no-index"]
        + ["-w", str(dist), str(src)],
        capture_output=True,
        text=True,
    )
    if w.returncode != 0 and "No module named" in w.stderr:
        pytest.skip(f"cannot build a wheel here: {w.stderr.strip().splitlines()[-1]}")
    assert w.returncode == 0, w.stderr
    (wheel,) = dist.glob("bipform-*.whl")
    with zipfile.ZipFile(wheel) as z:
        names = set(z.namelist())
    assert "bipform/specs/paper_example.toml" in names
    assert "bipform/fmus/c/plant_common.c" in names
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True)
    vpy = venv / "bin" / "python"
    site = subprocess.run(
        [str(vpy), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout.strip()
    # the dependencies: the test environment's site-packages as a plain path entry (its own
    # .pth files, among them the editable bipform, are not processed from there)
    Path(site, "deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    inst = subprocess.run(
        [sys.executable, "-m", "pip", "install", "--no-deps", "--no-index", "--target", site]
        + [str(wheel)],
        capture_output=True,
        text=True,
    )
    assert inst.returncode == 0, inst.stderr
    shutil_which = venv / "bin" / "bipform"
    shutil_which.write_text(
        f"#!{vpy}\nimport sys\nfrom bipform.orchestrator.cli import main\nsys.exit(main())\n"
    )
    shutil_which.chmod(0o755)
    empty = tmp_path / "empty"
    empty.mkdir()
    where = subprocess.run(
        [str(vpy), "-c", "import bipform, sys; print(bipform.__file__)"],
        cwd=empty,
        capture_output=True,
        text=True,
        check=True,
    ).stdout.strip()
    assert where.startswith(site), where  # the wheel's bipform, not the repository's
    env = dict(os.environ, PATH=f"{venv / 'bin'}:{os.environ.get('PATH', '')}")
    demo = subprocess.run(
        [str(venv / "bin" / "bipform"), "demo"],
        cwd=empty,
        capture_output=True,
        text=True,
        env=env,
        timeout=1500,
    )
    assert demo.returncode == 0, (demo.stdout[-3000:], demo.stderr[-3000:])
    assert demo.stdout.count("verdict: PASS") == 2, demo.stdout[-3000:]
    assert (empty / "runs" / "paper_example.mcap").is_file()
    assert (empty / "runs" / "paper_example_output.mcap").is_file()
