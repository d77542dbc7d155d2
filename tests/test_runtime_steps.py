"""The agent process's step path, message by message, without a network.

:class:`~bipform.agents.peer.runtime.PeerProcess` is set up on a recording session (every
put is logged in order, nothing is sent) with the keys its CONFIG replies would hand it, and
fed the orchestrator's signed r(k) and MEAS(k) as its Zenoh callbacks would deliver them:
one message at a time, each followed by the in-process deliveries it released. What it puts,
and in which order, is then checked against the in-process reference (LocalTransport).
The orchestrator's CONTROL beat is checked on an unstarted ZenohTransport.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from bipform.agents.control.design import design
from bipform.agents.control.laws import agent_configs
from bipform.agents.peer.keyring import ProcessKey, RunKeyRing, process_secret
from bipform.agents.peer.keys import RunKeys
from bipform.agents.peer.wire import Kind, Signer, Verifier, peek_kind
from bipform.orchestrator.spec import load_scenario
from bipform.orchestrator.transport import LocalTransport, RunSetup

zenoh = pytest.importorskip("zenoh")

from bipform.agents.peer import runtime  # noqa: E402

SPECS = Path(__file__).resolve().parent.parent / "specs"
SECRET = bytes(range(7, 39))
RUN = "steps-1"


class _Pub:
    def __init__(self, log: list[tuple[str, bytes]], key: str) -> None:
        self.log, self.key = log, key

    def put(self, data: bytes) -> None:
        self.log.append((self.key, bytes(data)))

    def undeclare(self) -> None:
        pass


class _Decl:
    def undeclare(self) -> None:
        pass


class _Liveliness:
    def declare_token(self, key: str) -> _Decl:
        return _Decl()


class _Session:
    """declare_publisher / declare_subscriber / liveliness as PeerProcess._setup uses them."""

    def __init__(self) -> None:
        self.log: list[tuple[str, bytes]] = []

    def declare_publisher(self, key: str, **_: object) -> _Pub:
        return _Pub(self.log, key)

    def declare_subscriber(self, key: str, handler: object, **_: object) -> _Decl:
        return _Decl()

    def liveliness(self) -> _Liveliness:
        return _Liveliness()


class Rig:
    """A PeerProcess hosting ``ids`` of a scenario, and the orchestrator's signing side."""

    def __init__(self, spec: str, ids: list[int]) -> None:
        self.scenario = load_scenario(SPECS / spec)
        self.configs = agent_configs(self.scenario, design(self.scenario))
        out: dict[int, list[int]] = {}
        for c in self.configs:
            for j in c.neighbours:
                out.setdefault(int(j), []).append(c.i)
        ring = RunKeyRing(SECRET, RUN, out=out, control=[c.i for c in self.configs])
        self.signer = Signer(ring, RUN)
        self.keys = RunKeys(RUN)
        process = "agents/" + ",".join(map(str, ids))
        key = ProcessKey(RUN, process, process_secret(SECRET, RUN, process))
        self.proc = runtime.PeerProcess(RUN, ids, key, config=zenoh.Config(), log=lambda m: None)
        for i in ids:
            self.proc.ring.add(ring.agent_keys(i), out={i: ring.out.get(i, ())})
        self.session = _Session()
        self.proc._session = self.session  # type: ignore[assignment]
        self.proc._setup([self.configs[i - 1] for i in ids])
        h = int(self.configs[0].eta0.shape[0])
        self.enc_r = self.signer.float_stream(Kind.ETA, 0, 0, h)
        self.enc_meas = {
            c.i: self.signer.float_stream(Kind.MEAS, 0, c.i, int(c.K1.shape[1]))
            for c in self.configs
        }
        self.slot = {i: n for n, i in enumerate(ids)}

    def deliver(self, tag: int, val: int, data: bytes) -> None:
        """One message as a direct-mode callback handles it (and what it released)."""
        with self.proc._lock:
            self.proc._handle_direct(tag, val, data)
        if self.proc._failure is not None:
            raise self.proc._failure

    def r(self, k: int, r: np.ndarray) -> None:
        self.deliver(runtime._EV_ETA, 0, self.enc_r.encode(k, r))

    def meas(self, i: int, k: int, x: np.ndarray) -> None:
        self.deliver(runtime._EV_MEAS, self.slot[i], self.enc_meas[i].encode(k, x))

    def hello(self) -> None:
        with self.proc._lock:
            self.proc._hello()
            while self.proc._pending:
                self.proc._on_data(*self.proc._pending.popleft())

    def puts(self, start: int = 0) -> list[tuple[str, int, int]]:
        """(key, kind, k) of every put from ``start`` on."""
        out = []
        for key, data in self.session.log[start:]:
            out.append((key, int(peek_kind(data)), int.from_bytes(data[16:24], "little")))
        return out


def _u_values(rig: Rig, data: bytes, i: int, k: int) -> np.ndarray:
    v = Verifier(rig.signer.ring, RUN, me=0)
    c = rig.configs[i - 1]
    n = c.m + int(c.eta0.shape[0]) + (0 if c.xhat0 is None else int(c.xhat0.shape[0]))
    got = v.float_stream(Kind.U, i, i, n).verify(data, k, k)
    assert got is not None, v.last_reason
    return got[1]


def test_all_u_of_a_step_go_out_before_any_eta_of_the_next_and_match_the_reference():
    """MEAS(k) of the six hosted agents come one after the other (as Zenoh's callbacks
    deliver them): every U(k) is put before the first ETA(k+1) of the process (the last U of
    the step waits for no observe), and every U equals the in-process reference's, bit for
    bit, for 5 steps."""
    rig = Rig("paper_example.toml", [1, 2, 3, 4, 5, 6])
    sc = rig.scenario
    loc = LocalTransport()
    loc.start(RunSetup("ref", rig.configs))
    x = [np.array(f.x0, dtype=float) for f in sc.followers]
    r = np.array(sc.leader.r0, dtype=float)
    rig.proc._started = True
    rig.hello()
    try:
        for k in range(5):
            start = len(rig.session.log)
            rig.r(k, r)
            for i in range(1, 7):
                rig.meas(i, k, x[i - 1])
            puts = rig.puts(start)
            kinds = [kind for _, kind, _ in puts]
            u_at = [n for n, kind in enumerate(kinds) if kind == Kind.U]
            eta_at = [n for n, kind in enumerate(kinds) if kind == Kind.ETA]
            assert len(u_at) == 6 and all(kk == k for _, kind, kk in puts if kind == Kind.U)
            assert eta_at and max(u_at) < min(eta_at), puts  # every U(k) before any ETA(k+1)
            assert all(kk == k + 1 for _, kind, kk in puts if kind == Kind.ETA)
            ref = loc.exchange(k, r, x)
            for n in u_at:
                key, data = rig.session.log[start + n]
                i = int(key.split("/")[-2])
                got = _u_values(rig, data, i, k)
                want = np.concatenate([ref[i - 1].u, ref[i - 1].eta])
                assert got.tobytes() == want.tobytes(), f"agent {i} step {k}"
            for n, f in enumerate(sc.followers):
                x[n] = f.A @ x[n] + f.B @ ref[n].u
            r = sc.leader.S @ r
    finally:
        loc.close()
    assert all(h.ctl.k == 5 for h in rig.proc._hosted)


def test_one_hosted_agent_keeps_u_then_eta_per_agent():
    """With one agent per process nothing waits: U(k), then ETA(k+1) at once."""
    rig = Rig("paper_example.toml", [2])
    rig.proc._started = True
    cfg = rig.configs[1]
    # agent 2's in-neighbours are remote here: hand it their eta_j(0) as they would send it
    for j in cfg.neighbours:
        if j == 0:
            rig.r(0, np.array(rig.scenario.leader.r0, dtype=float))
        else:
            enc = rig.signer.float_stream(Kind.ETA, j, j, int(cfg.eta0.shape[0]))
            rig.deliver(runtime._EV_ETA, j, enc.encode(0, rig.configs[j - 1].eta0))
    start = len(rig.session.log)
    rig.meas(2, 0, np.array(rig.scenario.followers[1].x0, dtype=float))
    assert [(kind, k) for _, kind, k in rig.puts(start)] == [(Kind.U, 0), (Kind.ETA, 1)]


def test_beat_only_from_agents_that_put_no_u_since_the_last_beat():
    """BEAT is signed liveness for an agent that is not stepping: an idle run beats for every
    hosted agent at every beat; an agent that put a U since the last beat sends none; once it
    stops stepping it beats again at the next beat."""
    rig = Rig("paper_example.toml", [1, 2, 3, 4, 5, 6])
    rig.proc._started = True
    rig.hello()

    def beats() -> list[int]:
        start = len(rig.session.log)
        rig.proc._beat()
        got = rig.puts(start)
        assert all(kind == Kind.BEAT for _, kind, _ in got)
        return sorted(int(key.split("/")[-2]) for key, _, _ in got)

    assert beats() == [1, 2, 3, 4, 5, 6]  # idle: every agent beats
    assert beats() == [1, 2, 3, 4, 5, 6]
    sc = rig.scenario
    rig.r(0, np.array(sc.leader.r0, dtype=float))
    for i in (1, 2, 3):  # their U(0) go out (their observes wait for U(0) of 4, 5, 6)
        rig.meas(i, 0, np.array(sc.followers[i - 1].x0, dtype=float))
    assert beats() == [4, 5, 6]
    for i in (4, 5, 6):
        rig.meas(i, 0, np.array(sc.followers[i - 1].x0, dtype=float))
    assert beats() == [1, 2, 3]  # 1-3 put nothing since; 4-6 put U(0)
    assert beats() == [1, 2, 3, 4, 5, 6]  # the run stopped stepping: all beat again


def test_orchestrator_skips_its_control_beat_only_after_meas():
    """The CONTROL beat goes out unless MEAS went out since the last one; with remote plants
    (their hosts hear no MEAS) it always goes out."""
    from bipform.orchestrator.transports.zenoh import ZenohTransport

    tr = ZenohTransport()
    sent: list[str] = []
    tr._control = lambda cmd, **extra: sent.append(cmd) or 0  # type: ignore[method-assign]
    tr._beat()
    assert sent == ["beat"]
    tr._measured = True  # exchange() put MEAS
    tr._beat()
    assert sent == ["beat"]
    tr._beat()
    assert sent == ["beat", "beat"]
    tr._plants.remote["plant"] = object()  # type: ignore[assignment]
    tr._measured = True
    tr._beat()
    assert sent == ["beat", "beat", "beat"]


def test_a_packed_process_names_itself_by_its_first_and_last_agent():
    """Every log line and error of an agent process carries its name: a process of 100
    agents is named by its first and last agent and the count, not by 100 ids."""

    def name(ids: list[int]) -> str:
        process = "agents/" + ",".join(map(str, ids))
        key = ProcessKey(RUN, process, process_secret(SECRET, RUN, process))
        return runtime.PeerProcess(RUN, ids, key, config=zenoh.Config(), log=print).name

    assert name([2, 3, 5]) == "agent 2,3,5"
    assert name(list(range(1, 9))) == "agent 1,2,3,4,5,6,7,8"
    assert name(list(range(11, 111))) == "agent 11..110 (100 agents)"
