"""The controller peer runtime: one process, one Zenoh session, one or more hosted agents.

Each hosted agent keeps its own keys, configuration,
:class:`~bipform.agents.control.laws.AgentController` and
:class:`~bipform.agents.peer.wire.Verifier`; the process shares one session and one worker
thread (the thread calling :meth:`PeerProcess.run`). Until the run starts, Zenoh callbacks
only push ``(tag, slot, bytes)`` onto a queue and every computation and every put happens
in the worker. Once it has started (and unless a link timeout or ``--inject stop=K`` needs the
worker), MEAS and ETA messages are handled in the Zenoh callback that delivers them
("direct" mode: no thread hand-off on the step path; ``step_path="worker"`` /
``bipform agent --step-path worker`` turns it off; the decision, its risk, its stress test
and the figures measured are in README "Direct mode"); the worker then only handles
CONTROL, liveliness, signals and failures.
One lock serialises both, so the state machine below sees one message at a time, in the
order each link delivered them.

Join (per process)
    1. open the session; subscribe to the control key and to the orchestrator's liveliness
       token (with history); wait for the token (bounded by ``join_timeout``).
    2. per hosted agent i: query ``config/agent/<i>`` with a signed JOIN, verify the signed
       CONFIG reply (a protocol-version mismatch raises ProtocolError naming both versions).
    3. declare publishers (``agent/<i>/eta``, ``agent/<i>/u``, congestion control BLOCK),
       subscribe to ``plant/<i>/meas`` and to ``agent/<j>/eta`` of every in-neighbour j that
       is not hosted here (j = 0 is r(k), put by the orchestrator); in-neighbours hosted in
       the same process are delivered in-process (same signed bytes, same verifier), remote
       ones through Zenoh; then declare the liveliness token ``alive/agent/<i>``.
    4. every ``hello_period`` re-publish eta_i(0) (flag REPEAT) until the run starts; an agent
       is READY once it holds eta_j(0) of all its in-neighbours j >= 1 and has heard a
       CONTROL probe (so orchestrator -> agent works); it answers every probe with READY.
    5. CONTROL start (or the first MEAS) ends the join.

Step k (per hosted agent, a state machine fed by the queue or, in direct mode, the callbacks)
    MEAS(k) -> ``u = ctl.control(k, meas)`` -> put U(k) = u | eta_i(k) | xhat_i(k)
    -> once ETA(k) of every in-neighbour is in -> ``ctl.observe(k, states)`` -> put ETA(k+1).
    Early messages are buffered: MEAS up to k+1, ETA up to k+2 (the most a neighbour can be
    ahead in the lock-step); anything else is rejected by the verifier.
    U first: with several hosted agents (and no link timer, no ``stop=K``), observe(k) and
    ETA(k+1) of every hosted agent wait until the process's last U(k) is out, so no U(k)
    waits behind another agent's observe (README "Performance", the critical path).
    Link policies (``AgentConfig.link_policy``, specs/protocol.md 10.1): an in-link j with a
    timeout starts its timer when U(k) is put; when eta_j(k) is not in by then, "abort" puts
    an ERROR naming the link j -> i, its key and k, "hold-last" observes with the last eta_j
    used (counted per link, reported in STATS).

Fault injection (``inject``, :class:`InjectSpec`; off by default and then not on the path)
    an :class:`Injector` thread puts this process's messages late, out of order across keys
    and twice (direct mode stays on: the callbacks only hand their puts to that thread, and a
    delayed ETA to a hosted agent comes back through the worker's queue); ``stop=K`` makes
    the process SIGSTOP itself between U(K) and eta(K+1) (on the worker).

End
    CONTROL stop -> exit 0; CONTROL abort -> exit 1; orchestrator liveliness lost -> exit 1
    ("orchestrator ... left"); SIGINT/SIGTERM (:meth:`PeerProcess.request_stop`) -> exit
    128 + signal. A failing controller puts an ERROR message, then exits 1.
    CONTROL stats -> a STATS message with every hosted agent's verifier counts.
"""

from __future__ import annotations

import os
import queue
import socket
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from typing import Any, NoReturn

import numpy as np
import zenoh

from ...errors import BipformError, PeerError, ProtocolError
from ..control.laws import AgentConfig, AgentController
from .faults import InjectedPublisher, Injector, InjectSpec, self_stop
from .hosted import Hosted, meas_stream
from .join import EV_ALIVE, EV_CTL, EV_SIGNAL, Interrupted, Joiner
from .keyring import JoinKeyRing, PeerKeyRing, ProcessKey, join_key
from .keys import RunKeys
from .sealing import open_keys
from .session import close_session
from .wire import FLAG_REPEAT, VERSION, Kind, Signer, Verifier, check_version

__all__ = ["EXIT_ERROR", "EXIT_OK", "STEP_PATHS", "PeerProcess"]

#: where MEAS / ETA are handled once the run has started (module docstring, "Direct mode")
STEP_PATHS = ("direct", "worker")

EXIT_OK = 0
#: hosted agents listed one by one in the process's name and join line (more: a summary)
_LISTED = 8
EXIT_ERROR = 1

# queue event tags (the join's: agents/peer/join.py)
_EV_MEAS = 1
_EV_ETA = 2
_EV_CTL = EV_CTL
_EV_ALIVE = EV_ALIVE
_EV_SIGNAL = EV_SIGNAL
_EV_FAILED = 8  # direct mode: the callback's controller failed (self._failure holds it)


class PeerProcess:
    """Hosts the controller peers ``agent_ids`` of run ``run_id`` in this process.

    Parameters
    ----------
    run_id : the run to join.
    agent_ids : node ids (>= 1) hosted here, each configured by the orchestrator.
    key : this process's key (:class:`~bipform.agents.peer.keyring.ProcessKey`: its own
        secret, never the run's); the orchestrator hands it the keys of its agents' links,
        sealed, in each CONFIG reply.
    config : the Zenoh config (see :func:`make_zenoh_config`).
    join_timeout : seconds to wait for the orchestrator and the configurations.
    hello_period : seconds between join-time re-publications of eta_i(0) (and READY).
    log : where progress lines go (default: stderr).
    host_name : how this host is named in the JOIN (the orchestrator's messages name it);
        default ``socket.gethostname()``.
    inject : fault injection on this process's outgoing messages (:class:`InjectSpec`, or
        its text form); None (default): off, and nothing of it is on the message path.
    alive_timeout : seconds without a signed message from the orchestrator (its CONTROL
        beats every ``beat_period``, MEAS) after which it counts as gone, whatever the
        liveliness token says (a token proves nothing: anyone can declare one).
    beat_period : seconds between this process's signed BEAT messages once the run started
        (one per hosted agent that put no U since the previous beat).
    step_path : ``"direct"`` (default: MEAS / ETA handled in the Zenoh callback once the run
        has started) or ``"worker"`` (every message through the queue and the worker
        thread); see "Direct mode" in the module docstring.
    """

    def __init__(
        self,
        run_id: str,
        agent_ids: Sequence[int],
        key: ProcessKey,
        *,
        config: zenoh.Config,
        join_timeout: float = 60.0,
        hello_period: float = 0.05,
        log: Callable[[str], None] | None = None,
        host_name: str | None = None,
        inject: InjectSpec | str | None = None,
        alive_timeout: float = 2.0,
        beat_period: float = 0.1,
        step_path: str = "direct",
    ) -> None:
        self.keys = RunKeys(run_id)
        if step_path not in STEP_PATHS:
            raise ValueError(
                f"step_path: expected one of {', '.join(STEP_PATHS)}, got {step_path!r}"
            )
        self.step_path = step_path
        if isinstance(inject, str):
            inject = InjectSpec.parse(inject)
        self.inject = inject
        self.host_name = host_name or socket.gethostname()
        ids = [int(i) for i in agent_ids]
        if not ids or any(i < 1 for i in ids) or len(set(ids)) != len(ids):
            raise ValueError(f"agents: expected distinct ids >= 1, got {list(agent_ids)}")
        self.agent_ids = tuple(ids)
        if not isinstance(key, ProcessKey):
            raise TypeError(f"key: expected a ProcessKey, got {type(key).__name__}")
        if key.run_id != run_id:
            raise BipformError(f"key: key of run {key.run_id!r}, not of run {run_id!r}")
        self.process_key = key
        self.ring = PeerKeyRing()
        self.signer = Signer(self.ring, run_id)
        self._join_ring = JoinKeyRing(join_key(key.secret, run_id))
        self._join_signer = Signer(self._join_ring, run_id)
        self.alive_timeout = float(alive_timeout)
        self.beat_period = float(beat_period)
        self._orch_seen = time.monotonic()  # the last signed message of the orchestrator
        self._beat_k = 0
        self.forged_replies = 0
        self._config = config
        self.join_timeout = float(join_timeout)
        self.hello_period = float(hello_period)
        self._log = log or (lambda msg: print(msg, file=sys.stderr, flush=True))
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self._proc_verifier = Verifier(self.ring, run_id, me=ids[0], role="agent process")
        self._hosted: list[Hosted] = []
        self._eta_subs: dict[int, list[int]] = {}  # node j -> hosted slots with j as in-link
        self._local_ids: frozenset[int] = frozenset(self.agent_ids)
        self._pending: deque[tuple[int, int, bytes]] = deque()
        self._session: zenoh.Session | None = None
        self._keep: list[Any] = []  # subscribers, publishers, tokens: keep them declared
        self._started = False
        self._probed = False
        self.exit_reason = ""
        self._injector: Injector | None = None
        self._stop_at = None if inject is None else inject.stop
        self._stopped: dict[str, Any] = {}
        self._timed = False  # some hosted agent has a link timeout
        # direct mode (module docstring): MEAS / ETA handled in the Zenoh callback
        self._lock = threading.Lock()
        self._direct = False
        self._direct_from: int | None = None  # the step at which direct mode began
        self._closing = False
        self._failure: BaseException | None = None
        self._main_events: deque[tuple[int, int, bytes]] = deque()
        # U first (module docstring, "Step k"): with several hosted agents, every U(k) of the
        # process goes out before any observe(k) / ETA(k+1); step k -> how many U(k) are out
        self._defer = False
        self._u_out: dict[int, int] = {}

    @property
    def name(self) -> str:
        ids = self.agent_ids
        if len(ids) > _LISTED:  # a packed process: every log line would carry every id
            return f"agent {ids[0]}..{ids[-1]} ({len(ids)} agents)"
        return "agent " + ",".join(str(i) for i in ids)

    def request_stop(self, signum: int) -> None:
        """Ask the worker to stop (safe from a signal handler)."""
        self._q.put((_EV_SIGNAL, int(signum), b""))

    # ---------------------------------------------------------------------------------------
    def run(self) -> int:
        """Join, run the steps until the run ends; return the exit status (see module doc)."""
        try:
            self._session = zenoh.open(self._config)
        except Exception as exc:
            raise PeerError(f"{self.name}: cannot open the zenoh session: {exc}") from exc
        try:
            self._join()
            try:
                return self._loop()
            except _ControllerFailed as failed:
                self._linger(5.0)  # let the orchestrator read the ERROR and answer
                raise failed.error from failed.error.__cause__
        except Interrupted as stop:
            self.exit_reason = f"signal {stop.signum}"
            self._log(f"bipform {self.name}: stopped by signal {stop.signum}")
            return 128 + stop.signum
        finally:
            self._shutdown()

    def _shutdown(self) -> None:
        with self._lock:
            self._closing = True  # late callbacks drop their message
            self._direct = False
        if self._injector is not None:
            self._injector.close(1.0)  # what is still delayed goes out first
        for obj in reversed(self._keep):
            try:
                obj.undeclare()
            except Exception:  # already gone with the session
                pass
        self._keep.clear()
        if self._session is not None:
            session, self._session = self._session, None
            close_session(session)

    # -- join --------------------------------------------------------------------------------
    def _join(self) -> None:
        s = self._session
        assert s is not None
        deadline = time.monotonic() + self.join_timeout
        joiner = Joiner(
            s, self.keys, self._q, self._get, name=self.name, join_timeout=self.join_timeout
        )
        self._keep += joiner.watch()
        joiner.await_orchestrator(deadline)
        self._setup([self._fetch_config(joiner, i, deadline) for i in self.agent_ids])
        if len(self._hosted) <= _LISTED:
            links = ", ".join(self._links_text(h.cfg) for h in self._hosted)
        else:  # a packed process: the count, not every agent's links
            n = sum(len(h.cfg.in_links) for h in self._hosted)
            links = f"{n} for {len(self._hosted)} agents"
        self._log(f"bipform {self.name}: joined run {self.keys.run_id} (in-links {links})")

    @staticmethod
    def _links_text(cfg: AgentConfig) -> str:
        return f"{cfg.i}<-[" + " ".join(f"{j}:{w:+g}" for j, w in cfg.in_links) + "]"

    def _fetch_config(self, joiner: Joiner, i: int, deadline: float) -> AgentConfig:
        join = self._join_signer.json(
            Kind.JOIN,
            i,
            i,
            0,
            {
                "agent": i,
                "agents": list(self.agent_ids),
                "process": self.process_key.process,
                "pid": os.getpid(),
                "host": self.host_name,
                "protocol": VERSION,
            },
        )
        # every reply counts (Joiner.query: consolidation off); only the orchestrator's
        # verifies, with this process's join key (specs/protocol.md 9)
        verifier = Verifier(self._join_ring, self.keys.run_id, me=i, role=f"agent {i}")

        def accept(body: bytes) -> tuple[AgentConfig | None, str | None]:
            check_version(body, peer="orchestrator", me=f"agent {i}")
            msg = verifier.verify(body, kinds=Kind.CONFIG, sender=0, subject=i)
            verifier.forget(Kind.CONFIG, 0, i)  # every reply has k = 0
            if msg is None or msg.obj is None:
                return None, f"configuration reply rejected ({verifier.last_reason})"
            if "error" in msg.obj:  # a signed refusal
                raise PeerError(
                    f"agent {i}: orchestrator refused to configure it: {msg.obj['error']}"
                )
            try:
                cfg = AgentConfig.from_json(msg.obj["config"])
                keys, out = open_keys(
                    self.process_key.secret, self.keys.run_id, i, msg.obj["keys"], who=f"agent {i}"
                )
            except (KeyError, TypeError, ValueError) as exc:
                raise ProtocolError(
                    f"agent {i}: unusable configuration from the orchestrator: {exc!r}"
                ) from exc
            self.ring.add(keys, out=out)
            return cfg, None

        def no_answer(forged: list[str]) -> str:
            detail = ""
            if forged:
                detail = (
                    f"; {len(forged)} forged or unauthenticated replies rejected "
                    f"(someone else answers the configuration query, or this process's "
                    f"key is not the orchestrator's: is the key file this run's? "
                    f"last: {forged[-1]})"
                )
            return (
                f"agent {i}: no authentic configuration from {self.keys.config(i)} within "
                f"{self.join_timeout:g} s{detail}"
            )

        def on_forged(forged: list[str]) -> None:
            self._log(
                f"bipform agent {i}: {len(forged)} forged configuration replies rejected "
                f"so far ({forged[-1]})"
            )

        try:
            cfg = joiner.query(
                self.keys.config(i),
                join,
                deadline,
                accept,
                no_answer=no_answer,
                on_forged=on_forged,
            )
        finally:
            self.forged_replies = joiner.forged_replies
        if cfg.i != i:
            raise ProtocolError(f"agent {i}: orchestrator sent the configuration of agent {cfg.i}")
        self._orch_seen = time.monotonic()
        return cfg

    def _setup(self, configs: list[AgentConfig]) -> None:
        s = self._session
        assert s is not None
        block = zenoh.CongestionControl.BLOCK
        if self.inject is not None and self.inject.shapes_traffic:
            self._injector = Injector(self.inject, self.name)
        for slot, cfg in enumerate(configs):
            h = int(cfg.eta0.shape[0])
            n_x = 0 if cfg.xhat0 is None else int(cfg.xhat0.shape[0])
            v = Verifier(self.ring, self.keys.run_id, me=cfg.i, role=f"agent {cfg.i}")
            hosted = Hosted(
                cfg=cfg,
                ctl=AgentController(cfg),
                verifier=v,
                pub_eta=s.declare_publisher(
                    self.keys.eta(cfg.i),
                    congestion_control=block,
                    allowed_destination=zenoh.Locality.REMOTE,
                ),
                pub_u=s.declare_publisher(self.keys.u(cfg.i), congestion_control=block),
                neighbours=cfg.neighbours,
                join_need=frozenset(j for j in cfg.neighbours if j != 0),
                eta_in={j: v.float_stream(Kind.ETA, j, j, h) for j in cfg.neighbours},
                meas_in=meas_stream(v, cfg),
                u_out=self.signer.float_stream(Kind.U, cfg.i, cfg.i, cfg.m + h + n_x),
                eta_out=self.signer.float_stream(Kind.ETA, cfg.i, cfg.i, h),
                timeouts={j: (p, t) for j, p, t in cfg.link_policy if j in cfg.neighbours},
            )
            self._timed = self._timed or bool(hosted.timeouts)
            self._keep += [hosted.pub_eta, hosted.pub_u]
            if self._injector is not None:
                hosted.pub_u = InjectedPublisher(hosted.pub_u, self.keys.u(cfg.i), self._injector)
            self._hosted.append(hosted)
            for j in cfg.neighbours:
                self._eta_subs.setdefault(j, []).append(slot)
        for slot, hosted in enumerate(self._hosted):
            self._keep.append(
                s.declare_subscriber(
                    self.keys.meas(hosted.i),
                    self._data_callback(_EV_MEAS, slot),
                    allowed_origin=zenoh.Locality.REMOTE,
                )
            )
        for j in sorted(set(self._eta_subs) - self._local_ids):
            self._keep.append(
                s.declare_subscriber(
                    self.keys.eta(j),
                    self._data_callback(_EV_ETA, j),
                    allowed_origin=zenoh.Locality.REMOTE,
                )
            )
        for hosted in self._hosted:
            self._keep.append(s.liveliness().declare_token(self.keys.alive_agent(hosted.i)))
        # link timers and stop=K keep the per-agent order (their timing is what they test)
        self._defer = len(self._hosted) > 1 and not self._timed and self._stop_at is None

    def _data_callback(self, tag: int, slot: int) -> zenoh.handlers.Callback:
        """MEAS / ETA delivery: onto the queue, or (direct mode) handled right here."""
        put = self._q.put
        lock = self._lock

        def on_sample(sample: zenoh.Sample) -> None:
            data = sample.payload.to_bytes()
            with lock:
                if self._direct:
                    self._handle_direct(tag, slot, data)
                elif not self._closing:
                    put((tag, slot, data))

        return zenoh.handlers.Callback(on_sample, indirect=False)

    def _handle_direct(self, tag: int, slot: int, data: bytes) -> None:
        """One MEAS / ETA in the callback (lock held), then what it released in-process."""
        try:
            self._on_data(tag, slot, data)
            pending = self._pending
            while pending:
                self._on_data(*pending.popleft())
        except BaseException as exc:  # noqa: BLE001 - the worker re-raises it
            self._direct = False
            self._pending.clear()
            self._failure = exc
            self._q.put((_EV_FAILED, 0, b""))

    def _may_go_direct(self) -> bool:
        return (
            self._started
            and self.step_path == "direct"
            and not self._direct
            and self._stop_at is None
            and not self._timed
            and self._failure is None
        )

    def _go_direct(self) -> None:
        """Switch to direct mode (lock held): what is queued is handled first, in order; the
        worker's own events (CONTROL, liveliness, signals) wait in ``_main_events``."""
        while True:
            try:
                ev = self._q.get_nowait()
            except queue.Empty:
                break
            if ev[0] in (_EV_ETA, _EV_MEAS):
                self._on_data(*ev)
            else:
                self._main_events.append(ev)
            while self._pending:
                self._on_data(*self._pending.popleft())
        self._direct = True
        self._direct_from = min(h.ctl.k for h in self._hosted)

    # -- main loop ---------------------------------------------------------------------------
    def _get(self, deadline: float | None) -> tuple[int, int, bytes] | None:
        if self._main_events:
            return self._main_events.popleft()
        if self._pending:
            return self._pending.popleft()
        try:
            if deadline is None:
                return self._q.get()
            return self._q.get(timeout=max(deadline - time.monotonic(), 0.0))
        except queue.Empty:
            return None

    def _hello(self) -> None:
        for h in self._hosted:
            if h.ctl.k == 0:
                self._publish_eta(h, 0, h.ctl.eta, flags=FLAG_REPEAT)

    def _loop(self) -> int:
        next_hello = next_beat = time.monotonic()
        while True:
            now = time.monotonic()
            if not self._started:
                if now >= next_hello:
                    self._hello()
                    # every hosted agent re-publishes eta_i(0): with many hosted agents the
                    # period grows (1 ms per agent), so the join traffic stays bounded
                    next_hello = now + max(self.hello_period, len(self._hosted) / 1000)
                due = next_hello
            else:
                if now >= next_beat:
                    self._beat()
                    next_beat = now + self.beat_period
                due = next_beat
                if self._timed:
                    link = self._link_deadline()
                    if link is not None and link < due:
                        due = link
            silent = self._orch_seen + self.alive_timeout
            # silence counts once what is queued is handled (a CONTROL beat may wait in a
            # backlog: many hosted agents joining), bounded so that a flood cannot hide it
            if now >= silent and (self._idle() or now >= silent + 4 * self.alive_timeout):
                return self._orchestrator_silent(now)
            ev = self._get(min(due, silent))
            if ev is None:
                if self._started and self._timed:
                    self._check_links()
                continue
            tag, val, data = ev
            with self._lock:
                status = self._on_event(tag, val, data)
                if status is None and self._may_go_direct():
                    self._go_direct()
            if status is not None:
                return status

    def _idle(self) -> bool:
        """Nothing queued for the worker (no backlog hides a message of the orchestrator)."""
        return not self._main_events and not self._pending and self._q.empty()

    def _beat(self) -> None:
        """Signed liveness (specs/protocol.md 12.1): one BEAT per hosted agent that put no U
        since the last beat (a U is signed liveness too), so a silent agent still beats within
        two beat periods and an agent that steps sends none."""
        self._beat_k += 1
        with self._lock:  # the step path moves ctl.k and u_sent (direct mode: in callbacks)
            due = []
            for h in self._hosted:
                mark = h.ctl.k + h.u_sent  # how many U this agent put
                if mark == h.beat_mark:
                    due.append(h)
                h.beat_mark = mark
        for h in due:
            h.pub_u.put(self.signer.json(Kind.BEAT, h.i, h.i, self._beat_k, {}))

    def _orchestrator_silent(self, now: float) -> int:
        if self._idle():
            why = (
                f"its liveliness token {self.keys.alive_orchestrator} is still present, so "
                "someone else declares it: a forged token"
            )
        else:  # the 5x bound of _loop: this process did not keep up with what it received
            why = (
                f"{self._q.qsize()} messages were still queued unread: this process did not "
                "keep up with its incoming messages (too many agents in it, or a flood)"
            )
        self.exit_reason = (
            f"orchestrator of run {self.keys.run_id} silent for "
            f"{now - self._orch_seen:.1f} s at step {self._step_text()}: no signed message "
            f"within {self.alive_timeout:g} s ({why})"
        )
        self._log(f"error: bipform {self.name}: {self.exit_reason}")
        return EXIT_ERROR

    def _on_data(self, tag: int, val: int, data: bytes) -> None:
        if tag == _EV_ETA:
            for slot in self._eta_subs.get(val, ()):
                self._on_eta(self._hosted[slot], val, data)
        else:
            self._on_meas(self._hosted[val], data)

    def _on_event(self, tag: int, val: int, data: bytes) -> int | None:
        """One event of the worker (lock held); an exit status ends the loop."""
        if tag == _EV_ETA or tag == _EV_MEAS:
            self._on_data(tag, val, data)
        elif tag == _EV_CTL:
            return self._on_control(data, val)
        elif tag == _EV_ALIVE:
            if val == 0:
                self.exit_reason = (
                    f"orchestrator of run {self.keys.run_id} left (liveliness token lost) "
                    f"at step {self._step_text()}"
                )
                self._log(f"error: bipform {self.name}: {self.exit_reason}")
                return EXIT_ERROR
        elif tag == _EV_SIGNAL:
            raise Interrupted(val)
        elif tag == _EV_FAILED:
            assert self._failure is not None
            raise self._failure
        return None

    def _step_text(self) -> str:
        ks = sorted({h.ctl.k for h in self._hosted})
        return ",".join(str(k) for k in ks)

    def _on_control(self, data: bytes, arrived: float) -> int | None:
        msg = self._proc_verifier.verify(data, kinds=Kind.CONTROL, sender=0, subject=0)
        if msg is None or msg.obj is None:
            return None
        self._orch_seen = max(self._orch_seen, arrived)  # when it came, not when handled
        cmd = msg.obj.get("cmd")
        if cmd == "probe":
            self._probed = True
            for h in self._hosted:
                self._maybe_ready(h)
        elif cmd == "start":
            self._started = True
        elif cmd == "stats":
            self._publish_stats(msg.k)
        elif cmd in ("stop", "abort"):
            reason = str(msg.obj.get("reason", ""))
            self.exit_reason = "run stopped by the orchestrator" + (f": {reason}" if reason else "")
            if cmd == "abort":
                self.exit_reason = "run aborted by the orchestrator" + (
                    f": {reason}" if reason else ""
                )
                self._log(f"error: bipform {self.name}: {self.exit_reason}")
                return EXIT_ERROR
            self._log(f"bipform {self.name}: {self.exit_reason} after step {self._step_text()}")
            return EXIT_OK
        return None

    def _maybe_ready(self, h: Hosted) -> None:
        if self._started or not self._probed or h.ctl.k != 0:
            return
        have = h.etas.get(0, {})
        if not all(j in have for j in h.join_need):
            return
        h.pub_u.put(
            self.signer.json(
                Kind.READY,
                h.i,
                h.i,
                0,
                {"agents": list(self.agent_ids), "pid": os.getpid()},
                flags=FLAG_REPEAT if h.ready_sent else 0,
            )
        )
        h.ready_sent = True

    def _publish_stats(self, seq: int) -> None:
        first = self._hosted[0]
        obj: dict[str, Any] = {
            "agents": {str(h.i): h.verifier.counts() for h in self._hosted},
            "process": self._proc_verifier.counts(),
            "pid": os.getpid(),
        }
        links = {str(h.i): h.link_report() for h in self._hosted if h.timeouts}
        if links:
            obj["links"] = links
        inject = self.inject_counts()
        if inject:
            obj["inject"] = inject
        if self._direct_from is not None:
            obj["direct_from"] = self._direct_from
        if self.forged_replies:
            obj["forged_replies"] = self.forged_replies
        first.pub_u.put(self.signer.json(Kind.STATS, first.i, first.i, seq, obj))

    def inject_counts(self) -> dict[str, Any]:
        """What the fault injection did in this process (empty when it is off)."""
        if self.inject is None:
            return {}
        out: dict[str, Any] = {"spec": self.inject.text()}
        if self._injector is not None:
            out.update(self._injector.counts)
        out.update(self._stopped)
        return out

    def _publish_eta(self, h: Hosted, k: int, eta: np.ndarray, flags: int = 0) -> None:
        if not h.eta_out.receivers:
            return  # no out-neighbour: nobody could check it (protocol v2 puts no such ETA)
        if flags:
            data = self.signer.floats(Kind.ETA, h.i, h.i, k, eta, flags=flags)
        else:
            data = h.eta_out.encode(k, eta)
        if self._injector is not None:
            pub, local = h.pub_eta, h.i in self._eta_subs
            put = self._q.put

            def send() -> None:
                pub.put(data)
                if local:
                    put((_EV_ETA, h.i, data))

            self._injector.put(self.keys.eta(h.i), send)
            return
        h.pub_eta.put(data)
        if h.i in self._eta_subs:  # hosted out-neighbours: same bytes, delivered in-process
            self._pending.append((_EV_ETA, h.i, data))

    def _on_eta(self, h: Hosted, j: int, data: bytes) -> None:
        k0 = h.ctl.k
        got = h.eta_in[j].verify(data, k0, k0 + 2)
        if got is None:
            return
        k, values = got
        etas = h.etas.get(k)
        if etas is None:
            h.etas[k] = {j: values}
        else:
            etas[j] = values
        if k == 0 and not self._started:
            self._maybe_ready(h)
        self._advance(h)

    def _on_meas(self, h: Hosted, data: bytes) -> None:
        k0 = h.ctl.k
        got = h.meas_in.verify(data, k0, k0 + 1)
        if got is None:
            return
        self._started = True  # the first measurement also ends the join
        self._orch_seen = time.monotonic()
        k, values = got
        h.meas[k] = values if values.size else None
        self._advance(h)

    def _advance(self, h: Hosted) -> None:
        ctl = h.ctl
        while True:
            k = ctl.k
            if not h.u_sent:
                if k not in h.meas:
                    return
                meas = h.meas.pop(k)
                try:
                    u = ctl.control(k, meas)
                except Exception as exc:
                    self._fail(h, k, exc)
                h.pub_u.put(h.u_out.encode(k, u, ctl.eta, ctl.xhat))
                h.u_sent = True
                if h.timeouts:
                    h.wait_since = time.monotonic()  # the link timers of step k start
                if self._defer and self._u_put(h, k):
                    return
            elif self._defer and self._u_out.get(k, 0) < len(self._hosted):
                return  # observe(k) waits until every hosted U(k) is out
            if self._stop_at == k:
                # --inject stop=K: once MEAS(K+1) is in (so the orchestrator has U(K)), stop
                # this process before eta(K+1) is computed
                if k + 1 not in h.meas:
                    return
                self._stop_at = None
                assert self.inject is not None
                self._stopped = self_stop(self.inject, k, self._log, self.name)
            have = h.etas.get(k)
            # the keys of etas[k] are in-neighbours (one verified stream each): all are in
            # when there are as many
            if have is None or len(have) < len(h.neighbours):
                if not h.expired:
                    return
                states, held = h.with_held(k, have or {})
                if states is None:
                    return
                for j, kp in held:
                    self._log(
                        f"bipform agent {h.i}: step {k}: no eta_{j}({k}) on link {j} -> {h.i} "
                        f"within {h.timeouts[j][1]:g} s: holding eta_{j}({kp}) "
                        "(on_timeout = hold-last)"
                    )
            else:
                states = have
            try:
                eta = ctl.observe(k, states)
            except Exception as exc:
                self._fail(h, k, exc)
            genuine = h.etas.pop(k, None) or {}
            h.u_sent = False
            if h.timeouts:
                h.observed(k, genuine)
            self._publish_eta(h, k + 1, eta)

    def _u_put(self, h: Hosted, k: int) -> bool:
        """Count U(k) of ``h`` as out; True while another hosted agent's U(k) is still due
        (``h``'s observe(k) waits). The last U(k) releases the observes of every hosted agent
        (in slot order, ``h``'s last, by the caller)."""
        out = self._u_out.get(k, 0) + 1
        self._u_out[k] = out
        if out < len(self._hosted):
            return True
        self._u_out.pop(k - 1, None)  # every observe(k-1) is done: U(k) needs eta_i(k)
        for g in self._hosted:
            if g is not h and g.u_sent and g.ctl.k == k:
                self._advance(g)
        return False

    # -- link policies (specs/protocol.md section 10) ---------------------------------------
    def _link_deadline(self) -> float | None:
        """The earliest moment a link timer of a hosted agent runs out (None: none runs)."""
        due = [d for h in self._hosted if (d := h.link_deadline()) is not None]
        return min(due) if due else None

    def _check_links(self) -> None:
        now = time.monotonic()
        for h in self._hosted:
            out = h.run_out(now)
            k = h.ctl.k
            for j, policy, t in out:
                if policy == "abort" or j not in h.last:
                    self._fail_text(
                        h,
                        k,
                        f"no eta_{j}({k}) from agent {j} on link {j} -> {h.i} "
                        f"({self.keys.eta(j)}) within {t:g} s (on_timeout = {policy}"
                        + ("" if policy == "abort" else f", no eta_{j} to hold")
                        + ")",
                    )
                h.expired.add(j)
            if out:
                self._advance(h)

    def _fail(self, h: Hosted, k: int, exc: Exception) -> NoReturn:
        self._fail_text(h, k, f"{type(exc).__name__}: {exc}", exc)

    def _fail_text(self, h: Hosted, k: int, text: str, exc: Exception | None = None) -> NoReturn:
        h.pub_u.put(self.signer.json(Kind.ERROR, h.i, h.i, k, {"error": text, "step": k}))
        error = PeerError(f"agent {h.i}: step {k}: {text}")
        error.__cause__ = exc
        raise _ControllerFailed(error)

    def _linger(self, seconds: float) -> None:
        """After an ERROR: wait (bounded) for stop / abort, the orchestrator leaving or a
        signal, so that the ERROR is read before this peer's liveliness tokens go."""
        deadline = time.monotonic() + seconds
        self._pending.clear()
        while True:
            ev = self._get(deadline)
            if ev is None:
                return
            tag, val, data = ev
            if tag == _EV_SIGNAL or (tag == _EV_ALIVE and val == 0):
                return
            if tag == _EV_CTL:
                msg = self._proc_verifier.verify(data, kinds=Kind.CONTROL, sender=0, subject=0)
                if (
                    msg is not None
                    and msg.obj is not None
                    and msg.obj.get("cmd") in ("stop", "abort")
                ):
                    return


class _ControllerFailed(Exception):
    def __init__(self, error: PeerError) -> None:
        super().__init__(str(error))
        self.error = error
