"""The Zenoh transport against the in-process reference, with real sessions on 127.0.0.1.

Every test opens real Zenoh sessions (peer mode, multicast scouting off, free ports) and real
agent processes; waits are on events or bounded polls. The closed loop is a small numpy
plant loop (x(k+1) = A x + B u, y = C x + D u; meas = x(k) for law 16, y(k-1) for law 50),
so every reply must equal :class:`LocalTransport`'s bit for bit.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from bipform.agents.control.design import design
from bipform.agents.control.laws import agent_configs
from bipform.agents.peer.keyring import JoinKeyRing, ProcessKey, RunKeyRing, process_secret
from bipform.agents.peer.keys import RunKeys
from bipform.agents.peer.wire import Kind, Signer
from bipform.orchestrator.transport import LocalTransport, RunSetup

from bipform.errors import PeerError, ProtocolError, TransportTimeout

zenoh = pytest.importorskip("zenoh")

from bipform.orchestrator.transports.zenoh import ZenohTransport, free_port  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
SPECS = ROOT / "specs"
SECRET = bytes(range(100, 132))
PEER_MAIN = (sys.executable, "-m", "bipform.agents.peer.main")


# -- helpers ----------------------------------------------------------------------------------
def closed_loop(scenario, dsg, transport, steps, *, on_step=None):
    """Drive ``transport`` with numpy plants; return the replies of every step."""
    fs = scenario.followers
    x = [np.array(f.x0, dtype=float) for f in fs]
    r = np.array(scenario.leader.r0, dtype=float)
    y_prev = [None] * len(fs)
    out = []
    for k in range(steps):
        meas = list(x) if dsg.law == "state" else list(y_prev)
        replies = transport.exchange(k, r, meas)
        out.append(replies)
        for n, f in enumerate(fs):
            u = replies[n].u
            y_prev[n] = f.C @ x[n] + f.D @ u
            x[n] = f.A @ x[n] + f.B @ u
        r = scenario.leader.S @ r
        if on_step is not None:
            on_step(k)
    return out


def reference(scenario, dsg, steps):
    loc = LocalTransport()
    loc.start(RunSetup("reference", agent_configs(scenario, dsg)))
    try:
        return closed_loop(scenario, dsg, loc, steps)
    finally:
        loc.close()


def assert_identical(ref, got):
    assert len(ref) == len(got)
    for k, (ra, rb) in enumerate(zip(ref, got, strict=True)):
        assert len(ra) == len(rb)
        for i, (a, b) in enumerate(zip(ra, rb, strict=True), start=1):
            where = f"agent {i}, step {k}"
            assert a.u.tobytes() == b.u.tobytes(), f"u differs at {where}"
            assert a.eta.tobytes() == b.eta.tobytes(), f"eta differs at {where}"
            if a.xhat is None:
                assert b.xhat is None, where
            else:
                assert a.xhat.tobytes() == b.xhat.tobytes(), f"xhat differs at {where}"


def load(name: str):
    from bipform.orchestrator.spec import load_scenario

    s = load_scenario(SPECS / name)
    return s, design(s)


def reap(procs, timeout=10.0):
    """Wait for processes (bounded); kill leftovers; return their exit codes."""
    deadline = time.monotonic() + timeout
    codes = []
    for p in procs:
        try:
            codes.append(p.wait(timeout=max(deadline - time.monotonic(), 0.1)))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()
            codes.append(None)
    return codes


def wait_until(pred, timeout, what):
    deadline = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.02)


def agent_env(
    secret: bytes | None = None, run: str = "r1", process: str = "agents/1"
) -> dict[str, str]:
    """The environment of an agent process; with ``secret``: the key of process ``process``
    of run ``run`` derived from that run secret (the key file's text) in $BIPFORM_SECRET."""
    env = dict(os.environ)
    env.pop("BIPFORM_SECRET", None)
    if secret is not None:
        key = ProcessKey(run, process, process_secret(secret, run, process))
        env["BIPFORM_SECRET"] = key.to_text()
    return env


def peer_config(connect):
    from bipform.agents.peer.session import make_zenoh_config

    return make_zenoh_config(connect=connect, listen=["tcp/127.0.0.1:0"])


# -- bit identity -----------------------------------------------------------------------------
@pytest.mark.zenoh
@pytest.mark.parametrize("spec", ["paper_example.toml", "paper_example_output.toml"])
def test_paper_example_six_processes_bit_identical(spec):
    scenario, dsg = load(spec)
    assert dsg.law == ("state" if spec == "paper_example.toml" else "output")
    ref = reference(scenario, dsg, 100)
    tr = ZenohTransport(agents="spawn", agents_per_process=1)
    try:
        tr.start(RunSetup("paper-" + dsg.law, agent_configs(scenario, dsg), timeout=10))
        assert len(tr.processes) == 6
        got = closed_loop(scenario, dsg, tr, 100)
        stats = tr.stats()
    finally:
        tr.close()
    assert_identical(ref, got)
    assert stats["rejected"] == {}
    assert stats["steps"] == 100
    assert set(stats["agents"]) == {str(i) for i in range(1, 7)}
    assert stats["orchestrator"]["accepted"] >= 600  # 6 agents x 100 U replies
    assert all(p.poll() == 0 for p in tr.processes)  # stopped cleanly, no orphans
    # the step path ran in the Zenoh callbacks from the first steps on (runtime docstring)
    assert set(stats["direct_from"]) == {str(i) for i in range(1, 7)}
    assert max(stats["direct_from"].values()) <= 1


@pytest.mark.zenoh
@pytest.mark.slow
def test_generated_48_agents_packed_two_processes():
    from bipform.agents.control.generate import generate_scenario

    scenario = generate_scenario(48, seed=5, feedthrough=4, law="output")
    dsg = design(scenario)
    ref = reference(scenario, dsg, 100)
    tr = ZenohTransport(agents_per_process=24)
    try:
        tr.start(RunSetup("gen48", agent_configs(scenario, dsg), secret=SECRET, timeout=20))
        assert len(tr.processes) == 2
        got = closed_loop(scenario, dsg, tr, 100)
        stats = tr.stats()
    finally:
        tr.close()
    assert_identical(ref, got)
    assert stats["rejected"] == {}
    assert len(stats["agents"]) == 48
    assert all(p.poll() == 0 for p in tr.processes)


@pytest.mark.zenoh
def test_through_a_router_with_client_agents():
    """Distributed layout: a Zenoh router, the orchestrator and the agents as its clients."""
    from bipform.agents.peer.session import make_zenoh_config

    scenario, dsg = load("paper_example_output.toml")
    ref = reference(scenario, dsg, 50)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = zenoh.open(make_zenoh_config(mode="router", listen=[endpoint]))
    tr = ZenohTransport(
        mode="client", connect=[endpoint], listen=[], agent_mode="client", agents_per_process=3
    )
    try:
        tr.start(RunSetup("router-1", agent_configs(scenario, dsg), secret=SECRET))
        got = closed_loop(scenario, dsg, tr, 50)
        assert tr.stats()["rejected"] == {}
    finally:
        tr.close()
        router.close()
    assert_identical(ref, got)
    assert f"--connect {endpoint} --mode client" in tr.commands[0]


# -- external agents, any order ---------------------------------------------------------------
@pytest.mark.zenoh
def test_external_agents_any_order_before_and_after_the_orchestrator(tmp_path):
    scenario, dsg = load("paper_example.toml")
    ref = reference(scenario, dsg, 60)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    key_file = tmp_path / "run.key"
    run = "external-1"
    # the key of process "agents/5,6" (what the orchestrator writes; derived from the run
    # secret, so agent 6 can start before the orchestrator exists)
    early_key = tmp_path / "early.key"
    early_key.write_text(
        ProcessKey(run, "agents/5,6", process_secret(SECRET, run, "agents/5,6")).to_text()
    )
    early_key.chmod(0o600)  # agents refuse a key file others may read
    logs = []

    def launch(argv):
        log = open(tmp_path / f"agent{len(logs)}.log", "w+")
        logs.append(log)
        return subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, env=agent_env())

    # agent 6 is up before the orchestrator exists
    early = launch(
        [
            *PEER_MAIN,
            "--run",
            run,
            "--agent",
            "6",
            "--connect",
            endpoint,
            "--key-file",
            str(early_key),
        ]
    )
    commands: list[str] = []
    procs = [early]
    all_printed = threading.Event()

    def on_command(line: str) -> None:
        commands.append(line)
        if len(commands) == 3:
            all_printed.set()

    def launcher() -> None:
        all_printed.wait(30)
        import shlex

        for line in reversed(commands):  # reverse order, after the orchestrator
            argv = shlex.split(line)
            ids = argv[argv.index("--agent") + 1]
            ids = ",".join(i for i in ids.split(",") if i != "6")  # 6 is already running
            if ids:
                argv[argv.index("--agent") + 1] = ids
                procs.append(launch(argv))
            time.sleep(0.1)

    tr = ZenohTransport(
        agents="external",
        agents_per_process=2,
        listen=[endpoint],
        key_file=key_file,
        on_command=on_command,
        agent_command=PEER_MAIN,
        join_timeout=60,
    )
    th = threading.Thread(target=launcher, daemon=True)
    th.start()
    try:
        tr.start(RunSetup(run, agent_configs(scenario, dsg), secret=SECRET, timeout=10))
        got = closed_loop(scenario, dsg, tr, 60)
        stats = tr.stats()
    finally:
        tr.close()
        th.join(5)
        codes = reap(procs)
    assert_identical(ref, got)
    assert stats["rejected"] == {}
    # the printed commands are complete and runnable
    assert len(commands) == 3
    for line in commands:
        assert f"--run {run}" in line and f"--connect {endpoint}" in line
        assert f"--key-file {tmp_path / 'run.agents-'}" in line  # one key file per process
        assert SECRET.hex() not in (tmp_path / line.rsplit(" ", 1)[-1]).read_text()
    assert codes == [0] * len(procs)
    text = "".join((log.seek(0), log.read())[1] for log in logs)
    assert "run stopped by the orchestrator" in text


@pytest.mark.zenoh
def test_a_process_of_many_external_agents_gets_a_key_file_the_file_system_takes(tmp_path):
    """The key file of a process is named after its agents; 100 ids in one process would make
    a name past the file system's 255 bytes: it is shortened by a hash, the label (every id)
    inside."""
    from bipform.agents.control.generate import generate_scenario

    from bipform.errors import BipformError

    scenario = generate_scenario(100, seed=1)
    configs = agent_configs(scenario, design(scenario))
    commands: list[str] = []
    tr = ZenohTransport(
        agents="external",
        agents_per_process=100,
        key_file=tmp_path / "run.key",
        on_command=commands.append,
        agent_command=PEER_MAIN,
        join_timeout=1,
    )
    try:
        with pytest.raises(BipformError):  # nobody starts the agents: the join times out
            tr.start(RunSetup("many-ids", configs, secret=SECRET, timeout=10))
    finally:
        tr.close()
    assert len(commands) == 1
    path = Path(commands[0].rsplit(" ", 1)[-1])
    assert len(path.name.encode()) <= 255 and path.is_file()
    key = ProcessKey.from_text(path.read_text())
    assert key.process == "agents/" + ",".join(map(str, range(1, 101)))
    assert key.secret == process_secret(SECRET, "many-ids", key.process)


# -- forged and replayed messages -------------------------------------------------------------
@pytest.mark.zenoh
def test_forged_and_replayed_messages_change_nothing_and_are_counted():
    scenario, dsg = load("paper_example.toml")
    steps = 80
    ref = reference(scenario, dsg, steps)
    run = "forged-1"
    keys = RunKeys(run)
    tr = ZenohTransport(agents_per_process=1)
    forger = None
    captured: list[bytes] = []
    subs: list = []

    pubs: dict = {}

    def attack(k: int) -> None:
        nonlocal forger
        if k == 25:
            connect()
        elif k == 30:
            forge(k)

    def connect() -> None:
        nonlocal forger
        forger = zenoh.open(peer_config(tr.endpoints))
        # a peer of the mesh: the orchestrator and the 6 agent processes
        wait_until(lambda: len(list(forger.info.peers_zid())) >= 7, 20, "the forger to mesh")
        subs.append(
            forger.declare_subscriber(
                keys.eta(1),
                zenoh.handlers.Callback(
                    lambda s: captured.append(s.payload.to_bytes()), indirect=False
                ),
            )
        )
        pubs.update(
            {
                key: forger.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
                for key in (keys.eta(4), keys.eta(0), keys.u(3), keys.meas(2), keys.eta(1))
            }
        )
        wait_until(
            lambda: all(p.matching_status.matching for p in pubs.values()),
            10,
            "subscribers of the forged keys",
        )

    def forge(k: int) -> None:
        out = {4: (1, 5, 6), 5: (1, 5, 6), 0: (1, 4)}
        wrong = Signer(RunKeyRing(b"not the run secret!!", run, out=out), run)
        right = Signer(RunKeyRing(SECRET, run, out=out), run)  # every key of the run
        other = Signer(RunKeyRing(SECRET, "another-run", out=out), "another-run")
        now = k + 1
        eta = np.full(4, 1e3)
        for n in range(3):  # wrong secret: bad_mac at agents 1, 5, 6 (in-links from 4)
            pubs[keys.eta(4)].put(wrong.floats(Kind.ETA, 4, 4, now + n % 2, eta))
        pubs[keys.eta(0)].put(wrong.floats(Kind.ETA, 0, 0, now, eta))  # r: agents 1, 4
        pubs[keys.u(3)].put(wrong.floats(Kind.U, 3, 3, now, np.zeros(8)))  # orchestrator
        pubs[keys.meas(2)].put(wrong.floats(Kind.MEAS, 0, 2, now, np.zeros(4)))  # agent 2
        # the right secret but the wrong sender for the key (agents 1, 5, 6 hold no key of a
        # link 5 -> them: bad_mac), another run, NaN
        pubs[keys.eta(4)].put(right.floats(Kind.ETA, 5, 5, now, eta))
        pubs[keys.eta(4)].put(other.floats(Kind.ETA, 4, 4, now, eta))
        pubs[keys.eta(4)].put(right.floats(Kind.ETA, 4, 4, now, np.array([0, np.nan, 0, 0])))
        # replay: a genuine eta_1 message again, after it was used (agents 2 and 3)
        assert len(captured) >= 2, "the forger saw no genuine eta_1 message"
        pubs[keys.eta(1)].put(captured[0])

    try:
        tr.start(RunSetup(run, agent_configs(scenario, dsg), secret=SECRET, timeout=10))
        got = closed_loop(scenario, dsg, tr, steps, on_step=attack)
        stats = tr.stats()
    finally:
        tr.close()
        if forger is not None:
            forger.close()
    assert_identical(ref, got)  # nothing changed
    agents = stats["agents"]

    def rej(i: int, reason: str) -> int:
        return agents[str(i)]["rejected"].get(reason, 0)

    for i in (1, 5, 6):
        assert rej(i, "bad_mac") == 4 + (1 if i == 1 else 0), agents[str(i)]
        assert rej(i, "wrong_sender") == 0
        assert rej(i, "foreign_run") == 1
        assert rej(i, "malformed") == 1
    assert rej(4, "bad_mac") == 1  # the forged r
    assert rej(2, "bad_mac") == 1  # the forged measurement
    for i in (2, 3):
        assert rej(i, "stale") + rej(i, "duplicate") == 1
    assert stats["orchestrator"]["rejected"] == {"bad_mac": 1}
    assert stats["rejected"]["bad_mac"] == 3 * 3 + 3 + 2 + 1 + 1
    assert stats["rejected"].get("wrong_sender", 0) == 0
    assert stats["rejected"]["foreign_run"] == 3
    assert stats["rejected"]["malformed"] == 3
    assert all(p.poll() == 0 for p in tr.processes)


# -- failures ---------------------------------------------------------------------------------
@pytest.mark.zenoh
def test_killed_agent_ends_exchange_naming_agent_and_step():
    scenario, dsg = load("paper_example.toml")
    tr = ZenohTransport(agents_per_process=1)
    victim = None
    try:
        tr.start(RunSetup("kill-1", agent_configs(scenario, dsg), secret=SECRET, timeout=3))
        victim = tr.processes[3]  # agent 4: in-neighbour of agents 1, 5 and 6

        def kill(k: int) -> None:
            if k == 19:
                victim.send_signal(signal.SIGKILL)
                victim.wait(5)

        t0 = None
        with pytest.raises((PeerError, TransportTimeout)) as info:

            def on_step(k):
                nonlocal t0
                kill(k)
                t0 = time.monotonic()

            closed_loop(scenario, dsg, tr, 40, on_step=on_step)
        elapsed = time.monotonic() - t0
    finally:
        tr.close()
    msg = str(info.value)
    assert "agent 4" in msg and "step 20" in msg, msg
    # the barrier's timeout fired, not Zenoh's 10 s lease: a bound, with room for a loaded
    # machine (the property is that the error names agent 4 at step 20)
    assert elapsed < tr.timeout + 6.0
    assert victim is not None and victim.returncode == -signal.SIGKILL
    assert all(p.poll() is not None for p in tr.processes)  # no orphans after an error


@pytest.mark.zenoh
def test_join_timeout_names_the_missing_agents():
    scenario, dsg = load("paper_example.toml")
    tr = ZenohTransport(agents="external", on_command=lambda line: None, join_timeout=1.0)
    t0 = time.monotonic()
    try:
        with pytest.raises(
            TransportTimeout,
            match=r"6 of 6 agents did not join within 1 s: "
            r"agent 1 never asked for its configuration",
        ) as info:
            tr.start(RunSetup("nobody-1", agent_configs(scenario, dsg), secret=SECRET))
    finally:
        tr.close()
    assert info.value.agent == 1
    assert time.monotonic() - t0 < 20  # bounded (1 s join timeout; room for a loaded machine)


@pytest.mark.zenoh
def test_peer_of_another_protocol_version_is_refused_naming_both_versions():
    scenario, dsg = load("paper_example.toml")
    run = "version-1"
    errors: list[str] = []
    tr = ZenohTransport(agents="external", on_command=lambda line: None, join_timeout=20)

    def old_peer() -> None:
        wait_until(lambda: tr.endpoints, 10, "the orchestrator's endpoint")
        s = zenoh.open(peer_config(tr.endpoints))
        try:
            ring = JoinKeyRing(b"k" * 32)  # a version-1 peer cannot be authenticated anyway
            join = Signer(ring, run).encode(Kind.JOIN, 1, 1, 0, b"{}", version=1, to=[0])
            deadline = time.monotonic() + 10
            while not errors and time.monotonic() < deadline:
                for reply in s.get(RunKeys(run).config(1), payload=join, timeout=2.0):
                    if reply.err is not None:
                        errors.append(reply.err.payload.to_string())
        finally:
            s.close()

    th = threading.Thread(target=old_peer, daemon=True)
    th.start()
    try:
        with pytest.raises(
            ProtocolError,
            match="agent 1 speaks bipform wire protocol version 1; "
            "this orchestrator speaks version 2",
        ):
            tr.start(RunSetup(run, agent_configs(scenario, dsg), secret=SECRET))
    finally:
        tr.close()
        th.join(15)
    assert errors and "version 1" in errors[0] and "version 2" in errors[0]


@pytest.mark.zenoh
def test_agent_with_the_wrong_secret_is_refused(tmp_path):
    scenario, dsg = load("paper_example.toml")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    tr = ZenohTransport(
        agents="external", listen=[endpoint], on_command=lambda line: None, join_timeout=3.0
    )
    proc = subprocess.Popen(
        [
            *PEER_MAIN,
            "--run",
            "secret-1",
            "--agent",
            "2",
            "--connect",
            endpoint,
            "--join-timeout",
            "4",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=agent_env(b"\x01" * 32, "secret-1", "agents/2"),
    )
    try:
        with pytest.raises(TransportTimeout, match="agent 1 never asked"):
            tr.start(RunSetup("secret-1", agent_configs(scenario, dsg), secret=SECRET))
        out, _ = proc.communicate(timeout=15)
    finally:
        tr.close()
        reap([proc])
    # the orchestrator's refusal is signed with the real key of process agents/2, which this
    # agent does not hold: it cannot tell it from a forgery, so it asks until its join timeout
    assert proc.returncode == 1
    assert "error: agent 2: no authentic configuration" in out, out
    assert "configuration reply rejected (bad_mac)" in out
    assert "is the key file this run's" in out
    rejected = tr.stats()["orchestrator"]["rejected"]
    assert set(rejected) == {"bad_mac"} and rejected["bad_mac"] >= 1


@pytest.mark.zenoh
def test_controller_failure_in_a_peer_names_agent_and_step(monkeypatch):
    """Peers hosted in a thread of this process (same runtime, own session)."""
    from bipform.agents.peer import runtime

    class Faulty(runtime.AgentController):
        def control(self, k, meas):
            if self.cfg.i == 3 and k == 5:
                raise FloatingPointError("boom")
            return super().control(k, meas)

    monkeypatch.setattr(runtime, "AgentController", Faulty)
    scenario, dsg = load("paper_example.toml")
    run = "faulty-1"
    tr = ZenohTransport(agents="external", on_command=lambda line: None, join_timeout=30)
    outcome: list[BaseException] = []
    lines: list[str] = []

    def host() -> None:
        wait_until(lambda: tr.endpoints, 10, "the orchestrator's endpoint")
        key = ProcessKey(
            run, "agents/1,2,3,4,5,6", process_secret(SECRET, run, "agents/1,2,3,4,5,6")
        )
        proc = runtime.PeerProcess(
            run, range(1, 7), key, config=peer_config(tr.endpoints), log=lines.append
        )
        try:
            proc.run()
        except BaseException as exc:  # the thread reports it
            outcome.append(exc)

    th = threading.Thread(target=host, daemon=True)
    th.start()
    try:
        tr.start(RunSetup(run, agent_configs(scenario, dsg), secret=SECRET, timeout=5))
        with pytest.raises(
            PeerError,
            match=r"agent 3 \(vehicle3\) failed at step 5: "
            r"FloatingPointError: boom",
        ):
            closed_loop(scenario, dsg, tr, 10)
        with pytest.raises(ValueError, match=r"meas\[1\] \(agent 2\): expected 4 values, got 3"):
            tr.exchange(5, np.zeros(4), [np.zeros(4), np.zeros(3), *[np.zeros(4)] * 4])
    finally:
        tr.close()
        th.join(10)
    assert outcome and isinstance(outcome[0], PeerError)
    assert "agent 3: step 5: FloatingPointError: boom" in str(outcome[0])
    assert any("joined run faulty-1" in line for line in lines)


_ORCHESTRATOR = textwrap.dedent(
    """
    import faulthandler, signal, sys
    faulthandler.register(signal.SIGUSR1, all_threads=True)  # the test asks for stacks on a hang
    # Ctrl-C as at a terminal, even when started from a background job (where a shell hands
    # its children SIGINT ignored, and Python then keeps it ignored)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    import numpy as np
    from bipform.orchestrator.spec import load_scenario
    from bipform.agents.control.design import design
    from bipform.agents.control.laws import agent_configs
    from bipform.orchestrator.transport import RunSetup
    from bipform.orchestrator.transports.zenoh import ZenohTransport
    s = load_scenario(sys.argv[1]); d = design(s)
    r = np.array(s.leader.r0); x = [np.array(f.x0) for f in s.followers]
    tr = ZenohTransport(agents_per_process=3)
    try:
        tr.start(RunSetup("crash-1", agent_configs(s, d), timeout=10))
        k = 0
        while True:
            tr.exchange(k, r, x)
            if k == 0:
                print(" ".join(str(p.pid) for p in tr.processes), flush=True)
            k += 1
    except KeyboardInterrupt:
        print("interrupted", flush=True)
    finally:
        tr.close()
    """
)


def _gone(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    try:  # a zombie whose parent died is reaped by init: treat it as gone
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split()[2] == "Z"
    except FileNotFoundError:
        return True


@pytest.mark.zenoh
@pytest.mark.parametrize("how", ["SIGINT", "SIGKILL"])
def test_no_orphans_when_the_orchestrator_is_interrupted_or_killed(how):
    """SIGINT: KeyboardInterrupt -> close() stops the agents. SIGKILL: no close() at all;
    the agents see the orchestrator's liveliness token go and exit on their own."""
    orch = subprocess.Popen(
        [sys.executable, "-c", _ORCHESTRATOR, str(SPECS / "paper_example.toml")],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,  # signal it alone
    )
    pids: list[int] = []
    try:
        line = orch.stdout.readline()
        pids = [int(p) for p in line.split()]
        assert len(pids) == 2, line
        orch.send_signal(getattr(signal, how))
        try:
            rest, _ = orch.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            orch.send_signal(signal.SIGUSR1)  # every thread's stack, for the failure message
            time.sleep(1.0)
            orch.kill()
            out, err = orch.communicate()
            raise AssertionError(f"orchestrator did not end 30 s after {how}:\n{err}") from None
        if how == "SIGINT":
            assert "interrupted" in rest and orch.returncode == 0
        wait_until(lambda: all(_gone(p) for p in pids), 15, "the agents to exit")
    finally:
        if orch.poll() is None:
            orch.kill()
            orch.wait()
        for pid in pids:
            if not _gone(pid):
                os.kill(pid, signal.SIGKILL)


@pytest.mark.zenoh
@pytest.mark.parametrize("sig, code", [(signal.SIGTERM, 143), (signal.SIGINT, 130)])
def test_agent_stops_promptly_on_signal(sig, code):
    endpoint = f"tcp/127.0.0.1:{free_port()}"  # nobody there: the agent waits to join
    proc = subprocess.Popen(
        [*PEER_MAIN, "--run", "sig-1", "--agent", "1", "--connect", endpoint],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=agent_env(SECRET, "sig-1"),
    )
    try:
        # a bounded poll until the session is up (the peer listens on a loopback port)
        wait_until(lambda: _listening(proc.pid), 15, "the agent's session")
        t0 = time.monotonic()
        proc.send_signal(sig)
        out, _ = proc.communicate(timeout=30)
        assert time.monotonic() - t0 < 30  # bounded: it stops, it does not wait to join
    finally:
        reap([proc])
    assert proc.returncode == code, out
    assert "stopped by signal" in out


def _listening(pid: int) -> bool:
    """True once process ``pid`` owns a listening TCP socket."""
    try:
        inodes = {
            os.readlink(f"/proc/{pid}/fd/{fd}")[8:-1]
            for fd in os.listdir(f"/proc/{pid}/fd")
            if os.readlink(f"/proc/{pid}/fd/{fd}").startswith("socket:")
        }
    except (FileNotFoundError, ProcessLookupError, PermissionError):
        return False
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            rows = Path(table).read_text().splitlines()[1:]
        except FileNotFoundError:
            continue
        for row in rows:
            cols = row.split()
            if cols[3] == "0A" and cols[9] in inodes:
                return True
    return False


# -- the master with the Zenoh transport ------------------------------------------------------
class NumpyPlant:
    """A follower (or the leader) as a lock-step plant without an FMU."""

    def __init__(self, name, A, B, C, D, x0):
        self.name = name
        self.A, self.B, self.C, self.D = (np.asarray(M, dtype=float) for M in (A, B, C, D))
        self.x = np.array(x0, dtype=float)
        self.u = np.zeros(self.B.shape[1])
        self.has_feedthrough = bool(np.any(self.D != 0))

    def setup(self):
        pass

    def set_inputs(self, u):
        self.u = np.asarray(u, dtype=float)

    def get(self):
        return self.C @ self.x + self.D @ self.u, self.x.copy()

    def get_outputs(self):
        return self.C @ self.x + self.D @ self.u

    def do_step(self, k):
        self.x = self.A @ self.x + self.B @ self.u

    def terminate(self):
        pass


class Recorder:
    def __init__(self):
        self.records = []
        self.result = None

    def start(self, info):
        pass

    def step_complete(self, k, rec):
        self.records.append(rec)

    def finish(self, result):
        self.result = result


@pytest.mark.zenoh
def test_master_run_with_zenoh_equals_local():
    from bipform.orchestrator.master import Participants, run

    scenario, dsg = load("paper_example_output.toml")

    def participants():
        ld = scenario.leader
        leader = NumpyPlant("leader", ld.S, np.zeros((ld.h, 0)), ld.C, np.zeros((ld.p, 0)), ld.r0)
        fol = [NumpyPlant(f.name, f.A, f.B, f.C, f.D, f.x0) for f in scenario.followers]
        return Participants(leader=leader, followers=fol, fmus=())

    results = []
    for transport in (LocalTransport(), ZenohTransport(agents_per_process=3)):
        rec = Recorder()
        res = run(
            scenario,
            steps=50,
            transport=transport,
            participants=participants(),
            observers=[rec],
            design=dsg,
        )
        assert res.status == "ok", res.error
        results.append((rec, res))
    (a, _), (b, zres) = results
    for ra, rb in zip(a.records, b.records, strict=True):
        for name in ("u", "eta", "xhat", "y", "x"):
            for va, vb in zip(getattr(ra, name), getattr(rb, name), strict=True):
                assert va.tobytes() == vb.tobytes(), (name, ra.k)
    assert zres.stats["transport"] == "zenoh" and zres.stats["rejected"] == {}


# -- the command line of one agent (no zenoh needed) ------------------------------------------
def _agent(args, env=None):
    return subprocess.run(
        [*PEER_MAIN, *args],
        capture_output=True,
        text=True,
        timeout=60,
        env=env if env is not None else agent_env(),
    )


def test_agent_usage_errors_exit_2(tmp_path):
    r = _agent(["--run", "r1", "--agent", "1", "--connect", "tcp/127.0.0.1:1"])
    assert r.returncode == 2 and "no key" in r.stderr
    r = _agent(["--run", "bad/run", "--agent", "1", "-e", "tcp/127.0.0.1:1"], agent_env(SECRET))
    assert r.returncode == 2 and "run id" in r.stderr
    r = _agent(["--run", "r1", "--agent", "0", "-e", "tcp/127.0.0.1:1"], agent_env(SECRET))
    assert r.returncode == 2 and "--agent" in r.stderr
    r = _agent(["--run", "r1", "--agent", "1"], agent_env(SECRET))
    assert r.returncode == 2 and "--connect" in r.stderr
    r = _agent(["--run", "r1"])
    assert r.returncode == 2  # argparse: --agent is required
    bad_key = tmp_path / "k"
    bad_key.write_text("xyz")
    bad_key.chmod(0o600)  # (a key file others may read is refused before it is parsed)
    r = _agent(["--run", "r1", "--agent", "1", "-e", "tcp/127.0.0.1:1", "--key-file", str(bad_key)])
    assert r.returncode == 2 and "--key-file" in r.stderr
    bad_key.write_text(SECRET.hex())  # a version-1 key file: refused by name
    r = _agent(["--run", "r1", "--agent", "1", "-e", "tcp/127.0.0.1:1", "--key-file", str(bad_key)])
    assert r.returncode == 2 and "version 1" in r.stderr
    r = _agent(["--run", "r1", "--agent", "2", "-e", "tcp/127.0.0.1:1"], agent_env(SECRET))
    assert r.returncode == 2 and "cannot host agents 2" in r.stderr
    r = _agent(
        [
            "--run",
            "r1",
            "--agent",
            "1",
            "-e",
            "tcp/127.0.0.1:1",
            "--key-file",
            str(tmp_path / "missing"),
        ]
    )
    assert r.returncode == 1 and r.stderr.startswith("error: --key-file")


def test_parse_agent_ids():
    from bipform.agents.peer.main import parse_agent_ids

    assert parse_agent_ids("3") == [3]
    assert parse_agent_ids("1,2,5-8") == [1, 2, 5, 6, 7, 8]
    for bad in ("", "0", "1,1", "a", "3-1", "-2"):
        with pytest.raises(ValueError):
            parse_agent_ids(bad)


def test_default_listen_follows_connect():
    from bipform.agents.peer.session import default_listen, make_zenoh_config

    assert default_listen(["tcp/127.0.0.1:7447"]) == ["tcp/127.0.0.1:0"]
    assert default_listen(["tcp/10.0.0.5:7447"]) == ["tcp/0.0.0.0:0"]
    conf = make_zenoh_config(connect=["tcp/127.0.0.1:7447"], listen=["tcp/127.0.0.1:0"])
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(conf.get_json("mode")) == "peer"


# -- direct mode under flooding: a stall would show as a timeout ---------------------------------
@pytest.mark.slow
def test_two_packed_processes_of_48_agents_flooding_each_other_do_not_stall():
    """Direct mode (agents/peer/runtime.py) runs the control law and BLOCK puts inside Zenoh's
    receive callback under the process lock. Two processes of 48 agents each, densely
    linked across them (every ETA of one process is wanted by the other), put and receive
    at once: if a blocking put in one callback could wait on the other process's callback
    (itself blocked in a put), the step would never complete and the 60 s step timeout
    would fire. The run completes, in direct mode from the first steps in both processes,
    bit-identical to the in-process reference."""
    from bipform.agents.control.generate import generate_scenario

    scenario = generate_scenario(96, seed=11, extra_links=4)
    dsg = design(scenario)
    steps = 40
    ref = reference(scenario, dsg, steps)
    tr = ZenohTransport(agents="spawn", agents_per_process=48, timeout=60, join_timeout=240)
    try:
        tr.start(RunSetup("flood96", agent_configs(scenario, dsg), timeout=60))
        assert len(tr.processes) == 2
        got = closed_loop(scenario, dsg, tr, steps)
        stats = tr.stats()
    finally:
        tr.close()
    assert_identical(ref, got)
    assert stats["rejected"] == {}
    # both processes ran the step path in the callbacks (direct mode) almost from the start
    assert len(stats["direct_from"]) == 2 and max(stats["direct_from"].values()) <= 2, stats[
        "direct_from"
    ]
    cross = sum(
        1 for ln in scenario.links if ln.src >= 1 and (ln.src - 1) // 48 != (ln.dst - 1) // 48
    )
    assert cross >= 48  # the two processes really flood each other


@pytest.mark.zenoh
def test_worker_step_path_is_the_same_run():
    """``agent_step_path="worker"`` (bipform agent --step-path worker) keeps every message on
    the worker thread: the same bytes, no direct mode."""
    scenario, dsg = load("paper_example.toml")
    ref = reference(scenario, dsg, 30)
    tr = ZenohTransport(agents="spawn", agents_per_process=3, agent_step_path="worker")
    try:
        tr.start(RunSetup("worker-path", agent_configs(scenario, dsg), timeout=10))
        got = closed_loop(scenario, dsg, tr, 30)
        stats = tr.stats()
    finally:
        tr.close()
    assert_identical(ref, got)
    assert stats["direct_from"] == {}
    with pytest.raises(ValueError, match="agent_step_path"):
        ZenohTransport(agent_step_path="callback")


def test_a_failed_packed_process_is_named_by_its_first_and_last_agent():
    """The error of an agent process that exited names its agents one by one up to 8; a
    process of 100 names the first, the last and the count (and still the status and the
    process's last output)."""
    from types import SimpleNamespace

    from bipform.orchestrator.transports.zenoh.children import Child, Launcher

    def error_of(ids: tuple[int, ...]) -> str:
        proc = subprocess.Popen(
            [sys.executable, "-c", "print('last words'); raise SystemExit(3)"],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
        )
        proc.wait(timeout=60)
        child = Child(ids, proc)
        with pytest.raises(PeerError) as err:
            Launcher.check(SimpleNamespace(children=[child]), "while joining", lambda i: f"a{i}")
        return str(err.value)

    small = error_of((4, 5))
    assert small.startswith("agent process of agent 4 (a4), 5 (a5) (pid ")
    big = error_of(tuple(range(1, 101)))
    assert "agent 1 (a1) ... 100 (a100), 100 agents (pid " in big and "a50" not in big
    for text in (small, big):
        assert "exited with status 3 while joining: last words" in text
