"""Conformance: bipform held to its written specifications by code written from them alone.

- ``tests/conformance/minimal_agent.py`` (written from ``specs/protocol.md`` only; zenoh,
  hashlib, hmac, struct, json, numpy) joins the paper's example in place of one of bipform's
  agents: every channel of the resulting MCAP log equals the all-bipform run's (made by
  ``bipform run``) bit for bit, law (16) and law (50);
- the same agent speaking protocol version 1 is refused, and both the orchestrator and the
  agent name versions 1 and 2; an orchestrator of version 1 is refused by either agent;
- ``tests/conformance/log_reader.py`` (written from ``specs/log.md`` only; mcap, json) gives
  the arrays of bipform's ``read_log``, and the logs follow log.md's schemas and time rules.

Zenoh tests run on 127.0.0.1 with multicast scouting off and free ports.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import subprocess
import sys
import time
from pathlib import Path

import jsonschema
import numpy as np
import pytest
from bipform.orchestrator.log.mcaplog import McapLogger, read_log

from bipform.errors import ProtocolError

ROOT = Path(__file__).resolve().parent.parent
SPECS = ROOT / "specs"
CONFORMANCE = ROOT / "tests" / "conformance"
MINIMAL = CONFORMANCE / "minimal_agent.py"
PEER_MAIN = (sys.executable, "-m", "bipform.agents.peer.main")
SECRET = bytes(range(40, 72))

sys.path.insert(0, str(CONFORMANCE))
import log_reader  # noqa: E402
import minimal_agent  # noqa: E402

LAWS = {"state": "paper_example.toml", "output": "paper_example_output.toml"}


# -- helpers ----------------------------------------------------------------------------------
def process_key(run: str, process: str) -> str:
    """The key file text of ``process`` (what the orchestrator of SECRET would write)."""
    from bipform.agents.peer.keyring import ProcessKey, process_secret

    return ProcessKey(run, process, process_secret(SECRET, run, process)).to_text()


def child_env() -> dict[str, str]:
    env = dict(os.environ)
    env.pop("BIPFORM_SECRET", None)  # the key file is the only way in
    return env


def reap(procs, timeout: float = 15.0) -> list[int | None]:
    deadline = time.monotonic() + timeout
    codes: list[int | None] = []
    for p in procs:
        try:
            codes.append(p.wait(timeout=max(deadline - time.monotonic(), 0.1)))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()
            codes.append(None)
    return codes


def free_endpoint() -> str:
    from bipform.orchestrator.transports.zenoh import free_port

    return f"tcp/127.0.0.1:{free_port()}"


@pytest.fixture(scope="module")
def fmu_dir(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("fmus")


@pytest.fixture(scope="module")
def bipform_logs(tmp_path_factory, fmu_dir) -> dict[str, Path]:
    """The all-bipform runs: ``bipform run`` (FMUs, Zenoh, six spawned bipform agents)."""
    out_dir = tmp_path_factory.mktemp("bipform-runs")
    logs = {}
    for law, spec in LAWS.items():
        out = out_dir / f"{law}.mcap"
        argv = [sys.executable, "-m", "bipform.orchestrator.cli", "run", str(SPECS / spec)]
        argv += ["--out", str(out), "--no-progress", "--fmu-dir", str(fmu_dir)]
        argv += ["--run-id", f"conformance-bipform-{law}"]
        done = subprocess.run(argv, capture_output=True, text=True, timeout=120, cwd=ROOT)
        assert done.returncode == 0, done.stdout + done.stderr
        logs[law] = out
    return logs


def run_with_minimal_agent(spec: Path, replace: int, out: Path, tmp: Path, fmu_dir: Path):
    """The paper's example with external agents: bipform's for all but ``replace``, which is
    the minimal agent; every agent started from the command line the orchestrator prints."""
    from bipform.orchestrator.master import run
    from bipform.orchestrator.spec import load_scenario
    from bipform.orchestrator.transports.zenoh import ZenohTransport

    procs: dict[int, subprocess.Popen] = {}
    lines: list[str] = []

    def on_command(line: str) -> None:
        lines.append(line)
        argv = shlex.split(line)
        args = argv[argv.index("--run") :]  # the flags of `bipform agent` (protocol.md 17)
        i = int(args[args.index("--agent") + 1])
        head = [sys.executable, str(MINIMAL)] if i == replace else list(PEER_MAIN)
        log = open(tmp / f"agent{i}.log", "w")  # noqa: SIM115 - closed by the child's exit
        procs[i] = subprocess.Popen(
            [*head, *args], stdout=log, stderr=subprocess.STDOUT, env=child_env(), cwd=tmp
        )
        log.close()

    tr = ZenohTransport(
        agents="external",
        on_command=on_command,
        agent_command=PEER_MAIN,
        key_file=tmp / "run.key",
        join_timeout=60,
    )
    try:
        res = run(
            load_scenario(spec),
            transport=tr,
            observers=[McapLogger(out)],
            fmu_dir=fmu_dir,
            run_id=f"conformance-minimal-{replace}",
            secret=SECRET,
        )
    finally:
        codes = reap(list(procs.values()))
    outputs = {i: (tmp / f"agent{i}.log").read_text() for i in procs}
    return res, dict(zip(procs, codes, strict=True)), outputs, lines


def assert_channels_equal(ref: Path, got: Path) -> None:
    """Every recorded channel value, bit for bit (both readers), and the time fields."""
    a, b = log_reader.read(ref), log_reader.read(got)
    assert list(a.channels) == list(b.channels)
    for topic, ca in a.channels.items():
        cb = b.channels[topic]
        assert ca.payloads == cb.payloads, f"{topic}: messages differ"
        assert ca.values.tobytes() == cb.values.tobytes(), topic
        for name in ("steps", "sequences", "log_times", "publish_times"):
            assert np.array_equal(getattr(ca, name), getattr(cb, name)), (topic, name)
        assert ca.metadata == cb.metadata and ca.schema == cb.schema, topic
    ra, rb = read_log(ref), read_log(got)
    for topic, ca in ra.channels.items():
        assert ca.values.tobytes() == rb.channels[topic].values.tobytes(), topic


# -- an agent written from protocol.md joins a bipform run --------------------------------------
@pytest.mark.zenoh
@pytest.mark.parametrize(
    "law, replace",
    [("state", 1), ("output", 5)],  # 1: pinned, feeds 2 and 3; 5: three signed in-links
)
def test_minimal_agent_in_place_of_a_bipform_agent_gives_the_same_log(
    law, replace, bipform_logs, fmu_dir, tmp_path
):
    out = tmp_path / "minimal.mcap"
    res, codes, outputs, lines = run_with_minimal_agent(
        SPECS / LAWS[law], replace, out, tmp_path, fmu_dir
    )
    assert res.status == "ok", f"{res.error}\n{outputs}"
    assert res.completed == 150
    assert codes == {i: 0 for i in range(1, 7)}, outputs
    assert f"minimal agent {replace}: joined run" in outputs[replace], outputs[replace]
    assert "run stopped by the orchestrator" in outputs[replace]
    assert len(lines) == 6 and all("--key-file" in line for line in lines)
    # the minimal agent answered CONTROL stats; nothing was rejected anywhere
    stats = res.stats
    assert stats["rejected"] == {}, stats
    assert stats["agents"][str(replace)]["accepted"] >= 2 * 150
    assert_channels_equal(bipform_logs[law], out)
    meta = log_reader.read(out).metadata
    assert meta["bipform.run"]["transport"] == "zenoh"
    assert meta["bipform.result"]["status"] == "ok"


# -- versions ---------------------------------------------------------------------------------
@pytest.mark.zenoh
def test_minimal_agent_speaking_version_1_is_refused_naming_both_versions(tmp_path):
    from bipform.agents.control.design import design
    from bipform.agents.control.laws import agent_configs
    from bipform.orchestrator.spec import load_scenario
    from bipform.orchestrator.transport import RunSetup
    from bipform.orchestrator.transports.zenoh import ZenohTransport

    sc = load_scenario(SPECS / "paper_example.toml")
    run_id = "conformance-version"
    endpoint = free_endpoint()
    key_file = tmp_path / "run.key"
    key_file.write_text(process_key(run_id, "agents/2"))
    key_file.chmod(0o600)  # agents refuse a key file others may read
    agent = subprocess.Popen(
        [sys.executable, str(MINIMAL), "--run", run_id, "--agent", "2", "--connect", endpoint]
        + ["--key-file", str(key_file), "--protocol-version", "1", "--join-timeout", "8"],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=child_env(),
    )
    tr = ZenohTransport(
        agents="external",
        listen=[endpoint],
        key_file=key_file,
        on_command=lambda line: None,
        join_timeout=4,
    )
    try:
        # the refusal does not end the run by itself (an unauthenticated JOIN must not);
        # the run cannot start without agent 2, and the join timeout names the refusal
        with pytest.raises(ProtocolError) as info:
            tr.start(RunSetup(run_id, agent_configs(sc, design(sc)), secret=SECRET))
    finally:
        tr.close()
        out, _ = agent.communicate(timeout=20)
    orchestrator_says = str(info.value)
    assert orchestrator_says.startswith(
        "agent 2 speaks bipform wire protocol version 1; this orchestrator speaks version 2"
    ), orchestrator_says
    assert "agent 2 was refused" in orchestrator_says
    # the refusal is plain text (a peer of another version cannot be authenticated): the
    # agent counts it as unauthenticated, asks until its join timeout, then names it
    assert agent.returncode == 1, out
    assert "unauthenticated refusal: agent 2 speaks bipform wire protocol version 1" in out, out
    assert "this orchestrator speaks version 2" in out, out


@pytest.mark.zenoh
@pytest.mark.parametrize("which", ["bipform", "minimal"])
def test_an_orchestrator_of_version_1_is_refused_by_either_agent(which, tmp_path):
    """protocol.md 15: an agent refuses a CONFIG of another version, naming both."""
    import zenoh

    run_id = "conformance-v1-orchestrator"
    endpoint = free_endpoint()
    key_file = tmp_path / "run.key"
    key_file.write_text(process_key(run_id, "agents/1"))
    key_file.chmod(0o600)  # agents refuse a key file others may read
    conf = zenoh.Config()
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps([endpoint]))
    v1 = minimal_agent.Wire({"join": b"k" * 32}, run_id, 1)  # the version byte is what counts
    asked: list[str] = []

    def on_query(query) -> None:
        asked.append(str(query.key_expr))
        reply = v1.json(minimal_agent.CONFIG, 0, 1, 0, {"protocol": 1}, [1])
        query.reply(query.key_expr, reply)
        query.drop()

    head = list(PEER_MAIN) if which == "bipform" else [sys.executable, str(MINIMAL)]
    with zenoh.open(conf) as session:
        queryable = session.declare_queryable(f"bipform/{run_id}/config/agent/1", on_query)
        token = session.liveliness().declare_token(f"bipform/{run_id}/alive/orchestrator")
        done = subprocess.run(
            [*head, "--run", run_id, "--agent", "1", "--connect", endpoint]
            + ["--key-file", str(key_file), "--join-timeout", "20"],
            capture_output=True,
            text=True,
            timeout=40,
            env=child_env(),
        )
        token.undeclare()
        queryable.undeclare()
    assert asked, "the agent never asked for its configuration"
    assert done.returncode == 1, done.stdout + done.stderr
    assert (
        "orchestrator speaks bipform wire protocol version 1; this agent 1 speaks version 2"
        in done.stderr
    )


# -- a reader written from log.md -------------------------------------------------------------
def assert_reader_matches_read_log(path: Path) -> None:
    mine, theirs = log_reader.read(path), read_log(path)
    assert mine.header == theirs.header
    assert mine.metadata == theirs.metadata
    assert {n: (a.media_type, a.data) for n, a in theirs.attachments.items()} == mine.attachments
    assert mine.truncated == theirs.truncated
    assert list(mine.channels) == list(theirs.channels)
    for topic, ch in theirs.channels.items():
        got = mine.channels[topic]
        for name in ("steps", "sequences", "log_times", "publish_times"):
            ref = getattr(ch, name)
            assert getattr(got, name).dtype == ref.dtype and np.array_equal(
                getattr(got, name), ref
            ), (topic, name)
        assert got.values.shape == ch.values.shape and got.values.tobytes() == ch.values.tobytes()
        assert got.metadata == ch.metadata
        assert (got.schema_name, got.schema_encoding) == (ch.schema_name, ch.schema_encoding)
        assert got.norm == ch.extra.get("norm", [])
    assert mine.json("bipform.design", "json") == theirs.design
    if theirs.result is not None:  # absent in a truncated log
        assert mine.json("bipform.result", "stats") == theirs.result["stats"]


@pytest.mark.zenoh
@pytest.mark.parametrize("law", ["state", "output"])
def test_log_reader_reproduces_read_log_for_bipform_run_logs(law, bipform_logs):
    assert_reader_matches_read_log(bipform_logs[law])


@pytest.mark.parametrize(
    "name",
    ["paper_example_state.mcap", "paper_example_output.mcap", "printed_gains_literal_forced.mcap"],
)
def test_log_reader_reproduces_read_log_for_recorded_logs(name):
    assert_reader_matches_read_log(ROOT / "tests" / "data" / name)


def test_log_reader_on_nonfinite_and_truncated_logs(tmp_path, paper):
    from bipform.agents.control.design import design
    from bipform.agents.control.refsim import simulate
    from bipform.orchestrator.log.testing import records_from_trajectory, refsim_run_info
    from bipform.orchestrator.observers import RunResult, StepRecord

    d = design(paper)
    recs = records_from_trajectory(paper, d, simulate(paper, d, 40))
    bad = recs[2]
    x = [v.copy() for v in bad.x]
    x[0][:] = [np.nan, np.inf, -np.inf, -0.0]
    e = [v.copy() for v in bad.e]
    e[1][0] = np.inf
    recs[2] = StepRecord(bad.k, bad.r, x, bad.y, bad.u, bad.eta, bad.xhat, e)
    path = tmp_path / "nonfinite.mcap"
    with McapLogger(path, chunk_size=4096) as lg:
        lg.start(refsim_run_info(paper, d, steps=40))
        for r in recs:
            lg.step_complete(r.k, r)
        lg.finish(RunResult("ok", 40))
    assert_reader_matches_read_log(path)
    got = log_reader.read(path).channels
    assert got["/agent/1/x"].values[2].tobytes() == x[0].tobytes()
    assert got["/agent/2/e"].norm[2] is None
    assert got["/formation/max_error"].values[2, 0] == np.inf
    cut = tmp_path / "cut.mcap"
    data = path.read_bytes()
    cut.write_bytes(data[: len(data) * 2 // 3])
    assert log_reader.read(cut).truncated
    assert_reader_matches_read_log(cut)


def test_log_reader_refuses_another_log_format(tmp_path, paper):
    from bipform.orchestrator.log.testing import rewrite_log, write_refsim_log

    src = write_refsim_log(tmp_path / "one.mcap", paper, steps=3)

    def format_2(name: str, meta: dict[str, str]) -> dict[str, str]:
        return {**meta, "log_format": "2"} if name == "bipform.run" else meta

    dst = tmp_path / "two.mcap"
    rewrite_log(src, dst, metadata=format_2)
    with pytest.raises(
        log_reader.LogFormatError, match="log format 2; this reader reads log format 1"
    ):
        log_reader.read(dst)


# -- the logs follow log.md -------------------------------------------------------------------
def log_md_schemas() -> dict[str, dict]:
    """The nine schemas as specs/log.md section 5 writes them."""
    text = (SPECS / "log.md").read_text(encoding="utf-8")
    section = text[text.index("## 5. Schemas") : text.index("## 6. Metadata")]
    blocks = [json.loads(b) for b in re.findall(r"```json\n(.*?)```", section, re.S)]
    template, norm, scalar = blocks
    rows = re.findall(r"^\| `(bipform\.\w+)` \| (\w+) \| (.*) \|$", section, re.M)
    out = {}
    for name, signal, desc in rows:
        schema = json.loads(json.dumps(template))
        schema["title"] = name
        props = schema["properties"]
        if signal == "max_error":
            schema["description"] = re.search(r"schema: `(.*?)`", desc).group(1)
            props["value"] = scalar["value"]
        else:
            schema["description"] = props["value"]["description"] = desc.strip("`")
        if signal == "e":
            nonfinite = props.pop("nonfinite")
            props.update(norm)
            props["nonfinite"] = nonfinite
        out[name] = schema
    assert len(out) == 9
    return out


def expected_topics(N: int, law: str) -> list[str]:
    """log.md section 2, in channel order."""
    signals = ["x", "y", "u", "eta"] + (["xhat"] if law == "output" else []) + ["e"]
    agents = [f"/agent/{i}/{s}" for i in range(1, N + 1) for s in signals]
    return ["/leader/r", "/leader/y_r", *agents, "/formation/max_error"]


@pytest.mark.zenoh
@pytest.mark.parametrize("law", ["state", "output"])
def test_bipform_run_logs_follow_log_md(law, bipform_logs):
    log = log_reader.read(bipform_logs[law])
    run = log.metadata["bipform.run"]
    assert run["log_format"] == "1" and run["law"] == law
    N, Ts, Ts_ns = int(run["N"]), float(run["Ts"]), int(run["Ts_ns"])
    assert Ts_ns == round(Ts * 1e9)
    assert list(log.channels) == expected_topics(N, law)
    schemas = log_md_schemas()
    K = int(log.metadata["bipform.result"]["completed"])
    for topic, ch in log.channels.items():
        assert ch.schema == schemas[ch.schema_name], topic
        assert ch.schema_encoding == "jsonschema"
        assert ch.values.shape == (K, int(ch.metadata["size"]))
        assert ch.steps.tolist() == ch.sequences.tolist() == list(range(K))
        assert (ch.log_times == ch.steps * Ts_ns).all() and (ch.publish_times == ch.log_times).all()
        validator = jsonschema.Draft202012Validator(ch.schema)
        for k, raw in enumerate(ch.payloads):
            obj = json.loads(raw)
            validator.validate(obj)
            assert obj["k"] == k and obj["t"] == k * Ts
            assert raw == json.dumps(obj, separators=(",", ":")).encode()
    spec = log.metadata["bipform.scenario"]["spec_file"]
    media, data = log.attachments[spec]
    assert media == "application/toml" and data.startswith(b"#:schema ./scenario.schema.json")
    import hashlib

    assert hashlib.sha256(data).hexdigest() == log.metadata["bipform.scenario"]["spec_sha256"]
