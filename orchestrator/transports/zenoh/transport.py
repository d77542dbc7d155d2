"""The Zenoh controller transport: every controller a separate Zenoh peer, lock-step barrier.

:class:`ZenohTransport` implements :class:`~bipform.orchestrator.transport.ControllerTransport`
on top of the wire protocol of :mod:`bipform.agents.peer.wire` and the key expressions of
:mod:`bipform.agents.peer.keys`. The agents run :class:`bipform.agents.peer.runtime.PeerProcess`
(``bipform agent`` / ``python -m bipform.agents.peer.main``). This module is the front: it
owns the session, the event queue and the run's state, and hands each job to its part:

=====================  ==================================================================
:mod:`.session`        opening the session (embedded default: peer, listen on
                       ``tcp/127.0.0.1:<free port>``, multicast scouting off)
:mod:`.children`       spawning the agent processes, printing the other hosts' commands
:mod:`.join`           the agents' join: configuration queries, READY, the join loop
:mod:`.barrier`        the step barrier: r(k), MEAS(k) out, every U(k) in
:mod:`.remote_plants`  plants served by plant hosts (RemotePlant calls)
:mod:`.faults`         link policies and fault injection as handed to the agents
:mod:`.liveness`       signed liveness: the orchestrator's CONTROL beats, silent agents
:mod:`.stats`          the counts of every receiver
=====================  ==================================================================

Sequence
--------
prepare(setup)  (the master calls it before the plants' setup; start() calls it if not)
    open the session; subscribe to ``agent/<i>/u`` of every agent and to the liveliness
    tokens ``alive/agent/*`` (with history); declare the publishers of r (``agent/0/eta``),
    of ``plant/<i>/meas`` and of ``control`` (congestion control BLOCK); serve the queryable
    ``config/agent/*``; declare ``alive/orchestrator``; bind the remote plants to their
    participant numbers, start the signed CONTROL beats (agents count the orchestrator's
    silence from their first JOIN on) and print (or hand to ``on_command``) the command of
    every process that runs on another host, each with its own key file.
start(setup)
    spawn the local agent processes; until every agent is READY and its liveliness token is
    seen (bounded by ``join_timeout``): probe, answer configuration queries, watch for dead
    children and ERROR messages. Then put CONTROL start.
exchange(k, r, meas)
    the step barrier; an agent process that exits, whose liveliness token goes, or that
    sends no signed message (BEAT, READY, U) for ``alive_timeout`` raises PeerError naming
    it and k; a missing reply raises TransportTimeout naming the agent, its
    key and k.
stats()
    CONTROL stats, wait (bounded) for every process's STATS; see :mod:`.stats`.
close()
    a last stats round, PLANT_END to the remote plants, CONTROL stop (abort after an error),
    wait ``grace`` seconds for the children, then terminate, then kill; stop the beats; close
    the session.
    Idempotent; children are also killed at interpreter exit if close() was never called.
"""

from __future__ import annotations

import os
import queue
import secrets
import sys
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from ....agents.control.laws import AgentConfig
from ....agents.peer.faults import InjectedPublisher, Injector, InjectSpec
from ....agents.peer.keyring import ProcessKey, RunKeyRing
from ....agents.peer.keys import RunKeys
from ....agents.peer.session import close_session, token_callback
from ....agents.peer.wire import FMU_BASE, VERSION, Kind, Signer, Verifier, peek_kind
from ....errors import BipformError, PeerError
from ...plants.fmu import FmuPlant, Plant
from ...plants.host import RemotePlant
from ...transport import AgentReply, RunSetup
from . import faults
from .barrier import EV_U, StepBarrier
from .children import Launcher
from .join import JoinDesk
from .liveness import Beats, Silence
from .remote_plants import EV_PALIVE, EV_PLANT, EV_PQUERY, PlantDesk
from .session import child_connect, open_orchestrator_session
from .stats import StatsBook

__all__ = ["ZenohTransport"]

_EV_U = EV_U
_EV_ALIVE = 2
_EV_QUERY = 3
_QUERIES = (_EV_QUERY, EV_PQUERY)
_POLL_PERIOD = 0.25


class ZenohTransport:
    """Controllers as separate Zenoh peers (see the module docstring for the sequence).

    Parameters (keyword only)
    -------------------------
    agents : ``"spawn"`` (start the agent processes here) or ``"external"`` (print the
        commands and wait for the agents to join).
    agents_per_process : agents hosted by one process (one session each); also splits the
        printed commands of each host.
    agent_hosts : ``{agent id: host name}`` of agents that run on another host (the
        scenario's ``[[hosts]]``): always external, their commands printed under that host,
        with ``--host-name``. The others follow ``agents``.
    plants : ``{participant name: host name or None}`` of plants served by a plant host
        (``bipform plant-host``); :meth:`plant_factory` makes them RemotePlants.
    connect, listen : endpoints of the orchestrator's session. Default: listen on
        ``tcp/127.0.0.1:<free port>``, connect nowhere.
    config : a Zenoh JSON5 config file (then only what is given here overrides it).
    mode : ``"peer"`` (default) or ``"client"`` (e.g. with a router), or ``"router"``.
    agent_mode : session mode of spawned agents (default ``"peer"``).
    agent_connect : the endpoints agents are told to connect to (default: this session's
        listen endpoints, else its connect endpoints).
    agent_config : Zenoh config file(s) handed to agents and plant hosts (``-c``).
    timeout : seconds one step may take (default: ``RunSetup.timeout``).
    join_timeout : seconds for all agents to join (default 60, external 300).
    grace : seconds agents get to exit after the stop message before being terminated.
    on_command : receives each ``bipform agent ...`` command line for external agents
        (default: printed to stderr).
    key_file : the base name of the key files of external agents and plant hosts, one per
        process (``run.agents-1,2.key``, ``run.plants-0.key``; default: 0600 files in a
        temporary directory); each holds that process's key only, never the run's secret.
    plant_command : the command printed for plant hosts (default ``bipform plant-host``).
    link_policy : ``{(j, i): (on_timeout, timeout s)}`` of agent links j -> i whose receiver
        waits at most that long for eta_j(k) (``spec.link_policy_of(scenario)``); every
        timeout must be shorter than ``timeout``. None: the configurations as given.
    inject : fault injection on this process's puts of r, MEAS and CONTROL
        (:class:`~bipform.agents.peer.faults.InjectSpec` or its text); default off.
    agent_inject : injection text for the agent processes (spawned: ``$BIPFORM_INJECT``;
        external: ``--inject`` in the printed commands), or ``{agent id: text}`` for the
        processes hosting those agents (key 0: every agent not named); default off.
    agent_step_path : ``"direct"`` or ``"worker"``: where the agents handle MEAS / ETA once
        the run started (``bipform agent --step-path``; see "Direct mode" in
        :mod:`bipform.agents.peer.runtime`); None: their default, direct.
    """

    name = "zenoh"
    verifier: Verifier  # set by prepare()
    signer: Signer
    ring: RunKeyRing
    keys: RunKeys

    def __init__(
        self,
        *,
        agents: str = "spawn",
        agents_per_process: int = 1,
        connect: Sequence[str] | None = (),
        listen: Sequence[str] | None = None,
        config: str | os.PathLike[str] | None = None,
        mode: str | None = None,
        agent_mode: str | None = None,
        agent_connect: Sequence[str] | None = None,
        agent_config: str | os.PathLike[str] | None = None,
        timeout: float | None = None,
        join_timeout: float | None = None,
        grace: float = 10.0,
        multicast_scouting: bool | None = None,
        on_command: Callable[[str], None] | None = None,
        key_file: str | os.PathLike[str] | None = None,
        python: str | None = None,
        agent_command: Sequence[str] = ("bipform", "agent"),
        agent_hosts: dict[int, str] | None = None,
        plants: dict[str, str | None] | Sequence[str] | None = None,
        plant_command: Sequence[str] = ("bipform", "plant-host"),
        link_policy: Mapping[tuple[int, int], tuple[str, float]] | None = None,
        inject: InjectSpec | str | None = None,
        agent_inject: str | Mapping[int, str] | None = None,
        agent_step_path: str | None = None,
    ) -> None:
        if agent_step_path not in (None, "direct", "worker"):
            raise ValueError(f"agent_step_path: expected direct or worker, got {agent_step_path!r}")
        if agents not in ("spawn", "external"):
            raise ValueError(f"agents: expected 'spawn' or 'external', got {agents!r}")
        if int(agents_per_process) < 1:
            raise ValueError(f"agents_per_process: expected >= 1, got {agents_per_process}")
        self.agents_mode = agents
        self.agents_per_process = int(agents_per_process)
        self._connect = list(connect or ())
        self._listen = None if listen is None else list(listen)
        self._config = config
        self._mode = mode
        self._agent_mode = agent_mode
        self._agent_connect = None if agent_connect is None else list(agent_connect)
        self._timeout = timeout
        self._join_timeout = join_timeout
        self._grace = float(grace)
        self._close_wait = 1.0
        self._multicast = multicast_scouting
        self._agent_hosts = {int(i): str(h) for i, h in (agent_hosts or {}).items()}
        if plants is None:
            plants = {}
        if not isinstance(plants, dict):
            plants = {str(n): None for n in plants}
        self._plants = PlantDesk(dict(plants))
        self._link_policy = None if link_policy is None else dict(link_policy)
        self._inject = faults.own_inject(inject)
        self._agent_inject = faults.parse_agent_inject(agent_inject)
        self._launcher = Launcher(
            python=python or sys.executable,
            agent_command=agent_command,
            plant_command=plant_command,
            on_command=on_command,
            key_file=None if key_file is None else Path(key_file),
            agent_config=agent_config,
            agents_per_process=self.agents_per_process,
            external=agents == "external",
            agent_hosts=self._agent_hosts,
            step_path=agent_step_path,
        )
        self._injector: Injector | None = None
        self._stats = StatsBook()
        self._prepared = False
        self.join_timeout = 60.0
        self.endpoints: list[str] = []
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self._session: zenoh.Session | None = None
        self._keep: list[Any] = []
        self._configs: tuple[AgentConfig, ...] = ()
        self._slot: dict[int, int] = {}
        self._desk: JoinDesk | None = None
        self._barrier: StepBarrier | None = None
        self._k = 0
        self._started = False
        self._failed: str | None = None
        self._closed = False
        self._ctl_seq = 0
        self._ctl_lock = threading.Lock()  # the beat thread puts CONTROL too: one sequence
        self._beats = Beats(self._beat)
        self._measured = False  # MEAS went out since the last beat (they are signed liveness)
        self._silence = Silence(alive_timeout=2.0)
        self._pub_ctl: Any = None  # the CONTROL publisher (injected when asked)
        self._meas_sizes: list[int] = []
        self.timeout = 10.0
        self.run_id = ""

    # -- what the parts and the callers see --------------------------------------------------
    @property
    def q(self) -> queue.SimpleQueue:
        """The event queue (Zenoh callbacks put ``(tag, value, data)`` onto it)."""
        return self._q

    @property
    def is_open(self) -> bool:
        return self._session is not None and not self._closed

    @property
    def failed_reason(self) -> str | None:
        return self._failed

    @property
    def processes(self) -> list[Any]:
        """The spawned agent processes (empty for external agents)."""
        return [c.proc for c in self._launcher.children]

    @property
    def commands(self) -> list[str]:
        """Every command line spawned or announced."""
        return self._launcher.commands

    @property
    def host_commands(self) -> list[tuple[str | None, str]]:
        """(host, command line) of every process announced for another host."""
        return self._launcher.host_commands

    @property
    def key_file(self) -> Path | None:
        """The base name of the key files written for the other hosts (None: nothing
        announced); :attr:`key_files` has each process's file."""
        return self._launcher.key_file

    @property
    def key_files(self) -> dict[str, Path]:
        """``{process label: key file}`` of every process announced for another host."""
        return self._launcher.key_files

    @property
    def alive_timeout(self) -> float:
        """Seconds without a signed message after which an agent counts as gone."""
        return self._silence.alive_timeout

    @alive_timeout.setter
    def alive_timeout(self, seconds: float) -> None:
        self._silence.alive_timeout = float(seconds)

    @property
    def forged_joins(self) -> int:
        """JOINs the orchestrator could not verify."""
        return self._desk.forged_joins if self._desk is not None else 0

    def process_key(self, label: str) -> ProcessKey:
        """The key of the process ``label`` (``"agents/1,2"``, ``"plants/0,6"``)."""
        return ProcessKey(self.run_id, label, self.ring.process_secret(label))

    @property
    def _alive(self) -> set[int]:
        return self._desk.alive if self._desk is not None else set()

    # -- remote plants -----------------------------------------------------------------------
    @property
    def remote_plants(self) -> dict[str, RemotePlant]:
        """The RemotePlants made by :meth:`plant_factory` (by participant name)."""
        return dict(self._plants.remote)

    def plant_factory(self, path: str | os.PathLike[str], name: str, **settings: Any) -> Plant:
        """``FmuPlant(path, name, **settings)``, or a RemotePlant for the participants in
        ``plants`` (served by a plant host); for ``build_plants(plant_factory=...)``."""
        if name not in self._plants.hosts:
            return FmuPlant(Path(path), name, **settings)
        return self.remote_plant(path, name, **settings)

    def remote_plant(self, path: str | os.PathLike[str], name: str, **settings: Any) -> RemotePlant:
        """A RemotePlant of participant ``name``, whose FMU (the same bytes as ``path``) is
        served by a plant host; settings as for :class:`FmuPlant`."""
        if self._prepared:
            raise BipformError(f"{name}: remote plants must be made before the run starts")
        return self._plants.make(path, name, **settings)

    # -- start -------------------------------------------------------------------------------
    def prepare(self, setup: RunSetup) -> None:
        """Open the session, declare, print the commands for the other hosts (idempotent)."""
        if self._prepared:
            if setup.run_id != self.run_id:
                raise BipformError(
                    f"ZenohTransport: prepared for run {self.run_id}, started for {setup.run_id}"
                )
            return
        if self._session is not None:
            raise BipformError("ZenohTransport.start called twice")
        self._prepared = True
        self.keys = RunKeys(setup.run_id)
        self.run_id = setup.run_id
        self._configs = tuple(setup.configs)
        if not self._configs:
            raise ValueError("RunSetup.configs: expected at least one agent")
        self._slot = {c.i: n for n, c in enumerate(self._configs)}
        sizes = [
            (c.m, int(c.eta0.shape[0]), 0 if c.xhat0 is None else int(c.xhat0.shape[0]))
            for c in self._configs
        ]
        self._meas_sizes = [
            int(c.K1.shape[1]) if c.law == "state" else (0 if c.C is None else int(c.C.shape[0]))
            for c in self._configs
        ]
        self._secret = setup.secret or secrets.token_bytes(32)
        out: dict[int, list[int]] = {}
        for c in self._configs:
            for j, _ in c.in_links:
                out.setdefault(int(j), []).append(c.i)
        self.ring = RunKeyRing(
            self._secret, setup.run_id, out=out, control=[c.i for c in self._configs]
        )
        self.signer = Signer(self.ring, setup.run_id)
        self.verifier = Verifier(self.ring, setup.run_id, me=0, role="orchestrator")
        h0 = int(self._configs[0].eta0.shape[0])
        self._barrier = StepBarrier(
            q=self._q,
            configs=self._configs,
            sizes=sizes,
            signer=self.signer,
            enc_r=self.signer.float_stream(Kind.ETA, 0, 0, h0),
            enc_meas=[
                self.signer.float_stream(Kind.MEAS, 0, c.i, n)
                for c, n in zip(self._configs, self._meas_sizes, strict=True)
            ],
            u_in=[
                self.verifier.float_stream(Kind.U, c.i, c.i, sum(sz))
                for c, sz in zip(self._configs, sizes, strict=True)
            ],
        )
        self.timeout = float(self._timeout if self._timeout is not None else setup.timeout)
        if self._link_policy is not None:
            self._configs = faults.with_link_policy(self._configs, self._link_policy, self.run_id)
        faults.check_link_timeouts(self._configs, self.timeout)
        self._desk = JoinDesk(
            keys=self.keys,
            ring=self.ring,
            verifier=self.verifier,
            configs=self._configs,
            timeout=self.timeout,
            agent_hosts=self._agent_hosts,
        )
        join_timeout = self._join_timeout
        if join_timeout is None:
            external = self.agents_mode == "external" or self._agent_hosts or self._plants.hosts
            join_timeout = 300.0 if external else 60.0
        self.join_timeout = float(join_timeout)
        try:
            bad = sorted(set(self._agent_hosts) - set(self._slot))
            if bad:
                raise BipformError(f"agent_hosts: run {self.run_id} has no agent {bad[0]}")
            self._plants.bind(self, {"leader": 0, **{c.name: c.i for c in self._configs}})
            self.ring.control = tuple(
                sorted([c.i for c in self._configs] + [FMU_BASE + p for p in self._plants.by_index])
            )
            self._open()
            self._declare()
            self._beats.start()  # from the first JOIN on: agents count silence from there
            ids = [c.i for c in self._configs]
            if self._launcher.external_groups(ids) or self._plants.remote:
                self._launcher.announce(
                    self.run_id,
                    ids,
                    list(self._plants.remote.values()),
                    self.process_key,
                    self.join_timeout,
                    self._inject_of,
                )
        except BaseException as exc:
            self._failed = f"start failed: {exc}"
            raise

    def _inject_of(self, group: tuple[int, ...]) -> str | None:
        return faults.inject_of(self._agent_inject, group)

    def start(self, setup: RunSetup) -> None:
        if self._started:
            raise BipformError("ZenohTransport.start called twice")
        self.prepare(setup)
        assert self._desk is not None
        try:
            groups = self._launcher.spawn_groups([c.i for c in self._configs])
            if groups:
                self._launcher.spawn(
                    self, self.run_id, groups, self.process_key, self.join_timeout, self._inject_of
                )
            self._desk.wait(
                self._q,
                self.join_timeout,
                probe=lambda: self._control("probe"),
                poll=lambda: self._check_children(None),
                handle=lambda ev: self.handle_idle(ev, None),
            )
            self._control("start")
            self._started = True
            self._silence.started([c.i for c in self._configs])
        except BaseException as exc:
            self._failed = self._failed or f"start failed: {exc}"
            raise

    def _open(self) -> None:
        self._session, self.endpoints = open_orchestrator_session(
            mode=self._mode,
            connect=self._connect,
            listen=self._listen,
            config=self._config,
            multicast_scouting=self._multicast,
        )
        launcher = self._launcher
        launcher.agent_mode = self._agent_mode
        if launcher.agent_mode is None and self._mode == "client":
            launcher.agent_mode = "client"  # through a router: the agents are its clients too
        launcher.connect = child_connect(self._agent_connect, self.endpoints, self._connect)

    def _declare(self) -> None:
        s = self._session
        barrier = self._barrier
        assert s is not None and barrier is not None
        keys = self.keys
        block = zenoh.CongestionControl.BLOCK
        q = self._q
        for slot, cfg in enumerate(self._configs):
            self._keep.append(s.declare_subscriber(keys.u(cfg.i), barrier.callback(slot)))
        self._keep.append(
            s.liveliness().declare_subscriber(
                keys.all_alive_agents, token_callback(q, _EV_ALIVE), history=True
            )
        )
        pub_r: Any = s.declare_publisher(keys.eta(0), congestion_control=block)
        pub_meas: list[Any] = [
            s.declare_publisher(keys.meas(c.i), congestion_control=block) for c in self._configs
        ]
        self._pub_ctl = s.declare_publisher(keys.control, congestion_control=block)
        self._keep += [pub_r, *pub_meas, self._pub_ctl]
        if self._inject is not None and self._inject.shapes_traffic:
            inj = self._injector = Injector(self._inject, "orchestrator")
            pub_r = InjectedPublisher(pub_r, keys.eta(0), inj)
            pub_meas = [
                InjectedPublisher(p, keys.meas(c.i), inj)
                for p, c in zip(pub_meas, self._configs, strict=True)
            ]
            self._pub_ctl = InjectedPublisher(self._pub_ctl, keys.control, inj)
        barrier.pub_r, barrier.pub_meas = pub_r, pub_meas

        def on_query(query: zenoh.Query, put=q.put) -> None:
            put((_EV_QUERY, 0, query))

        self._keep.append(
            s.declare_queryable(keys.all_config, zenoh.handlers.Callback(on_query, indirect=False))
        )
        if self._plants.remote:
            self._plants.declare(s, q, self._keep)
        self._keep.append(s.liveliness().declare_token(keys.alive_orchestrator))

    # -- events ------------------------------------------------------------------------------
    def handle_idle(self, ev: tuple[int, int, Any], step: int | None) -> None:
        """Events outside the U collection of a step (join, stats, between steps)."""
        tag, val, data = ev
        if tag == _EV_QUERY:
            assert self._desk is not None
            self._desk.answer(data)
        elif tag == _EV_ALIVE:
            self._on_alive(val, data, step)
        elif tag == _EV_U:
            self._on_u(val, data, step)
        elif tag == EV_PQUERY:
            self._plants.answer(data)
        elif tag == EV_PALIVE:
            self._plants.on_alive(val, data, step, self._closed)
        elif tag == EV_PLANT:
            self._plants.on_stray(val, data)

    def _host_of(self, i: int) -> str:
        return self._desk.host_of(i) if self._desk is not None else ""

    def _on_alive(self, present: int, key: str, step: int | None) -> None:
        i = self.keys.agent_of(key)
        if i is None or i not in self._slot:
            return
        if present:
            self._alive.add(i)
        else:
            self._alive.discard(i)
            if self._started and not self._closed:
                self._drain_errors(0.2)  # a peer that failed says why before it leaves
                where = f"during step {step}" if step is not None else f"after step {self._k - 1}"
                raise PeerError(
                    f"agent {i} ({self._configs[self._slot[i]].name}){self._host_of(i)} left "
                    f"run {self.run_id} {where} (liveliness token {key} lost)"
                    f"{self._launcher.note(i)}"
                )

    def _drain_errors(self, seconds: float) -> None:
        """Read what is queued for up to ``seconds``; an ERROR message raises PeerError."""
        deadline = time.monotonic() + seconds
        while (left := deadline - time.monotonic()) > 0:
            try:
                tag, val, data = self._q.get(timeout=left)
            except queue.Empty:
                return
            if tag == _EV_U and peek_kind(data) == Kind.ERROR:
                self._on_u(val, data, None)
            elif tag in _QUERIES:
                data.drop()

    def _on_u(self, slot: int, data: bytes, step: int | None) -> None:
        """Verify one message on agent ``slot``'s u key that is not an awaited U (see
        :class:`.barrier.StepBarrier`): READY, STATS, ERROR are acted on, a late or repeated
        U counted."""
        cfg = self._configs[slot]
        i = cfg.i
        kind = peek_kind(data)
        v = self.verifier
        if kind == Kind.U:
            if step is None:
                v.verify(data, kinds=Kind.U, sender=i, subject=i, min_k=self._k, max_k=self._k - 1)
            else:
                assert self._barrier is not None
                n = sum(self._barrier.sizes[slot])
                v.verify(
                    data, kinds=Kind.U, sender=i, subject=i, min_k=step, max_k=step, n_floats=n
                )
            return
        if kind == Kind.BEAT:
            if v.verify(data, kinds=Kind.BEAT, sender=i, subject=i) is not None:
                self._silence.saw(i)
            return
        if kind == Kind.READY:
            msg = v.verify(data, kinds=Kind.READY, sender=i, subject=i)
            if msg is not None:
                self._silence.saw(i)
                if self._desk is not None:
                    self._desk.ready.add(i)
            return
        if kind == Kind.STATS:
            msg = v.verify(data, kinds=Kind.STATS, sender=i, subject=i)
            if msg is not None and msg.obj is not None:
                self._stats.record(i, msg.obj)
            return
        if kind == Kind.ERROR:
            msg = v.verify(data, kinds=Kind.ERROR, sender=i, subject=i)
            if msg is not None and msg.obj is not None:
                self._failed = f"agent {i}: {msg.obj.get('error')}"
                raise PeerError(
                    f"agent {i} ({cfg.name}) failed at step {msg.k}: {msg.obj.get('error')}"
                )
            return
        # anything else: let the verifier name the reason (wrong_kind, malformed, ...)
        v.verify(data, kinds=Kind.U, sender=i, subject=i)

    def _check_children(self, step: int | None) -> None:
        where = (
            f"during step {step}"
            if step is not None
            else (f"after step {self._k - 1}" if self._started else "while joining")
        )
        self._launcher.check(where, lambda i: self._configs[self._slot[i]].name)

    def _control(self, cmd: str, **extra: Any) -> int:
        with self._ctl_lock:  # the beat thread puts CONTROL too: one sequence
            self._ctl_seq += 1
            seq = self._ctl_seq
            self._pub_ctl.put(self.signer.json(Kind.CONTROL, 0, 0, seq, {"cmd": cmd, **extra}))
        return seq

    def _beat(self) -> None:
        """The beat thread's CONTROL beat (specs/protocol.md 12.1): skipped when every agent
        was sent a signed MEAS since the last beat; plant hosts hear no MEAS, so with remote
        plants every beat goes out."""
        if self._measured and not self._plants.remote:
            self._measured = False
            return
        self._control("beat")

    # -- steps -------------------------------------------------------------------------------
    def fail(self, reason: str) -> None:
        """The run failed outside the transport: ``close`` aborts the agents with ``reason``."""
        self._failed = self._failed or reason

    def exchange(
        self,
        k: int,
        r: np.ndarray,
        meas: Sequence[np.ndarray | None],
        meanwhile: Callable[[], None] | None = None,
    ) -> list[AgentReply]:
        """Put r(k) and every MEAS(k), call ``meanwhile`` (the master hands step k-1 to its
        observers there), then collect every agent's U(k)."""
        if not self._started or self._closed:
            raise BipformError("ZenohTransport.exchange: the transport is not started")
        if k != self._k:
            raise ValueError(f"exchange: expected step {self._k}, got {k}")
        n = len(self._configs)
        if len(meas) != n:
            raise ValueError(f"exchange: expected {n} measurements, got {len(meas)}")
        law_state = self._configs[0].law == "state"
        for n, (cfg, mi) in enumerate(zip(self._configs, meas, strict=True)):
            want = self._meas_sizes[n] if law_state or k > 0 else 0
            got = 0 if mi is None else int(np.size(mi))
            if got != want:
                raise ValueError(
                    f"exchange: step {k}: meas[{n}] (agent {cfg.i}): expected {want} values, "
                    f"got {'None' if mi is None else got}"
                )
        assert self._barrier is not None
        self._measured = True
        try:
            replies = self._barrier.exchange(
                k,
                r,
                meas,
                meanwhile,
                timeout=self.timeout,
                on_other=self._on_u,
                idle=self.handle_idle,
                poll=self._check_children,
                on_timeout=self._timeout_error,
                check=self._check_silent,
                saw=lambda slot: self._silence.saw(self._configs[slot].i),
            )
        except BaseException as exc:
            self._failed = self._failed or f"step {k}: {exc}"
            raise
        self._k = k + 1
        return replies

    def _timeout_error(self, k: int, replies: list[AgentReply | None]) -> None:
        raise StepBarrier.timeout_error(
            self.keys,
            self._configs,
            k,
            replies,
            alive=self._alive,
            host_of=self._host_of,
            timeout=self.timeout,
        )

    def _check_silent(self, k: int, replies: list[AgentReply | None]) -> None:
        """Fail step k when an agent whose U(k) is missing fell silent (:class:`Silence`)."""
        self._silence.check(
            self.keys,
            self._configs,
            k,
            replies,
            timeout=self.timeout,
            alive=self._alive,
            host_of=self._host_of,
            note=self._launcher.note,
            drain=self._drain_errors,
        )

    # -- stats / close -----------------------------------------------------------------------
    def _collect_stats(self, wait: float) -> None:
        ids = {c.i for c in self._configs}
        self._stats.begin(self._k)
        self._control("stats")
        deadline = time.monotonic() + wait
        while not self._stats.seen.issuperset(ids & self._alive):
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                break
            try:
                ev = self._q.get(timeout=min(remaining, _POLL_PERIOD))
            except queue.Empty:
                continue
            tag, val, data = ev
            if tag == _EV_U:
                self._on_u(val, data, None)
            elif tag == _EV_QUERY:
                assert self._desk is not None
                self._desk.answer(data)
            elif tag == EV_PQUERY:
                self._plants.answer(data)
            elif tag == _EV_ALIVE:
                i = self.keys.agent_of(data)
                if i is not None:
                    (self._alive.add if val else self._alive.discard)(i)

    def stats(self) -> dict[str, Any]:
        """Counts of accepted and rejected messages, by reason, of every receiver."""
        if self._session is not None and self._started and not self._closed:
            try:
                self._collect_stats(min(self.timeout, 1.0 if self._failed else 5.0))
            except BipformError:
                pass
        book = self._stats
        v = getattr(self, "verifier", None)
        own = v.counts() if v is not None else {}
        accepted, repeats, rejected = book.totals(own)
        out = {
            "transport": self.name,
            "protocol": VERSION,
            "run_id": self.run_id or None,
            "steps": self._k,
            "accepted": accepted,
            "repeats": repeats,
            "rejected": rejected,
            "orchestrator": own,
            "agents": dict(book.agents),
            "processes": {a: p for a, p in book.processes.items() if p},
            "plants": {
                name: {
                    "participant": rp.index,
                    "host": rp.host,
                    "pid": rp.pid,
                    "sha256": rp.sha256,
                    "calls": rp.calls,
                }
                for name, rp in self._plants.remote.items()
            },
            "agents_mode": self.agents_mode,
            "agents_per_process": self.agents_per_process,
            "endpoints": list(self.endpoints),
        }
        links = book.link_stats(self._configs, self.keys) if self._configs else {}
        if links:
            out["links"] = links
            out["held"] = sum(int(v["held"]) for v in links.values())
        inject = dict(book.inject)
        if self._inject is not None:
            own_inj: dict[str, Any] = {"spec": self._inject.text()}
            if self._injector is not None:
                own_inj.update(self._injector.counts)
            inject = {"orchestrator": own_inj, **inject}
        if inject:
            out["inject"] = inject
        out["direct_from"] = dict(book.direct_from)
        if self.forged_joins:
            out["forged_joins"] = self.forged_joins
        if book.forged_replies:
            out["forged_replies"] = dict(book.forged_replies)
        return out

    def close(self) -> None:
        if self._closed:
            return
        self._beats.stop()
        try:
            if self._session is not None:
                if self._started and self._failed is None and self._stats.round_k != self._k:
                    try:
                        self._collect_stats(min(self.timeout, 5.0))
                    except BipformError:
                        pass
                self._plants.end_all()
                try:
                    if self._failed is None:
                        self._control("stop", reason="run complete")
                    else:
                        self._control("abort", reason=self._failed)
                except Exception:
                    pass
            self._closed = True
            self._reap()
        finally:
            self._closed = True
            self._launcher.kill()
            if self._injector is not None:
                self._injector.close(1.0)
            for obj in reversed(self._keep):
                try:
                    obj.undeclare()
                except Exception:
                    pass
            self._keep.clear()
            if self._session is not None:
                session, self._session = self._session, None
                close_session(session, self._close_wait)

    def _reap(self) -> None:
        """Wait ``grace`` s for children (or external agents' tokens), then terminate."""
        deadline = time.monotonic() + self._grace
        self._launcher.reap(deadline)
        if not self._launcher.children and self._session is not None:
            while self._alive and time.monotonic() < deadline:
                try:
                    tag, val, data = self._q.get(timeout=min(deadline - time.monotonic(), 0.1))
                except (queue.Empty, ValueError):
                    continue
                if tag == _EV_ALIVE and not val:
                    i = self.keys.agent_of(data)
                    self._alive.discard(i)  # type: ignore[arg-type]
                elif tag in _QUERIES:
                    data.drop()

    def __enter__(self) -> ZenohTransport:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
