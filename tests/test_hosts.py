"""bipform across hosts: network namespaces as hosts, Zenoh routers, mTLS + ACL, remote plants.

The network-namespace tests (marker ``netns``; root and ``ip netns`` needed, skipped with the
reason otherwise) put the orchestrator in namespace A, the agents on hosts B and C, the FMU of
one follower on a plant host in D and, where used, a ``bipform router`` in R. Every process is
the real command line; the commands for B, C and D are the ones ``bipform run`` prints. Each
run's MCAP log must equal the single-host log of the same scenario signal for signal, bit for
bit (run ids and timestamps differ, the numbers and steps must not).

The loopback tests (127.0.0.1 only) cover remote plants with direct feedthrough, the FMU's
own error message coming back with host / participant / step, a plant host with another FMU,
user-password + ACL on a router, config layering, the shipped ACL file, the scenario's
``[[hosts]]`` section and the new command lines.
"""

from __future__ import annotations

import json
import shlex
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import pytest

zenoh = pytest.importorskip("zenoh")

from bipform.orchestrator.log.mcaplog import read_log  # noqa: E402

from bipform.errors import ParticipantError  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))
from netns import BIPFORM, Lab, Orchestrated, make_certs, netns_unavailable  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
SPECS = ROOT / "specs"
ZCONF = SPECS / "zenoh"
STEPS = 150
PLACEMENT = """
[[hosts]]
name = "B"
agents = [1, 2, 3]

[[hosts]]
name = "C"
agents = [4, 5, 6]

[[hosts]]
name = "D"
plants = ["vehicle6"]
"""


# -- helpers ----------------------------------------------------------------------------------
def assert_same_signals(ref_path: Path, got_path: Path, steps: int | None = None) -> int:
    """Every channel of the two logs: same steps, same log times, same float64 bits.
    ``steps``: compare only steps 0..steps-1. Returns the number of channels compared."""
    ref, got = read_log(ref_path), read_log(got_path)
    assert sorted(ref.channels) == sorted(got.channels)
    for topic, a in ref.channels.items():
        b = got.channels[topic]
        ka = a.steps < steps if steps is not None else slice(None)
        kb = b.steps < steps if steps is not None else slice(None)
        assert a.steps[ka].tobytes() == b.steps[kb].tobytes(), f"{topic}: steps differ"
        assert a.log_times[ka].tobytes() == b.log_times[kb].tobytes(), f"{topic}: log times"
        va, vb = a.values[ka], b.values[kb]
        assert va.shape == vb.shape and va.tobytes() == vb.tobytes(), f"{topic}: values differ"
    return len(ref.channels)


def result_stats(path: Path) -> dict:
    res = read_log(path).result or {}
    stats = res.get("stats")
    return json.loads(stats) if isinstance(stats, str) else (stats or {})


def bipform(*args: str, timeout: float = 120, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([*BIPFORM, *args], capture_output=True, text=True, timeout=timeout, **kw)


# -- network namespaces -----------------------------------------------------------------------
@pytest.fixture(scope="module")
def lab():
    why = netns_unavailable()
    if why:
        pytest.skip(f"network-namespace tests: {why}")
    with Lab(["A", "B", "C", "D", "R"]) as lab:
        yield lab


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    """The scenario with its [[hosts]], its FMUs, and its single-host reference log."""
    d = tmp_path_factory.mktemp("hosts")
    spec = d / "paper_hosts.toml"
    spec.write_text((SPECS / "paper_example.toml").read_text() + PLACEMENT)
    fmus = d / "fmus"
    ref = d / "single_host.mcap"
    t0 = time.monotonic()
    r = bipform(
        "run", str(spec), "--one-host", "--out", str(ref), "--fmu-dir", str(fmus),
        "--steps", str(STEPS), "--agents-per-process", "3", "--no-progress",
    )  # fmt: skip
    assert r.returncode == 0, r.stdout + r.stderr
    rate = next(float(x.split()[1].replace(",", "")) for x in r.stdout.splitlines() if "rate" in x)
    print(f"single host: {rate:.0f} steps/s ({time.monotonic() - t0:.1f} s wall)")
    return {"dir": d, "spec": spec, "fmus": fmus, "ref": ref, "rate": rate}


def _run_args(work, out: Path, *extra: str, steps: int = STEPS) -> list[str]:
    return [
        str(work["spec"]), "--out", str(out), "--fmu-dir", str(work["fmus"]),
        "--steps", str(steps), "--no-progress", "--timeout", "10", *extra,
    ]  # fmt: skip


HOSTS = {"B": "B", "C": "C", "D": "D"}


def _check_commands(o: Orchestrated, *, mode: str | None = None) -> None:
    hosts = sorted({h for h, _ in o.commands})
    assert hosts == ["B", "C", "D"], o.commands
    for host, line in o.commands:
        assert f"--host-name {host}" in line and "--key-file" in line, line
        if mode:
            assert f"--mode {mode}" in line, line
    plant = [line for h, line in o.commands if h == "D"]
    assert len(plant) == 1 and "bipform plant-host" in plant[0]
    assert "--participant vehicle6 --fmu" in plant[0]


@pytest.mark.netns
@pytest.mark.zenoh
@pytest.mark.slow
def test_direct_peer_links_across_namespaces_equal_single_host(lab, work):
    out = work["dir"] / "direct.mcap"
    ep = f"tcp/{lab.addr('A')}:7447"
    o = Orchestrated(
        lab, "A", _run_args(work, out, "-l", ep, "--agents-per-process", "3"), HOSTS,
        logdir=work["dir"] / "logs-direct",
    ).start()  # fmt: skip
    code = o.wait(120)
    assert code == 0, o.report()
    assert o.child_codes() == [0, 0, 0], o.report()
    _check_commands(o)
    assert all(f"--connect {ep}" in line for _, line in o.commands)
    n = assert_same_signals(work["ref"], out)
    assert n >= 30
    stats = result_stats(out)
    assert stats["rejected"] == {}
    assert stats["plants"]["vehicle6"]["host"] == "D"
    rate = o.rate()
    print(f"across namespaces, direct peers: {rate:.0f} steps/s (single host {work['rate']:.0f})")


@pytest.mark.netns
@pytest.mark.zenoh
@pytest.mark.slow
def test_through_bipform_router_equal_single_host(lab, work):
    ep = f"tcp/{lab.addr('R')}:7447"
    router = lab.popen(
        "R", [*BIPFORM, "router", "-l", ep], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
        text=True,
    )  # fmt: skip
    ready = router.stdout.readline()
    assert ready.startswith("bipform router: ready") and ep in ready, ready
    out = work["dir"] / "router.mcap"
    o = Orchestrated(
        lab, "A", _run_args(work, out, "--mode", "client", "-e", ep, "--agents-per-process", "3"),
        HOSTS, logdir=work["dir"] / "logs-router",
    ).start()  # fmt: skip
    code = o.wait(120)
    assert code == 0, o.report()
    assert o.child_codes() == [0, 0, 0], o.report()
    _check_commands(o, mode="client")
    assert all(f"--connect {ep}" in line for _, line in o.commands)
    assert_same_signals(work["ref"], out)
    assert result_stats(out)["rejected"] == {}
    print(f"across namespaces, via bipform router: {o.rate():.0f} steps/s")
    router.terminate()
    assert router.wait(10) == 0


ROGUE = textwrap.dedent(
    """
    import json, sys, time
    from pathlib import Path
    import numpy as np
    import zenoh
    from bipform.agents.peer.session import make_zenoh_config
    from bipform.agents.peer.keyring import ProcessKey, join_key
    from bipform.agents.peer.wire import Kind, Signer

    mode, endpoint, config, run, key_file, stop, report = sys.argv[1:8]
    out = {"opened": False, "received": 0, "sent": 0, "error": None}
    try:
        conf = make_zenoh_config(mode=mode, connect=[endpoint], config_file=[config])
        s = zenoh.open(conf)
        out["opened"] = True
        sub = s.declare_subscriber(f"bipform/{run}/control", lambda sample: out.__setitem__(
            "received", out["received"] + 1))
        key = ProcessKey.from_text(Path(key_file).read_text())
        # v2 frames MACed with the one key this process holds (its join key): the ACL must
        # stop them before any verifier sees them
        class OneKey:  # whatever the channel: the join key it holds
            def key(self, channel, k=join_key(key.secret, run)):
                return k

            def receivers(self, kind, sender, subject):
                return (0,)

        signer = Signer(OneKey(), run)
        deadline = time.monotonic() + 90
        k = 0
        while not Path(stop).exists() and time.monotonic() < deadline:
            k += 1
            # on keys that are not this subject's: the ACL must stop them
            for key_, kind, snd, sub, n, to in (
                (f"bipform/{run}/agent/2/u", Kind.U, 2, 2, 6, [0]),
                (f"bipform/{run}/agent/2/eta", Kind.ETA, 2, 2, 4, [3]),
                (f"bipform/{run}/plant/3/meas", Kind.MEAS, 0, 3, 4, [3]),
                (f"bipform/{run}/fmu/6/call", Kind.PLANT_STEP, 0, 6, 1, [2**31 + 6]),
            ):
                frame = signer.encode(kind, snd, sub, 10**6 + k, bytes(8 * n), to=to)
                s.put(key_, frame)
            out["sent"] += 4
            time.sleep(0.02)
        s.close()
    except Exception as exc:
        out["error"] = f"{type(exc).__name__}: {exc}"
    Path(report).write_text(json.dumps(out))
    """
)


@pytest.mark.netns
@pytest.mark.zenoh
@pytest.mark.slow
def test_mutual_tls_and_acl_through_router_equal_single_host(lab, work):
    d = work["dir"] / "mtls"
    ep = f"tls/{lab.addr('R')}:7447"
    names = ["router", "orchestrator", "plant-host", *[f"agent-{i}" for i in range(1, 7)]]
    certs = make_certs(d, names, ips=[lab.addr("R")], role={"router": "router"})
    router = lab.popen(
        "R", [*BIPFORM, "router", "-c", str(ZCONF / "router_mtls.json5"),
              "-c", str(ZCONF / "acl_agents.json5"), "-l", ep],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=certs["router"],
    )  # fmt: skip
    ready = router.stdout.readline()
    assert ready.startswith("bipform router: ready"), ready + router.stdout.read()
    client = str(ZCONF / "client_mtls.json5")
    rogues: list[tuple[str, subprocess.Popen]] = []
    stop = d / "stop"

    def adjust(host, argv):
        if "agent" in argv:
            i = argv[argv.index("--agent") + 1]
            cwd = certs[f"agent-{i}"]
        else:
            cwd = certs["plant-host"]
        if not rogues:  # the run id is known now: start the intruders on host B
            run = argv[argv.index("--run") + 1]
            key = argv[argv.index("--key-file") + 1]
            for name, mode, cwd_r in (("acl", "client", certs["agent-1"]),
                                      ("nocert", "peer", certs["rogue"])):  # fmt: skip
                report = d / f"rogue-{name}.json"
                p = lab.popen(
                    "B", [sys.executable, "-c", ROGUE, mode, ep, client, run, key, str(stop),
                          str(report)], cwd=cwd_r,
                )  # fmt: skip
                rogues.append((name, p))
            # an agent whose certificate the CA never signed cannot join
            rogue_agent = lab.popen(
                "C", [*BIPFORM, "agent", "--run", run, "--agent", "1", "--mode", "client",
                      "-e", ep, "-c", client, "--join-timeout", "5", "--key-file", key],
                cwd=certs["rogue"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
            )  # fmt: skip
            rogues.append(("agent", rogue_agent))
        return argv, cwd

    out = work["dir"] / "mtls.mcap"
    o = Orchestrated(
        lab, "A",
        _run_args(work, out, "--mode", "client", "-e", ep, "-c", client,
                  "--agent-config", client, "--agents-per-process", "1"),
        HOSTS, cwd=certs["orchestrator"], adjust=adjust, logdir=d / "logs",
    ).start()  # fmt: skip
    try:
        code = o.wait(150)
    finally:
        stop.write_text("")
    assert code == 0, o.report()
    assert o.child_codes() == [0] * 7, o.report()
    assert len(o.commands) == 7  # six agents, one plant host
    assert_same_signals(work["ref"], out)
    stats = result_stats(out)
    assert stats["rejected"] == {}, stats["rejected"]  # no forged message got through
    reports = {}
    for name, p in rogues:
        p.wait(60)
        if name != "agent":
            reports[name] = json.loads((d / f"rogue-{name}.json").read_text())
    acl, nocert = reports["acl"], reports["nocert"]
    # the ACL intruder holds a valid certificate: it is connected (hears the orchestrator's
    # CONTROL messages) and sent signed forgeries, none of which reached anyone
    assert acl["opened"] and acl["received"] > 0 and acl["sent"] > 0, acl
    # without a valid certificate nothing flows at all (a rejected peer-mode link does not
    # raise at open())
    assert nocert["received"] == 0, nocert
    print(f"across namespaces, mTLS + ACL via bipform router: {o.rate():.0f} steps/s")
    rogue_agent = rogues[-1][1]
    text = rogue_agent.stdout.read()
    assert rogue_agent.returncode == 1 and "error:" in text, text
    router.terminate()
    assert router.wait(10) == 0


@pytest.mark.netns
@pytest.mark.zenoh
@pytest.mark.slow
def test_cut_link_of_plant_host_ends_run_naming_host_participant_step(lab, work):
    out = work["dir"] / "cut.mcap"
    ep = f"tcp/{lab.addr('A')}:7447"
    args = _run_args(work, out, "-l", ep, "--agents-per-process", "3", steps=20000)
    args[args.index("--timeout") + 1] = "2"
    o = Orchestrated(lab, "A", args, HOSTS, logdir=work["dir"] / "logs-cut").start()
    deadline = time.monotonic() + 90
    steps = 0
    while steps < 40:  # bounded poll of the log being written (flushed about every second)
        assert time.monotonic() < deadline, "the run did not get going: " + o.report()
        assert o.proc.poll() is None, o.report()
        time.sleep(0.2)
        # the log is written to OUT.<pid>-<random>.partial and renamed when the run ends
        part = next(iter(out.parent.glob(out.name + ".*.partial")), None)
        if part is not None:
            try:
                steps = read_log(part).steps_seen
            except Exception:  # a partly written header
                steps = 0
    lab.cut("D")
    t_cut = time.monotonic()
    code = o.wait(60)
    took = o.finished - t_cut
    assert code == 1, o.report()
    err = "\n".join(o.stderr)
    line = next(x for x in o.stderr if x.startswith("error: "))
    assert "plant host D" in line and "vehicle6" in line and "step " in line, err
    assert "within 2 s" in line, line
    # within the step timeout (2 s) plus the orderly shutdown (stats, abort, reaping)
    assert took < 2 + 8, f"the run took {took:.1f} s to end after the cut:\n{err}"
    log = read_log(out)
    assert not log.truncated, log.problems
    res = log.result
    assert res["status"] == "error" and "vehicle6" in res["error"]
    done = int(res["completed"])
    assert done >= 40 and log.complete_steps() == done
    step_named = int(line.split("step ", 1)[1].split(":")[0])
    assert step_named == done  # the step that could not complete
    assert_same_signals(work["ref"], out, steps=min(done, STEPS))
    print(f"cut after {done} steps; the run ended {took:.1f} s later: {line}")


# -- loopback: remote plants ------------------------------------------------------------------
def _launcher(procs: list, logdir: Path, cwd: Path | None = None):
    def launch(line: str) -> None:
        argv = [*BIPFORM, *shlex.split(line)[1:]]
        logdir.mkdir(parents=True, exist_ok=True)
        log = open(logdir / f"{len(procs)}.log", "w+")  # noqa: SIM115
        procs.append((subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, cwd=cwd), log))

    return launch


def _reap(procs, timeout=20.0) -> list[int | None]:
    codes = []
    deadline = time.monotonic() + timeout
    for p, _ in procs:
        try:
            codes.append(p.wait(timeout=max(deadline - time.monotonic(), 0.1)))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()
            codes.append(None)
    return codes


def _text(procs) -> str:
    out = []
    for _, log in procs:
        log.seek(0)
        out.append(log.read())
    return "\n".join(out)


@pytest.mark.zenoh
@pytest.mark.fmu
def test_remote_plants_with_feedthrough_and_the_leader_equal_local(tmp_path):
    from bipform.agents.control.generate import generate_scenario
    from bipform.orchestrator.log.mcaplog import McapLogger
    from bipform.orchestrator.master import run
    from bipform.orchestrator.spec import load_scenario, scenario_to_toml
    from bipform.orchestrator.transport import LocalTransport
    from bipform.orchestrator.transports.zenoh import ZenohTransport

    gen = generate_scenario(4, 3, feedthrough=2, steps=60)
    spec = tmp_path / "gen.toml"
    spec.write_text(scenario_to_toml(gen))
    sc = load_scenario(spec)
    fed = [f.name for f in sc.followers if np.any(f.D != 0)]
    assert fed
    other = next(f.name for f in sc.followers if f.name != fed[0])
    remote = {fed[0]: "H1", "leader": "H1", other: None}
    procs: list = []
    tr = ZenohTransport(
        agents_per_process=4,
        plants=remote,
        on_command=_launcher(procs, tmp_path / "logs"),
        timeout=10,
        join_timeout=30,
    )
    try:
        res = run(
            sc, transport=tr, plant_factory=tr.plant_factory, fmu_dir=tmp_path / "fmus",
            observers=[McapLogger(tmp_path / "remote.mcap")], secret=bytes(range(32)),
        )  # fmt: skip
    finally:
        codes = _reap(procs)
    assert res.status == "ok", f"{res.error}\n{_text(procs)}"
    assert codes == [0, 0], _text(procs)
    assert len(tr.host_commands) == 2  # H1 serves two plants in one process
    local = run(
        sc, transport=LocalTransport(), fmu_dir=tmp_path / "fmus",
        observers=[McapLogger(tmp_path / "local.mcap")],
    )  # fmt: skip
    assert local.status == "ok"
    assert_same_signals(tmp_path / "local.mcap", tmp_path / "remote.mcap")
    plants = res.stats["plants"]
    assert set(plants) == set(remote)
    # feedthrough costs two calls per step, the others one; plus instantiate and one get at
    # k = 0 (the stats are taken before close() ends the plants: one more call each)
    assert plants[fed[0]]["calls"] == 2 * 60 + 2
    assert plants["leader"]["calls"] == plants[other]["calls"] == 60 + 2
    assert all(rp.calls == plants[n]["calls"] + 1 for n, rp in tr.remote_plants.items())


def _one_remote(tmp_path, name="vehicle3", **kw):
    from bipform.agents.control.design import design
    from bipform.agents.control.laws import agent_configs
    from bipform.orchestrator.master import build_plants
    from bipform.orchestrator.spec import load_scenario
    from bipform.orchestrator.transport import RunSetup
    from bipform.orchestrator.transports.zenoh import ZenohTransport

    sc = load_scenario(SPECS / "paper_example.toml")
    procs: list = []
    tr = ZenohTransport(
        plants={name: "lab-host"},
        on_command=kw.pop("on_command", None) or _launcher(procs, tmp_path / "logs"),
        timeout=5,
        **kw,
    )
    parts = build_plants(sc, tmp_path / "fmus", plant_factory=tr.plant_factory)
    setup = RunSetup("remote-err", agent_configs(sc, design(sc)), secret=bytes(range(32)))
    return tr, parts, setup, procs


@pytest.mark.zenoh
@pytest.mark.fmu
def test_fmu_error_on_the_plant_host_names_its_message_host_participant_step(tmp_path):
    tr, parts, setup, procs = _one_remote(tmp_path, join_timeout=30)
    rp = parts.followers[2]
    try:
        tr.prepare(setup)
        rp.setup()
        y, x = rp.get()
        assert x.shape == (4,)
        rp.set_inputs(np.zeros(2))
        with pytest.raises(ParticipantError) as info:
            rp.do_step(5)  # the FMU is at t = 0: its own check refuses t = 5 Ts
    finally:
        tr.close()
        codes = _reap(procs)
    msg = str(info.value)
    assert info.value.participant == "vehicle3" and info.value.step == 5
    assert "plant host lab-host" in msg and "vehicle3" in msg and "step 5" in msg
    assert "currentCommunicationPoint" in msg  # the FMU's own log message
    assert codes == [1]  # the host says an FMU call failed
    assert "doStep failed at step 5" in _text(procs)


@pytest.mark.zenoh
@pytest.mark.fmu
def test_plant_host_with_another_fmu_is_refused_naming_both_hashes(tmp_path):
    procs: list = []
    launch = _launcher(procs, tmp_path / "logs")

    def wrong_file(line: str) -> None:  # serve vehicle2's FMU as vehicle3
        launch(line.replace("vehicle3.fmu", "vehicle2.fmu"))

    tr, parts, setup, _ = _one_remote(tmp_path, join_timeout=4, on_command=wrong_file)
    try:
        tr.prepare(setup)
        with pytest.raises(ParticipantError) as info:
            parts.followers[2].setup()
    finally:
        tr.close()
        codes = _reap(procs)
    assert "refused" in str(info.value) and "SHA-256" in str(info.value)
    assert codes == [1]
    text = _text(procs)
    assert "refused" in text and "same FMU file" in text, text


# -- loopback: router, user-password, ACL, config layering ------------------------------------
@pytest.mark.zenoh
def test_user_password_and_acl_on_a_router_block_a_forged_put(tmp_path, monkeypatch):
    from bipform.agents.peer.session import make_zenoh_config
    from bipform.orchestrator.transports.router import Router
    from bipform.orchestrator.transports.zenoh import free_port

    monkeypatch.chdir(tmp_path)  # the configs' relative credentials.txt
    (tmp_path / "credentials.txt").write_text("orchestrator:o-pw\nagent-1:a1-pw\n")
    ep = f"tcp/127.0.0.1:{free_port()}"

    def client(user, pw):
        f = tmp_path / f"{user}.json5"
        f.write_text(
            (ZCONF / "client_userpwd.json5")
            .read_text()
            .replace('"agent-1"', f'"{user}"')
            .replace('"change-me-too"', f'"{pw}"')
        )
        return zenoh.open(make_zenoh_config(connect=[ep], config_file=f))

    with Router(
        listen=[ep],
        config_file=[ZCONF / "router_userpwd.json5", ZCONF / "acl_agents.json5"],
    ):
        got: list[str] = []
        ev = threading.Event()
        orch = client("orchestrator", "o-pw")

        def on_sample(s):
            got.append(str(s.key_expr))
            ev.set()

        sub = orch.declare_subscriber("bipform/r1/agent/*/u", on_sample)
        a1 = client("agent-1", "a1-pw")
        deadline = time.monotonic() + 10
        while "bipform/r1/agent/1/u" not in got and time.monotonic() < deadline:
            a1.put("bipform/r1/agent/2/u", b"forged")  # another agent's key: denied
            a1.put("bipform/r1/agent/1/u", b"own")  # its own key: allowed
            ev.wait(0.1)
        with pytest.raises(zenoh.ZError):  # a wrong password: the client cannot open
            client("agent-1", "wrong")
        sub.undeclare()
        a1.close()
        orch.close()
    assert "bipform/r1/agent/1/u" in got
    assert "bipform/r1/agent/2/u" not in got


def test_shipped_acl_file_is_acl_agents_for_six_agents():
    from bipform.orchestrator.transports.router import acl_agents

    def plain(v):
        if isinstance(v, dict):
            return {k: plain(x) for k, x in v.items() if x is not None}
        if isinstance(v, list):
            return [plain(x) for x in v]
        return v

    conf = zenoh.Config.from_file(str(ZCONF / "acl_agents.json5"))
    assert plain(json.loads(conf.get_json("access_control"))) == acl_agents(range(1, 7))
    for f in ZCONF.glob("*.json5"):  # every example parses
        zenoh.Config.from_file(str(f))


def test_config_files_are_layered_in_order(tmp_path):
    from bipform.agents.peer.session import make_zenoh_config

    conf = make_zenoh_config(
        config_file=[ZCONF / "router_mtls.json5", ZCONF / "acl_agents.json5"],
        listen=["tls/127.0.0.1:0"],
    )
    assert json.loads(conf.get_json("mode")) == "router"
    assert json.loads(conf.get_json("transport/link/tls/enable_mtls")) is True
    assert json.loads(conf.get_json("access_control/enabled")) is True
    assert json.loads(conf.get_json("listen/endpoints")) == ["tls/127.0.0.1:0"]
    one = make_zenoh_config(config_file=ZCONF / "client_mtls.json5")
    assert json.loads(one.get_json("transport/link/tls/connect_certificate")) == (
        "certs/client.pem"
    )


# -- the scenario's [[hosts]] and the command lines -------------------------------------------
def test_scenario_hosts_placement_and_its_errors():
    from bipform.orchestrator.spec import SpecError, loads_scenario, placement_of

    base = (SPECS / "paper_example.toml").read_text()
    sc = loads_scenario(base + PLACEMENT, "h.toml")
    pl = placement_of(sc)
    assert pl.agent_hosts == {1: "B", 2: "B", 3: "B", 4: "C", 5: "C", 6: "C"}
    assert pl.plant_hosts == {"vehicle6": "D"}
    assert placement_of(loads_scenario(base, "p.toml")).hosts == ()
    bad = {
        'agents = [4, 5, 6]': ("agents = [3]", "hosts[1].agents[0]: agent 3 is placed on 'B'"),
        'plants = ["vehicle6"]': ('plants = ["truck"]', "hosts[2].plants[0]: expected a participant"),
        'name = "C"': ('name = "B"', "hosts[1].name: duplicate host name 'B'"),
    }  # fmt: skip
    for old, (new, message) in bad.items():
        with pytest.raises(SpecError) as info:
            loads_scenario(base + PLACEMENT.replace(old, new), "h.toml")
        assert str(info.value) == f"h.toml: {message}" or message in str(info.value)
    with pytest.raises(SpecError, match=r"h.toml: hosts\[0\].where: unknown field"):
        loads_scenario(base + '\n[[hosts]]\nname = "X"\nwhere = 1\n', "h.toml")


def test_new_command_lines_exit_2_on_usage_and_1_on_errors(tmp_path):
    from bipform.orchestrator.cli import main

    assert main(["plant-host", "--run", "r1", "--participant", "a"]) == 2  # no --fmu
    fmu = tmp_path / "x.fmu"
    fmu.write_bytes(b"")
    assert main(["plant-host", "--run", "r1", "--participant", "a", "--participant", "b",
                 "--fmu", str(fmu), "-e", "tcp/127.0.0.1:1"]) == 2  # fmt: skip
    assert main(["plant-host", "--run", "bad run", "--participant", "a", "--fmu", str(fmu)]) == 2
    assert main(["router", "--bogus"]) == 2
    assert main(["router", "-c", str(tmp_path / "missing.json5")]) == 1
    spec = tmp_path / "h.toml"
    spec.write_text((SPECS / "paper_example.toml").read_text() + PLACEMENT)
    assert main(["run", str(spec), "--transport", "local", "--steps", "2"]) == 2
