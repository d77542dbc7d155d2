"""The Zenoh controller transport: every controller a separate Zenoh peer, lock-step barrier.

:class:`ZenohTransport` implements :class:`~bipform.orchestrator.transport.ControllerTransport`
on top of the wire protocol of :mod:`bipform.agents.peer.wire` and the key expressions of
:mod:`bipform.agents.peer.keys`. The agents run :class:`bipform.agents.peer.runtime.PeerProcess`
(``bipform agent`` / ``python -m bipform.agents.peer.main``).

Sequence
--------
prepare(setup)  (the master calls it before the plants' setup; start() calls it if not)
    open the session, declare what follows, bind the remote plants to their participant
    numbers and print (or hand to ``on_command``) the command of every process that runs on
    another host: external agents and plant hosts, grouped by host.
start(setup)
    1. (prepare) open the session (embedded default: peer, listen on ``tcp/127.0.0.1:<free port>``,
       multicast scouting off); subscribe to ``agent/<i>/u`` of every agent and to the
       liveliness tokens ``alive/agent/*`` (with history); declare the publishers of r
       (``agent/0/eta``), of ``plant/<i>/meas`` and of ``control`` (congestion control BLOCK);
       serve the queryable ``config/agent/*``; declare ``alive/orchestrator``.
    2. spawn the agent processes (``agents="spawn"``: ``sys.executable -m
       bipform.agents.peer.main --run R --agent I,J --connect EP``, secret in
       ``BIPFORM_SECRET``) or hand the ``bipform agent ...`` commands to ``on_command``
       (``agents="external"``; the secret goes to a 0600 key file).
    3. until every agent is READY and its liveliness token is seen (bounded by
       ``join_timeout``): put a CONTROL probe every 50 ms, answer configuration queries
       (signed JOIN -> signed CONFIG; another protocol version raises ProtocolError),
       watch for dead children and ERROR messages. Then put CONTROL start.
remote plants (:class:`~bipform.orchestrator.plants.host.RemotePlant`, made by
:meth:`ZenohTransport.plant_factory` for the participants in ``plants``)
    their setup() waits (bounded by ``join_timeout``) for a plant host to ask
    ``config/plants`` (signed PLANT_JOIN, answered with PLANT_CONFIG when its FMUs have the
    orchestrator's SHA-256) and for its liveliness token ``alive/fmu/<p>``, then sends
    PLANT_INIT; each call afterwards is one request on ``fmu/<p>/call`` and one reply on
    ``fmu/<p>/reply`` (bounded by ``timeout``). A PLANT_ERROR reply raises ParticipantError
    with the FMU's own message, the host and the step; a missing reply or a lost token raises
    ParticipantError naming the host, the participant and the step. While they wait, agents'
    configuration queries are answered as usual. close() ends them with PLANT_END.
exchange(k, r, meas)
    put ETA(0, k, r) and MEAS(i, k) for every agent, then wait for U(k) of every agent
    (bounded by ``timeout``): an agent process that exits or whose liveliness token goes
    raises PeerError naming it and k; a missing reply raises TransportTimeout naming the
    agent, its key and k. Replies come back in agent order.
stats()
    CONTROL stats, wait (bounded) for every process's STATS; returns accepted / rejected
    counts by reason of the orchestrator and of every agent, summed and per agent; the
    links with an agent-side policy (``links``: held count and steps per link j -> i, and
    ``held`` in all) and what fault injection did (``inject``), when either is in use.
link policies (``link_policy``, from the scenario's ``graph.on_timeout`` / ``link_timeout`` /
    ``[[graph.link_policy]]``)
    go into the agents' configurations (``AgentConfig.link_policy``); every link timeout
    must be shorter than the step timeout. The orchestrator's own wait for u_i(k) always
    aborts the run.
fault injection (``inject`` for this process's r, MEAS and CONTROL puts; ``agent_inject``
    handed to spawned agents as ``$BIPFORM_INJECT`` and to printed commands as ``--inject``)
    see :class:`~bipform.agents.peer.runtime.InjectSpec`; off by default.
close()
    a last stats round, CONTROL stop (abort after an error), wait ``grace`` seconds for the
    children, then terminate, then kill; close the session. Idempotent; children are also
    killed at interpreter exit if close() was never called.
"""

from __future__ import annotations

import json
import os
import queue
import secrets
import shlex
import shutil
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
import weakref
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from ...agents.control.laws import AgentConfig
from ...agents.peer.keyring import (
    ProcessKey,
    RunKeyRing,
    agents_label,
    parse_process_label,
    plants_label,
)
from ...agents.peer.keys import RunKeys
from ...agents.peer.runtime import (
    INJECT_ENV,
    InjectedPublisher,
    Injector,
    InjectSpec,
    close_session,
    make_zenoh_config,
    queue_callback,
    token_callback,
)
from ...agents.peer.sealing import seal_keys
from ...agents.peer.wire import (
    FMU_BASE,
    HEADER_SIZE,
    VERSION,
    FloatEncoder,
    FloatStream,
    Kind,
    Signer,
    Verifier,
    check_version,
)
from ...errors import (
    BipformError,
    ParticipantError,
    PeerError,
    ProtocolError,
    TransportTimeout,
)
from ..plants.fmu import FmuPlant, Plant
from ..plants.host import RemotePlant
from ..transport import AgentReply, RunSetup

__all__ = ["ZenohTransport", "free_port"]

_EV_U = 1
_EV_ALIVE = 2
_EV_QUERY = 3
_EV_PLANT = 4
_EV_PALIVE = 5
_EV_PQUERY = 6
_QUERIES = (_EV_QUERY, _EV_PQUERY)
_PLANT_REPLIES = frozenset({Kind.PLANT_VALUES, Kind.PLANT_INFO, Kind.PLANT_ERROR})

_PROBE_PERIOD = 0.05
_BEAT_PERIOD = 0.1  # signed CONTROL beats once the run started (specs/protocol.md 12.1)
_POLL_PERIOD = 0.25
_EV_UWAKE = 7  # every agent's U of the step being collected has (probably) arrived
_K_PACK = struct.Struct("<Q").pack
_U_KIND = bytes([Kind.U])  # the kind byte of a U message


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


class _Child:
    """A spawned agent process; a daemon thread keeps the last lines of its output."""

    def __init__(self, agents: tuple[int, ...], proc: subprocess.Popen) -> None:
        self.agents = agents
        self.proc = proc
        self.lines: deque[str] = deque(maxlen=20)
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for raw in self.proc.stdout:
            self.lines.append(raw.decode("utf-8", "replace").rstrip())
        self.proc.stdout.close()

    def tail(self, lines: int = 6) -> str:
        if self.proc.poll() is not None:
            self._reader.join(0.5)  # the pipe ends with the process
        return " | ".join(list(self.lines)[-lines:])


def _kill_children(children: list[_Child]) -> None:
    for c in children:
        if c.proc.poll() is None:
            c.proc.kill()
    for c in children:
        try:
            c.proc.wait(timeout=5)
        except subprocess.TimeoutExpired:  # pragma: no cover
            pass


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
    key_file : where the secret goes for external agents and plant hosts (default: a 0600
        file in a temporary directory).
    plant_command : the command printed for plant hosts (default ``bipform plant-host``).
    link_policy : ``{(j, i): (on_timeout, timeout s)}`` of agent links j -> i whose receiver
        waits at most that long for eta_j(k) (``spec.link_policy_of(scenario)``); every
        timeout must be shorter than ``timeout``. None: the configurations as given.
    inject : fault injection on this process's puts of r, MEAS and CONTROL
        (:class:`~bipform.agents.peer.runtime.InjectSpec` or its text); default off.
    agent_inject : injection text for the agent processes (spawned: ``$BIPFORM_INJECT``;
        external: ``--inject`` in the printed commands), or ``{agent id: text}`` for the
        processes hosting those agents (key 0: every agent not named); default off.
    """

    name = "zenoh"
    verifier: Verifier  # set by start()
    signer: Signer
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
        grace: float = 3.0,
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
    ) -> None:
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
        self._agent_config = agent_config
        self._timeout = timeout
        self._join_timeout = join_timeout
        self._grace = float(grace)
        self._close_wait = 1.0
        self._multicast = multicast_scouting
        self._on_command = on_command
        self._key_file = None if key_file is None else Path(key_file)
        self._python = python or sys.executable
        self._agent_command = list(agent_command)
        self._plant_command = list(plant_command)
        self._agent_hosts = {int(i): str(h) for i, h in (agent_hosts or {}).items()}
        if plants is None:
            plants = {}
        if not isinstance(plants, dict):
            plants = {str(n): None for n in plants}
        self._plant_hosts: dict[str, str | None] = dict(plants)
        self._link_policy = None if link_policy is None else dict(link_policy)
        self._inject = InjectSpec.parse(inject) if isinstance(inject, str) else inject
        if self._inject is not None and self._inject.stop is not None:
            raise ValueError("inject: stop=K is for agent processes (agent_inject)")
        if isinstance(agent_inject, Mapping):
            self._agent_inject: dict[int, str] | str | None = {
                int(i): t for i, t in agent_inject.items()
            }
            for t in self._agent_inject.values():
                InjectSpec.parse(t, source="agent_inject")  # ValueError now, not in the agent
        else:
            self._agent_inject = agent_inject
            InjectSpec.parse(agent_inject, source="agent_inject")
        self._injector: Injector | None = None
        self._links: dict[int, dict[int, Any]] = {}  # agent i -> in-link j -> its report
        self._inject_reports: dict[str, Any] = {}  # process (first agent) -> counts
        self._direct_from: dict[str, int] = {}  # process (first agent) -> step (STATS)
        self._remote: dict[str, RemotePlant] = {}  # by participant name
        self._rp_by_index: dict[int, RemotePlant] = {}
        self._plant_alive: set[int] = set()
        self._prepared = False
        self.key_file: Path | None = None
        self.host_commands: list[tuple[str | None, str]] = []
        self.join_timeout = 60.0

        self.commands: list[str] = []
        self.endpoints: list[str] = []
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self._session: zenoh.Session | None = None
        self._keep: list[Any] = []
        self._children: list[_Child] = []
        self._finalizer: weakref.finalize | None = None
        self._tmp: Path | None = None
        self._configs: tuple[AgentConfig, ...] = ()
        self._slot: dict[int, int] = {}
        self._alive: set[int] = set()
        self._ready: set[int] = set()
        self._joined: dict[int, dict[str, Any]] = {}
        self._agent_stats: dict[str, Any] = {}
        self._stats_seen: set[int] = set()
        self._stats_k = -1
        self._k = 0
        self._started = False
        self._failed: str | None = None
        self._refused: dict[int, str] = {}
        self._closed = False
        self._ctl_seq = 0
        self._ctl_lock = threading.Lock()
        self._beats: threading.Thread | None = None
        self._beats_stop = threading.Event()
        self._seen: dict[int, float] = {}  # agent -> last signed message (monotonic s)
        self.alive_timeout = 2.0  # s without a signed message: the agent counts as gone
        self.key_files: dict[str, Path] = {}
        self.forged_joins = 0
        self._forged_replies: dict[str, int] = {}  # process (first agent) -> forged CONFIGs
        self._sizes: list[tuple[int, int, int]] = []
        self._meas_sizes: list[int] = []
        # the step path (see _exchange): encoders of r / MEAS, checkers of U, and the U
        # messages of the step being collected, gathered by the subscriber callbacks
        self._enc_r: FloatEncoder | None = None
        self._enc_meas: list[FloatEncoder] = []
        self._u_in: list[FloatStream] = []
        self._ulock = threading.Lock()
        self._collect_k: bytes | None = None
        self._ubuf: list[tuple[int, bytes]] = []
        self._useen: set[int] = set()
        self.timeout = 10.0
        self.run_id = ""

    @property
    def processes(self) -> list[subprocess.Popen]:
        """The spawned agent processes (empty for external agents)."""
        return [c.proc for c in self._children]

    # -- remote plants ---------------------------------------------------------------------
    @property
    def remote_plants(self) -> dict[str, RemotePlant]:
        """The RemotePlants made by :meth:`plant_factory` (by participant name)."""
        return dict(self._remote)

    def plant_factory(self, path: str | os.PathLike[str], name: str, **settings: Any) -> Plant:
        """``FmuPlant(path, name, **settings)``, or a RemotePlant for the participants in
        ``plants`` (served by a plant host); for ``build_plants(plant_factory=...)``."""
        if name not in self._plant_hosts:
            return FmuPlant(Path(path), name, **settings)
        return self.remote_plant(path, name, **settings)

    def remote_plant(self, path: str | os.PathLike[str], name: str, **settings: Any) -> RemotePlant:
        """A RemotePlant of participant ``name``, whose FMU (the same bytes as ``path``) is
        served by a plant host; settings as for :class:`FmuPlant`."""
        if self._prepared:
            raise BipformError(f"{name}: remote plants must be made before the run starts")
        if name in self._remote:
            raise BipformError(f"{name}: a remote plant of that name exists already")
        self._plant_hosts.setdefault(name, None)
        rp = RemotePlant(self, path, name, host=self._plant_hosts[name], **settings)
        self._remote[name] = rp
        return rp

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
        self._sizes = [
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
        self._enc_r = self.signer.float_stream(Kind.ETA, 0, 0, h0)
        self._enc_meas = [
            self.signer.float_stream(Kind.MEAS, 0, c.i, n)
            for c, n in zip(self._configs, self._meas_sizes, strict=True)
        ]
        self._u_in = [
            self.verifier.float_stream(Kind.U, c.i, c.i, sum(sz))
            for c, sz in zip(self._configs, self._sizes, strict=True)
        ]
        self.timeout = float(self._timeout if self._timeout is not None else setup.timeout)
        if self._link_policy is not None:
            self._configs = self._with_link_policy(self._configs, self._link_policy)
        for cfg in self._configs:
            for j, policy, t in cfg.link_policy:
                if t >= self.timeout:
                    raise BipformError(
                        f"link {j} -> {cfg.i}: link timeout {t:g} s ({policy}) must be shorter "
                        f"than the step timeout {self.timeout:g} s (the orchestrator's wait "
                        "for u(k) would end the run first)"
                    )
        join_timeout = self._join_timeout
        if join_timeout is None:
            external = self.agents_mode == "external" or self._agent_hosts or self._plant_hosts
            join_timeout = 300.0 if external else 60.0
        self.join_timeout = float(join_timeout)
        try:
            bad = sorted(set(self._agent_hosts) - set(self._slot))
            if bad:
                raise BipformError(f"agent_hosts: run {self.run_id} has no agent {bad[0]}")
            self._bind_plants()
            self.ring.control = tuple(
                sorted([c.i for c in self._configs] + [FMU_BASE + p for p in self._rp_by_index])
            )
            self._open()
            self._declare()
            self._start_beats()  # from the first JOIN on: agents count silence from there
            if self._external_groups() or self._remote:
                self._announce(self.join_timeout)
        except BaseException as exc:
            self._failed = f"start failed: {exc}"
            raise

    def _with_link_policy(
        self,
        configs: tuple[AgentConfig, ...],
        policy: Mapping[tuple[int, int], tuple[str, float]],
    ) -> tuple[AgentConfig, ...]:
        by_agent = {c.i: c for c in configs}
        for j, i in policy:
            c = by_agent.get(i)
            if c is None or j == 0 or j not in c.neighbours:
                raise BipformError(f"link_policy: run {self.run_id} has no agent link {j} -> {i}")
        return tuple(
            replace(
                c,
                link_policy=tuple(
                    (j, *policy[(j, c.i)]) for j in c.neighbours if (j, c.i) in policy
                ),
            )
            for c in configs
        )

    def _agent_inject_of(self, group: tuple[int, ...]) -> str | None:
        """The injection text of the agent process hosting ``group`` (None: off)."""
        ai = self._agent_inject
        if ai is None or isinstance(ai, str):
            return ai
        texts = {ai[i] if i in ai else ai.get(0) for i in group} - {None}
        if len(texts) > 1:
            raise BipformError(
                f"agent_inject: agents {', '.join(map(str, group))} share a process but have "
                "different injection specs"
            )
        return texts.pop() if texts else None

    def start(self, setup: RunSetup) -> None:
        if self._started:
            raise BipformError("ZenohTransport.start called twice")
        self.prepare(setup)
        try:
            if self._spawn_groups():
                self._spawn(self.join_timeout)
            self._wait_joined(self.join_timeout)
            self._control("start")
            self._started = True
            now = time.monotonic()
            for c in self._configs:
                self._seen[c.i] = max(self._seen.get(c.i, now), now)
        except BaseException as exc:
            self._failed = self._failed or f"start failed: {exc}"
            raise

    def _bind_plants(self) -> None:
        """Participant numbers of the remote plants: 0 the leader, i follower i."""
        numbers = {"leader": 0, **{c.name: c.i for c in self._configs}}
        for name in self._plant_hosts:
            if name not in numbers:
                raise BipformError(
                    f"plants: run {self.run_id} has no participant {name!r} "
                    f"(participants: {', '.join(numbers)})"
                )
            if name not in self._remote:
                raise BipformError(
                    f"plants: participant {name!r} is to be served by a plant host, but the "
                    "run's participant is local (make it with plant_factory / remote_plant)"
                )
        for name, rp in self._remote.items():
            rp.index = numbers[name]
            self._rp_by_index[rp.index] = rp

    def _open(self) -> None:
        # a client does not listen; a peer without -l / -c listens on a free loopback port
        auto = self._listen is None and self._config is None and self._mode != "client"
        for attempt in range(3):
            listen = [f"tcp/127.0.0.1:{free_port()}"] if auto else self._listen
            conf = make_zenoh_config(
                mode=self._mode,
                connect=self._connect,
                listen=listen,
                config_file=self._config,
                multicast_scouting=self._multicast,
            )
            try:
                self._session = zenoh.open(conf)
                break
            except Exception as exc:  # zenoh.ZError; a free port may have been taken since
                if not auto or attempt == 2:
                    raise BipformError(
                        f"cannot open the orchestrator's zenoh session (listen {listen}): {exc}"
                    ) from exc
        self.endpoints = list(listen or [])
        if self._agent_mode is None and self._mode == "client":
            self._agent_mode = "client"  # through a router: the agents are its clients too
        if self._agent_connect is not None:
            self._child_connect = list(self._agent_connect)
        elif self.endpoints:
            self._child_connect = [
                ep.replace("0.0.0.0", "127.0.0.1").replace("[::]", "[::1]") for ep in self.endpoints
            ]
        else:
            self._child_connect = list(self._connect)

    def _declare(self) -> None:
        s = self._session
        assert s is not None
        keys = self.keys
        block = zenoh.CongestionControl.BLOCK
        q = self._q
        for slot, cfg in enumerate(self._configs):
            self._keep.append(s.declare_subscriber(keys.u(cfg.i), self._u_callback(slot)))
        self._keep.append(
            s.liveliness().declare_subscriber(
                keys.all_alive_agents, token_callback(q, _EV_ALIVE), history=True
            )
        )
        self._pub_r = s.declare_publisher(keys.eta(0), congestion_control=block)
        self._pub_meas = [
            s.declare_publisher(keys.meas(c.i), congestion_control=block) for c in self._configs
        ]
        self._pub_ctl = s.declare_publisher(keys.control, congestion_control=block)
        self._keep += [self._pub_r, *self._pub_meas, self._pub_ctl]
        if self._inject is not None and self._inject.shapes_traffic:
            inj = self._injector = Injector(self._inject, "orchestrator")
            self._pub_r = InjectedPublisher(self._pub_r, keys.eta(0), inj)
            self._pub_meas = [
                InjectedPublisher(p, keys.meas(c.i), inj)
                for p, c in zip(self._pub_meas, self._configs, strict=True)
            ]
            self._pub_ctl = InjectedPublisher(self._pub_ctl, keys.control, inj)

        def on_query(query: zenoh.Query, put=q.put) -> None:
            put((_EV_QUERY, 0, query))

        self._keep.append(
            s.declare_queryable(keys.all_config, zenoh.handlers.Callback(on_query, indirect=False))
        )
        if self._remote:
            self._declare_plants(s, q)
        self._keep.append(s.liveliness().declare_token(keys.alive_orchestrator))

    def _declare_plants(self, s: zenoh.Session, q: queue.SimpleQueue) -> None:
        keys = self.keys
        block = zenoh.CongestionControl.BLOCK
        for p, rp in sorted(self._rp_by_index.items()):
            self._keep.append(
                s.declare_subscriber(keys.fmu_reply(p), queue_callback(q, _EV_PLANT, p))
            )
            rp.pub = s.declare_publisher(keys.fmu_call(p), congestion_control=block)
            self._keep.append(rp.pub)
        self._keep.append(
            s.liveliness().declare_subscriber(
                keys.all_alive_fmus, token_callback(q, _EV_PALIVE), history=True
            )
        )

        def on_query(query: zenoh.Query, put=q.put) -> None:
            put((_EV_PQUERY, 0, query))

        self._keep.append(
            s.declare_queryable(
                keys.plant_config, zenoh.handlers.Callback(on_query, indirect=False)
            )
        )

    def _chunks(self, ids: list[int]) -> list[tuple[int, ...]]:
        k = self.agents_per_process
        return [tuple(ids[n : n + k]) for n in range(0, len(ids), k)]

    def _groups(self) -> list[tuple[int, ...]]:
        return self._chunks([c.i for c in self._configs])

    def _external_groups(self) -> list[tuple[str | None, tuple[int, ...]]]:
        """(host, agent ids) of every agent process started by hand on another host."""
        out: list[tuple[str | None, tuple[int, ...]]] = []
        hosts: dict[str, list[int]] = {}
        rest: list[int] = []
        for c in self._configs:
            host = self._agent_hosts.get(c.i)
            if host is not None:
                hosts.setdefault(host, []).append(c.i)
            else:
                rest.append(c.i)
        for host, ids in hosts.items():
            out += [(host, g) for g in self._chunks(ids)]
        if self.agents_mode == "external":
            out += [(None, g) for g in self._chunks(rest)]
        return out

    def _spawn_groups(self) -> list[tuple[int, ...]]:
        if self.agents_mode == "external":
            return []
        return self._chunks([c.i for c in self._configs if c.i not in self._agent_hosts])

    def _connection_args(self) -> list[str]:
        args: list[str] = []
        for ep in self._child_connect:
            args += ["--connect", ep]
        if self._agent_mode is not None:
            args += ["--mode", self._agent_mode]
        conf = self._agent_config
        if conf is not None:
            for f in [conf] if isinstance(conf, (str, os.PathLike)) else conf:
                args += ["--config", str(f)]
        return args

    def _agent_args(
        self, group: tuple[int, ...], join_timeout: float, *, spawn: bool = True
    ) -> list[str]:
        args = ["--run", self.run_id, "--agent", ",".join(str(i) for i in group)]
        args += self._connection_args()
        if spawn:
            args += ["--join-timeout", f"{join_timeout:g}"]
        return args

    def _tmpdir(self) -> Path:
        if self._tmp is None:
            self._tmp = Path(tempfile.mkdtemp(prefix=f"bipform-{self.run_id}-"))
        return self._tmp

    def process_key(self, label: str) -> ProcessKey:
        """The key of the remote process ``label`` (``"agents/1,2"``, ``"plants/0,6"``)."""
        return ProcessKey(self.run_id, label, self.ring.process_secret(label))

    def _spawn(self, join_timeout: float) -> None:
        env = dict(os.environ)
        env.pop("BIPFORM_SECRET", None)  # keys go over a pipe, never the environment
        self._finalizer = weakref.finalize(self, _kill_children, self._children)
        for group in self._spawn_groups():
            rfd, wfd = os.pipe()
            try:
                # the key (< 200 B) fits the pipe's buffer: written whole before the child runs
                os.write(wfd, self.process_key(agents_label(group)).to_text().encode())
                os.close(wfd)
                wfd = -1
                argv = [
                    self._python,
                    "-m",
                    "bipform.agents.peer.main",
                    *self._agent_args(group, join_timeout),
                    "--key-fd",
                    str(rfd),
                ]
                # only what this transport was asked for: an inherited variable does not leak
                env[INJECT_ENV] = self._agent_inject_of(group) or "off"
                proc = subprocess.Popen(
                    argv,
                    stdin=subprocess.DEVNULL,
                    stdout=subprocess.PIPE,
                    stderr=subprocess.STDOUT,
                    env=dict(env),
                    close_fds=True,
                    pass_fds=(rfd,),
                )
            finally:
                os.close(rfd)
                if wfd >= 0:
                    os.close(wfd)
            self._children.append(_Child(group, proc))
            self.commands.append(shlex.join(argv))

    def _announce(self, join_timeout: float) -> None:
        """Write one key file per process on another host (its own secret only, never the
        run's); print the command of every such process."""
        base = self._key_file or (self._tmpdir() / "run.key")
        self.key_file = base

        def write_key(label: str) -> Path:
            tail = label.replace("/", "-")
            path = base.with_name(f"{base.stem}.{tail}{base.suffix or '.key'}")
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
            with os.fdopen(fd, "w") as f:
                f.write(self.process_key(label).to_text())
            self.key_files[label] = path
            return path

        printing = self._on_command is None

        def say(text: str) -> None:
            print(text, file=sys.stderr, flush=True)

        emit = self._on_command or say
        lines: list[tuple[str | None, str]] = []
        for host, group in self._external_groups():
            argv = [*self._agent_command, *self._agent_args(group, join_timeout, spawn=False)]
            if host is not None:
                argv += ["--host-name", host]
            text = self._agent_inject_of(group)
            if text is not None and InjectSpec.parse(text) is not None:
                argv += ["--inject", text]
            path = write_key(agents_label(group))
            lines.append((host, shlex.join([*argv, "--key-file", str(path)])))
        by_host: dict[str, list[RemotePlant]] = {}
        for rp in sorted(self._remote.values(), key=lambda r: r.index or 0):
            # plants without a host: one plant-host process each
            by_host.setdefault(rp.host if rp.host is not None else "\0" + rp.name, []).append(rp)
        for host, rps in by_host.items():
            argv = [*self._plant_command, "--run", self.run_id]
            for rp in rps:
                argv += ["--participant", rp.name, "--fmu", str(rp.path)]
            argv += self._connection_args()
            label = None if host.startswith("\0") else host
            if label is not None:
                argv += ["--host-name", label]
            path = write_key(plants_label(rp.index or 0 for rp in rps))
            lines.append((label, shlex.join([*argv, "--key-file", str(path)])))
        if printing:
            say(
                f"bipform: run {self.run_id}: start these on the other hosts (each with its "
                "own key file: copy it there, mode 0600; it holds that process's key only):"
            )
            loop = [ep for ep in self._child_connect if _is_loopback(ep)]
            if loop and any(h is not None for h, _ in lines):
                say(
                    f"# note: they connect to {', '.join(loop)}, which other hosts cannot "
                    "reach: give --agent-connect ENDPOINT (this host's address) or -l with it"
                )
        last: object = object()
        for host, line in sorted(lines, key=lambda hl: (hl[0] is None, hl[0] or "")):
            if printing and host != last:
                say(f"# host {host}" if host is not None else "# any host")
                last = host
            self.commands.append(line)
            self.host_commands.append((host, line))
            emit(line)

    def _wait_joined(self, join_timeout: float) -> None:
        ids = [c.i for c in self._configs]
        deadline = time.monotonic() + join_timeout
        next_probe = time.monotonic()
        next_poll = next_probe + _POLL_PERIOD
        while not (self._ready.issuperset(ids) and self._alive.issuperset(ids)):
            now = time.monotonic()
            if now >= deadline:
                missing = [i for i in ids if i not in self._ready or i not in self._alive]
                detail = "; ".join(self._join_state(i) for i in missing[:8])
                if len(missing) > 8:
                    detail += f"; ... ({len(missing) - 8} more)"
                refused = [i for i in missing if i in self._refused]
                if refused:
                    raise ProtocolError(
                        "; ".join(self._refused[i] for i in refused)
                        + f" (run {self.run_id}: {len(missing)} of {len(ids)} agents did not "
                        f"join within {join_timeout:g} s: {detail})"
                    )
                raise TransportTimeout(
                    f"run {self.run_id}: {len(missing)} of {len(ids)} agents did not join "
                    f"within {join_timeout:g} s: {detail}",
                    agent=missing[0],
                    step=None,
                    link=self.keys.config(missing[0]),
                )
            if now >= next_probe:
                self._control("probe")
                next_probe = now + _PROBE_PERIOD
            if now >= next_poll:
                self._check_children(None)
                next_poll = now + _POLL_PERIOD
            try:
                ev = self._q.get(timeout=max(min(next_probe, deadline, next_poll) - now, 0.0))
            except queue.Empty:
                continue
            self._handle_idle(ev, None)

    def _host_of(self, i: int) -> str:
        """`` on host H (pid N)`` for a joined agent, else the host it was placed on."""
        info = self._joined.get(i)
        if info is not None and info.get("host"):
            pid = info.get("pid")
            return f" on host {info['host']}" + (f" (pid {pid})" if pid else "")
        host = self._agent_hosts.get(i)
        return f" (placed on host {host})" if host is not None else ""

    def _join_state(self, i: int) -> str:
        if i in self._refused and i not in self._joined:
            return f"agent {i}{self._host_of(i)} was refused ({self._refused[i]})"
        if i not in self._joined:
            return f"agent {i}{self._host_of(i)} never asked for its configuration"
        if i not in self._alive:
            return f"agent {i} configured but its liveliness token is not seen"
        return f"agent {i} configured but not ready (waiting for its in-neighbours' eta(0))"

    # -- events ------------------------------------------------------------------------------
    def _handle_idle(self, ev: tuple[int, int, Any], step: int | None) -> None:
        """Events outside the U collection of a step (join, stats, between steps)."""
        tag, val, data = ev
        if tag == _EV_QUERY:
            self._answer(data)
        elif tag == _EV_ALIVE:
            self._on_alive(val, data, step)
        elif tag == _EV_U:
            self._on_u(val, data, step)
        elif tag == _EV_PQUERY:
            self._answer_plants(data)
        elif tag == _EV_PALIVE:
            self._on_plant_alive(val, data, step)
        elif tag == _EV_PLANT:
            # a reply nobody waits for (late, replayed, forged): verified and counted
            n = self._rp_by_index[val].calls if val in self._rp_by_index else 0
            self.verifier.verify(
                data, kinds=_PLANT_REPLIES, sender=val, subject=val, min_k=n + 1, max_k=n
            )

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
                    f"{self._child_note(i)}"
                )

    def _drain_errors(self, seconds: float) -> None:
        """Read what is queued for up to ``seconds``; an ERROR message raises PeerError."""
        deadline = time.monotonic() + seconds
        while (left := deadline - time.monotonic()) > 0:
            try:
                tag, val, data = self._q.get(timeout=left)
            except queue.Empty:
                return
            if tag == _EV_U and len(data) > 6 and data[5] == Kind.ERROR:
                self._on_u(val, data, None)
            elif tag in _QUERIES:
                data.drop()

    def _child_note(self, i: int) -> str:
        for c in self._children:
            if i in c.agents:
                rc = c.proc.poll()
                state = "running" if rc is None else f"exited with status {rc}"
                tail = c.tail()
                return f"; its process {c.proc.pid} {state}" + (f": {tail}" if tail else "")
        return ""

    def _answer(self, query: zenoh.Query) -> None:
        try:
            key = str(query.key_expr)
            i = self.keys.agent_of(key)
            payload = query.payload.to_bytes() if query.payload is not None else b""
            if i is None or i not in self._slot:
                query.reply_err(
                    f"run {self.run_id} has no agent {key.rsplit('/', 1)[-1]} "
                    f"(agents {', '.join(str(c.i) for c in self._configs)})"
                )
                return
            try:
                check_version(payload, peer=f"agent {i}", me="orchestrator")
            except ProtocolError as exc:
                # refuse (the peer learns both versions) and count; an unauthenticated
                # message must not end the run: the join timeout names the refusal
                query.reply_err(str(exc))
                self._refused[i] = str(exc)
                self.verifier.rejected["version"] = self.verifier.rejected.get("version", 0) + 1
                return
            label = _claimed_process(payload)
            try:
                role, ids = parse_process_label(label or "")
            except ValueError:
                role, ids = "", frozenset()
            if role != "agents" or i not in ids:
                self._count("bad_mac")
                self.forged_joins += 1
                query.reply_err(
                    f"join of agent {i} rejected (no key of a process hosting agent {i}: "
                    f"process {label!r})"
                )
                return
            ring = self.ring.join_ring(label)  # type: ignore[arg-type]
            verifier = Verifier(ring, self.run_id, me=0, role="orchestrator")
            msg = verifier.verify(payload, kinds=Kind.JOIN, sender=i, subject=i)
            signer = Signer(ring, self.run_id)
            if msg is None or msg.obj is None:
                self._count(verifier.last_reason or "malformed")
                self.forged_joins += 1
                text = f"join of agent {i} rejected ({verifier.last_reason})"
                # signed with the key of the process the JOIN claims: only that process
                # can take the refusal as the orchestrator's
                query.reply_err(signer.json(Kind.CONFIG, 0, i, 0, {"error": text}))
                return
            self.verifier.accepted += 1
            cfg = self._configs[self._slot[i]]
            self._joined[i] = msg.obj
            sealed = seal_keys(
                self.ring.process_secret(label),  # type: ignore[arg-type]
                self.run_id,
                i,
                self.ring.agent_keys(i),
                out={i: self.ring.out.get(i, ())},
            )
            reply = signer.json(
                Kind.CONFIG,
                0,
                i,
                0,
                {
                    "config": cfg.to_json(),
                    "run": self.run_id,
                    "protocol": VERSION,
                    "timeout": self.timeout,
                    "keys": sealed,
                },
            )
            query.reply(query.key_expr, reply)
        finally:
            query.drop()

    def _count(self, reason: str) -> None:
        """Count a message dropped by a verifier other than :attr:`verifier`."""
        self.verifier.rejected[reason] = self.verifier.rejected.get(reason, 0) + 1

    def _on_u(self, slot: int, data: bytes, step: int | None) -> None:
        """Verify one message on agent ``slot``'s u key that is not an awaited U (see
        :meth:`_on_step_u`): READY, STATS, ERROR are acted on, a late or repeated U counted."""
        cfg = self._configs[slot]
        i = cfg.i
        kind = data[5] if len(data) > 6 else 0
        v = self.verifier
        if kind == Kind.U:
            if step is None:
                v.verify(data, kinds=Kind.U, sender=i, subject=i, min_k=self._k, max_k=self._k - 1)
            else:
                n = sum(self._sizes[slot])
                v.verify(
                    data, kinds=Kind.U, sender=i, subject=i, min_k=step, max_k=step, n_floats=n
                )
            return
        if kind == Kind.BEAT:
            if v.verify(data, kinds=Kind.BEAT, sender=i, subject=i) is not None:
                self._seen[i] = time.monotonic()
            return
        if kind == Kind.READY:
            msg = v.verify(data, kinds=Kind.READY, sender=i, subject=i)
            if msg is not None:
                self._ready.add(i)
                self._seen[i] = time.monotonic()
            return
        if kind == Kind.STATS:
            msg = v.verify(data, kinds=Kind.STATS, sender=i, subject=i)
            if msg is not None and msg.obj is not None:
                for a, counts in msg.obj.get("agents", {}).items():
                    self._agent_stats[str(a)] = counts
                self._agent_stats.setdefault("_processes", {})[str(i)] = msg.obj.get("process")
                self._stats_seen.update(int(a) for a in msg.obj.get("agents", {}))
                links = msg.obj.get("links")
                if isinstance(links, dict):
                    for a, per in links.items():
                        if isinstance(per, dict):
                            self._links[int(a)] = {int(j): r for j, r in per.items()}
                if isinstance(msg.obj.get("inject"), dict):
                    self._inject_reports[str(i)] = msg.obj["inject"]
                if isinstance(msg.obj.get("direct_from"), int):
                    self._direct_from[str(i)] = msg.obj["direct_from"]
                if isinstance(msg.obj.get("forged_replies"), int):
                    self._forged_replies[str(i)] = msg.obj["forged_replies"]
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
        for c in self._children:
            rc = c.proc.poll()
            if rc is not None:
                where = (
                    f"during step {step}"
                    if step is not None
                    else (f"after step {self._k - 1}" if self._started else "while joining")
                )
                names = ", ".join(f"{i} ({self._configs[self._slot[i]].name})" for i in c.agents)
                tail = c.tail()
                raise PeerError(
                    f"agent process of agent {names} (pid {c.proc.pid}) exited with status "
                    f"{rc} {where}" + (f": {tail}" if tail else ""),
                )

    def _control(self, cmd: str, **extra: Any) -> int:
        with self._ctl_lock:  # the beat thread puts CONTROL too: one sequence
            self._ctl_seq += 1
            seq = self._ctl_seq
            self._pub_ctl.put(self.signer.json(Kind.CONTROL, 0, 0, seq, {"cmd": cmd, **extra}))
        return seq

    def _start_beats(self) -> None:
        """Signed liveness of the orchestrator: CONTROL beat every _BEAT_PERIOD from the
        moment agents can join until close (an agent that hears no signed message for its
        alive timeout stops, whatever the liveliness token says; the orchestrator may be busy
        elsewhere meanwhile, e.g. waiting for a plant host)."""
        stop = self._beats_stop

        def run() -> None:
            while not stop.wait(_BEAT_PERIOD):
                try:
                    self._control("beat")
                except Exception:  # noqa: BLE001 - the session is closing
                    return

        self._beats = threading.Thread(target=run, name="bipform-beats", daemon=True)
        self._beats.start()

    def _stop_beats(self) -> None:
        self._beats_stop.set()
        if self._beats is not None:
            self._beats.join(2.0)
            self._beats = None

    def _check_silent(self, k: int, replies: list[AgentReply | None]) -> None:
        """Fail step k when an agent whose U(k) is missing sent no signed message for
        :attr:`alive_timeout` (its liveliness token may be anyone's); nothing to do when the
        step timeout is no longer (it ends the wait first, naming the missing u)."""
        if self.alive_timeout >= self.timeout:
            return
        now = time.monotonic()
        for c, rep in zip(self._configs, replies, strict=True):
            if rep is not None:
                continue
            seen = self._seen.get(c.i)
            if seen is not None and now - seen > self.alive_timeout:
                token = (
                    f"its liveliness token {self.keys.alive_agent(c.i)} is still present: "
                    "someone else declares it (a forged token)"
                    if c.i in self._alive
                    else "its liveliness token is gone too"
                )
                self._drain_errors(0.2)
                raise PeerError(
                    f"agent {c.i} ({c.name}){self._host_of(c.i)} silent during step {k} of run "
                    f"{self.run_id}: no signed message for {now - seen:.1f} s ({token})"
                    f"{self._child_note(c.i)}"
                )

    # -- plant hosts -------------------------------------------------------------------------
    def _plant_text(self, rp: RemotePlant) -> str:
        host = rp.host if rp.host is not None else "?"
        pid = f" (pid {rp.pid})" if rp.pid else ""
        return f"plant host {host}{pid} serving {rp.name} (participant {rp.index})"

    def _answer_plants(self, query: zenoh.Query) -> None:
        """A plant host asks for its participants (signed PLANT_JOIN -> PLANT_CONFIG)."""
        try:
            payload = query.payload.to_bytes() if query.payload is not None else b""
            try:
                check_version(payload, peer="plant host", me="orchestrator")
            except ProtocolError as exc:
                query.reply_err(str(exc))
                return
            label = _claimed_process(payload)
            try:
                role, served = parse_process_label(label or "")
            except ValueError:
                role, served = "", frozenset()
            if role != "plants":
                self._count("bad_mac")
                query.reply_err(f"plant host join rejected (no plant host key: {label!r})")
                return
            ring = self.ring.join_ring(label)  # type: ignore[arg-type]
            verifier = Verifier(ring, self.run_id, me=0, role="orchestrator")
            msg = verifier.verify(payload, kinds=Kind.PLANT_JOIN, sender=0, subject=0)
            if msg is None or msg.obj is None:
                self._count(verifier.last_reason or "malformed")
                query.reply_err(f"plant host join rejected ({verifier.last_reason})")
                return
            self.verifier.accepted += 1
            asked = msg.obj.get("participants")
            host = str(msg.obj.get("host") or "?")
            if not isinstance(asked, dict) or not asked:
                refusal = {"error": "plant host join: no participants"}
                query.reply_err(Signer(ring, self.run_id).json(Kind.PLANT_CONFIG, 0, 0, 0, refusal))
                return
            problems = []
            plants = {}
            for name, info in asked.items():
                rp = self._remote.get(name)
                if rp is None:
                    served = ", ".join(self._remote) or "none"
                    problems.append(
                        f"run {self.run_id} has no remote plant {name!r} (remote plants: {served})"
                    )
                    continue
                info = info if isinstance(info, dict) else {}
                sha = info.get("sha256")
                if sha != rp.sha256:
                    rp.refusal = (
                        f"{name}: the FMU on plant host {host} ({info.get('fmu')}) has SHA-256 "
                        f"{sha}, the orchestrator's {rp.path} has {rp.sha256}: both hosts "
                        "need the same FMU file"
                    )
                    problems.append(rp.refusal)
                    continue
                if rp.setup_done and not rp.ended:
                    problems.append(f"{name}: already served by {self._plant_text(rp)}")
                    continue
                if rp.index not in served:
                    problems.append(
                        f"{name}: the key of plant host process {label!r} does not cover "
                        f"participant {rp.index}"
                    )
                    continue
                plants[name] = {"index": rp.index, **rp.settings}
            if problems:
                # signed with the host's join key: the host can tell it from a forgery
                refusal = {"error": "; ".join(problems)}
                query.reply_err(Signer(ring, self.run_id).json(Kind.PLANT_CONFIG, 0, 0, 0, refusal))
                return
            for name in plants:
                rp = self._remote[name]
                rp.host = host
                rp.pid = msg.obj.get("pid")
                rp.joined = True
            keys = {}
            for name in plants:
                pi = self._remote[name].index
                keys[f"fmu/{pi}"] = self.ring.key(f"fmu/{pi}")
            reply = Signer(ring, self.run_id).json(
                Kind.PLANT_CONFIG,
                0,
                0,
                0,
                {
                    "plants": plants,
                    "run": self.run_id,
                    "protocol": VERSION,
                    "timeout": self.timeout,
                    "keys": seal_keys(
                        self.ring.process_secret(label),  # type: ignore[arg-type]
                        self.run_id,
                        0,
                        {c: k for c, k in keys.items() if k is not None},
                    ),
                },
            )
            query.reply(query.key_expr, reply)
        finally:
            query.drop()

    def _on_plant_alive(self, present: int, key: str, step: int | None) -> None:
        p = self.keys.participant_of(key)
        rp = self._rp_by_index.get(p) if p is not None else None
        if rp is None:
            return
        if present:
            self._plant_alive.add(p)  # type: ignore[arg-type]
            return
        self._plant_alive.discard(p)  # type: ignore[arg-type]
        if rp.setup_done and not rp.ended and not self._closed:
            rp.failed = True
            k = rp.step if step is None else step
            raise self._plant_failed(
                rp, f"{self._plant_text(rp)} left at step {k} (liveliness token {key} lost)", k
            )

    def _plant_failed(self, rp: RemotePlant, text: str, k: int | None) -> ParticipantError:
        self._failed = self._failed or text
        return ParticipantError(text, participant=rp.name, step=k)

    def plant_setup(self, rp: RemotePlant) -> None:
        """RemotePlant.setup(): wait for its host, then instantiate and initialise the FMU."""
        if not self._prepared or self._session is None:
            raise BipformError(f"{rp.name}: remote plant set up before the transport is prepared")
        deadline = time.monotonic() + self.join_timeout
        p = rp.index
        while not (rp.joined and p in self._plant_alive):
            left = deadline - time.monotonic()
            if left <= 0:
                if rp.joined:
                    state = f"{self._plant_text(rp)} joined but its liveliness token is not seen"
                elif rp.refusal:
                    state = f"a plant host was refused: {rp.refusal}"
                else:
                    state = "no plant host asked for it"
                where = f" (placed on host {rp.host})" if rp.host is not None else ""
                raise self._plant_failed(
                    rp,
                    f"participant {rp.name}{where}: no plant host within "
                    f"{self.join_timeout:g} s: {state}",
                    0,
                )
            try:
                ev = self._q.get(timeout=min(left, _POLL_PERIOD))
            except queue.Empty:
                continue
            self._handle_idle(ev, None)
        info = self.plant_call(rp, Kind.PLANT_INIT, 0, None, what="instantiate")
        assert isinstance(info, dict)
        rp.setup_done = True
        if info.get("sha256") not in (None, rp.sha256):
            raise self._plant_failed(
                rp, f"{self._plant_text(rp)}: instantiated an FMU with another SHA-256", 0
            )

    def plant_call(
        self,
        rp: RemotePlant,
        kind: Kind,
        step: int,
        u: np.ndarray | None,
        *,
        what: str,
        timeout: float | None = None,
    ) -> np.ndarray | dict[str, Any]:
        """One call on rp's FMU and its reply: VALUES (an array) or INFO (a dict)."""
        if self._session is None or self._closed:
            raise self._plant_failed(
                rp, f"{rp.name}: {what} at step {step}: transport closed", step
            )
        if rp.failed:
            raise ParticipantError(
                f"{self._plant_text(rp)}: {what} at step {step}: the plant failed before",
                participant=rp.name,
                step=step,
            )
        p = rp.index
        assert p is not None and rp.pub is not None
        rp.calls += 1
        n = rp.calls
        if kind in (Kind.PLANT_INIT, Kind.PLANT_END):
            obj: dict[str, Any] = {"step": int(step)}
            if kind == Kind.PLANT_END:
                obj["reason"] = self._failed or "run complete"
            data = self.signer.json(kind, 0, p, n, obj)
            want = None
        else:
            data = self.signer.floats(kind, 0, p, n, np.array([float(step)]), u)
            want = rp.ny if kind == Kind.PLANT_OUT else rp.ny + rp.nx
        rp.pub.put(data)
        limit = self.timeout if timeout is None else timeout
        deadline = time.monotonic() + limit
        v = self.verifier
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                rp.failed = True
                alive = "seen" if p in self._plant_alive else "lost"
                raise self._plant_failed(
                    rp,
                    f"step {step}: no reply from {self._plant_text(rp)} to {what} within "
                    f"{limit:g} s (its liveliness token: {alive}; link down or host stalled?)",
                    step,
                )
            try:
                ev = self._q.get(timeout=min(left, _POLL_PERIOD))
            except queue.Empty:
                continue
            tag, val, payload = ev
            if tag != _EV_PLANT or val != p:
                self._handle_idle(ev, None if kind == Kind.PLANT_INIT else step)
                continue
            msg = v.verify(
                payload, kinds=_PLANT_REPLIES, sender=p, subject=p, min_k=n, max_k=n, n_floats=want
            )
            if msg is None:
                continue
            if msg.kind == Kind.PLANT_ERROR:
                rp.failed = True
                o = msg.obj or {}
                k = o.get("step", step)
                raise self._plant_failed(
                    rp,
                    f"step {k}: {what} failed on {self._plant_text(rp)}: {o.get('error')}",
                    k if isinstance(k, int) else step,
                )
            if msg.kind == Kind.PLANT_INFO:
                if want is not None:  # a float call answered with INFO: not this protocol
                    continue
                return dict(msg.obj or {})
            if want is None:
                continue
            assert msg.values is not None
            return msg.values.copy()

    def plant_end(self, rp: RemotePlant) -> None:
        """Terminate rp's FMU on its host (bounded wait; errors are not raised)."""
        if rp.ended:
            return
        rp.ended = True
        if not rp.setup_done or rp.failed or self._session is None:
            return
        try:
            rp.end_info = self.plant_call(  # type: ignore[assignment]
                rp, Kind.PLANT_END, rp.step, None, what="terminate", timeout=min(self.timeout, 5.0)
            )
        except BipformError:
            pass
        finally:
            rp.ended = True

    def _end_plants(self) -> None:
        for rp in self._remote.values():
            self.plant_end(rp)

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
        try:
            return self._exchange(k, r, meas, meanwhile)
        except BaseException as exc:
            self._failed = self._failed or f"step {k}: {exc}"
            raise

    def _u_callback(self, slot: int) -> zenoh.handlers.Callback:
        """Agent ``slot``'s u key. While a step is collected, a message that says it is U of
        that step is gathered without waking the worker, which is woken once when every
        agent has sent one; the worker verifies them all (a forged or wrong one is counted
        and waited past). Everything else goes onto the queue."""
        put = self._q.put
        lock = self._ulock
        seen = self._useen
        n = len(self._configs)
        U = int(Kind.U)

        def on_sample(sample: zenoh.Sample) -> None:
            data = sample.payload.to_bytes()
            with lock:
                kb = self._collect_k
                if kb is not None and len(data) > 24 and data[5] == U and data[16:24] == kb:
                    self._ubuf.append((slot, data))
                    if slot not in seen:
                        seen.add(slot)
                        if len(seen) == n:
                            put((_EV_UWAKE, 0, None))
                    return
            put((_EV_U, slot, data))

        return zenoh.handlers.Callback(on_sample, indirect=False)

    def _take_u(self, k: int | None) -> list[tuple[int, bytes]]:
        """The gathered U messages; ``k``: collect step k's from now on (None: stop)."""
        with self._ulock:
            buf, self._ubuf = self._ubuf, []
            if k is None:
                self._collect_k = None
            elif self._collect_k is None:
                self._collect_k = _K_PACK(k)
                self._useen.clear()
        return buf

    def _exchange(
        self,
        k: int,
        r: np.ndarray,
        meas: Sequence[np.ndarray | None],
        meanwhile: Callable[[], None] | None,
    ) -> list[AgentReply]:
        assert self._enc_r is not None
        self._take_u(k)
        try:
            self._pub_r.put(self._enc_r.encode(k, r))
            for pub, enc, cfg, mi in zip(
                self._pub_meas, self._enc_meas, self._configs, meas, strict=True
            ):
                pub.put(
                    self.signer.floats(Kind.MEAS, 0, cfg.i, k, mi)
                    if mi is None
                    else enc.encode(k, mi)
                )
            if meanwhile is not None:
                meanwhile()
            replies: list[AgentReply | None] = [None] * len(self._configs)
            missing = len(replies)
            deadline = time.monotonic() + self.timeout
            next_check = time.monotonic() + _POLL_PERIOD
            get = self._q.get
            while missing:
                now = time.monotonic()
                try:
                    ev = get(timeout=max(min(deadline - now, _POLL_PERIOD), 0.0))
                except queue.Empty:
                    for slot, data in self._take_u(k):
                        missing -= self._on_step_u(slot, data, k, replies)
                    if not missing:
                        break
                    self._check_children(k)
                    self._check_silent(k, replies)
                    if time.monotonic() >= deadline:
                        self._timeout_error(k, replies)
                    continue
                tag, val, data = ev
                if tag == _EV_U:
                    missing -= self._on_step_u(val, data, k, replies)
                elif tag != _EV_UWAKE:
                    self._handle_idle(ev, k)
                if now >= next_check:  # beats keep the queue busy: check anyway
                    next_check = now + _POLL_PERIOD
                    self._check_silent(k, replies)
                for slot, data in self._take_u(k):
                    missing -= self._on_step_u(slot, data, k, replies)
        finally:
            late = self._take_u(None)
        for slot, data in late:  # duplicates that came in meanwhile: verified and counted
            self._on_step_u(slot, data, k, replies)
        self._k = k + 1
        return replies  # type: ignore[return-value]

    def _on_step_u(self, slot: int, data: bytes, k: int, replies: list[AgentReply | None]) -> int:
        """One message on agent ``slot``'s u key during step k; 1 when it is the awaited U(k)."""
        if replies[slot] is not None or data[5:6] != _U_KIND:
            self._on_u(slot, data, k)  # a duplicate is counted; READY, ERROR, ...
            return 0
        got = self._u_in[slot].verify(data, k, k)
        if got is None:
            return 0
        self._seen[self._configs[slot].i] = time.monotonic()
        vals = got[1]
        m, h, n = self._sizes[slot]
        replies[slot] = AgentReply(
            vals[:m].copy(), vals[m : m + h].copy(), vals[m + h :].copy() if n else None
        )
        return 1

    def _timeout_error(self, k: int, replies: list[AgentReply | None]) -> None:
        missing = [c for c, rep in zip(self._configs, replies, strict=True) if rep is None]
        first = missing[0]
        others = ", ".join(str(c.i) for c in missing[1:])
        gone = [c.i for c in missing if c.i not in self._alive]
        note = f"; liveliness lost: agents {gone}" if gone else ""
        raise TransportTimeout(
            f"step {k}: no u_{first.i}({k}) from agent {first.i} ({first.name})"
            f"{self._host_of(first.i)} on {self.keys.u(first.i)} within {self.timeout:g} s"
            + (f" (also missing: agents {others})" if others else "")
            + note,
            agent=first.i,
            step=k,
            link=self.keys.u(first.i),
        )

    # -- stats / close -----------------------------------------------------------------------
    def _collect_stats(self, wait: float) -> None:
        ids = {c.i for c in self._configs}
        self._stats_seen = set()
        self._stats_k = self._k
        self._control("stats")
        deadline = time.monotonic() + wait
        while not self._stats_seen.issuperset(ids & self._alive):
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
                self._answer(data)
            elif tag == _EV_PQUERY:
                self._answer_plants(data)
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
        agents = {a: c for a, c in self._agent_stats.items() if not a.startswith("_")}
        rejected: dict[str, int] = {}
        v = getattr(self, "verifier", None)
        own = v.counts() if v is not None else {}
        receivers = [
            own,
            *agents.values(),
            *[p for p in self._agent_stats.get("_processes", {}).values() if p],
        ]
        accepted = 0
        repeats = 0
        for c in receivers:
            accepted += int(c.get("accepted", 0))
            repeats += int(c.get("repeats", 0))
            for reason, n in c.get("rejected", {}).items():
                rejected[reason] = rejected.get(reason, 0) + int(n)
        out = {
            "transport": self.name,
            "protocol": VERSION,
            "run_id": self.run_id or None,
            "steps": self._k,
            "accepted": accepted,
            "repeats": repeats,
            "rejected": rejected,
            "orchestrator": own,
            "agents": agents,
            "processes": {a: p for a, p in self._agent_stats.get("_processes", {}).items() if p},
            "plants": {
                name: {
                    "participant": rp.index,
                    "host": rp.host,
                    "pid": rp.pid,
                    "sha256": rp.sha256,
                    "calls": rp.calls,
                }
                for name, rp in self._remote.items()
            },
            "agents_mode": self.agents_mode,
            "agents_per_process": self.agents_per_process,
            "endpoints": list(self.endpoints),
        }
        links = self._link_stats()
        if links:
            out["links"] = links
            out["held"] = sum(int(v["held"]) for v in links.values())
        inject = dict(self._inject_reports)
        if self._inject is not None:
            own_inj: dict[str, Any] = {"spec": self._inject.text()}
            if self._injector is not None:
                own_inj.update(self._injector.counts)
            inject = {"orchestrator": own_inj, **inject}
        if inject:
            out["inject"] = inject
        out["direct_from"] = dict(self._direct_from)
        if self.forged_joins:
            out["forged_joins"] = self.forged_joins
        if self._forged_replies:
            out["forged_replies"] = dict(self._forged_replies)
        return out

    def _link_stats(self) -> dict[str, Any]:
        """Every agent link with a policy: what it is and, from the agents' STATS, how many
        steps (which, and the step of the eta_j used instead) it held."""
        out: dict[str, Any] = {}
        for cfg in self._configs:
            rep = self._links.get(cfg.i, {})
            for j, policy, t in cfg.link_policy:
                got = rep.get(j)
                r: dict[str, Any] = got if isinstance(got, dict) else {}
                steps = [int(k) for k in r.get("steps", [])]
                out[f"{j}->{cfg.i}"] = {
                    "from": j,
                    "to": cfg.i,
                    "key": self.keys.eta(j),
                    "on_timeout": policy,
                    "timeout": t,
                    "held": int(r.get("held", len(steps))),
                    "steps": steps,
                    "used": [int(k) for k in r.get("used", [])],
                    "reported": j in rep,
                }
        return out

    def close(self) -> None:
        if self._closed:
            return
        self._stop_beats()
        try:
            if self._session is not None:
                if self._started and self._failed is None and self._stats_k != self._k:
                    try:
                        self._collect_stats(min(self.timeout, 5.0))
                    except BipformError:
                        pass
                self._end_plants()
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
            _kill_children(self._children)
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
            if self._finalizer is not None:
                self._finalizer.detach()
            if self._tmp is not None:
                shutil.rmtree(self._tmp, ignore_errors=True)

    def _reap(self) -> None:
        """Wait ``grace`` s for children (or external agents' tokens), then terminate."""
        deadline = time.monotonic() + self._grace
        for c in self._children:
            try:
                c.proc.wait(timeout=max(deadline - time.monotonic(), 0.0))
            except subprocess.TimeoutExpired:
                pass
        alive = [c for c in self._children if c.proc.poll() is None]
        for c in alive:
            c.proc.terminate()
        for c in alive:
            try:
                c.proc.wait(timeout=2.0)
            except subprocess.TimeoutExpired:
                c.proc.kill()
        if not self._children and self._session is not None:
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


def _claimed_process(data: bytes) -> str | None:
    """The ``"process"`` a JOIN (or PLANT_JOIN) claims, read before it is verified: it says
    which process's join key verifies it."""
    if len(data) < HEADER_SIZE:
        return None
    (plen,) = struct.unpack_from("<I", data, 32)
    try:
        obj = json.loads(data[HEADER_SIZE : HEADER_SIZE + plen].decode("utf-8"))
    except (UnicodeDecodeError, ValueError):
        return None
    if not isinstance(obj, dict) or not isinstance(obj.get("process"), str):
        return None
    return str(obj["process"])


def _is_loopback(endpoint: str) -> bool:
    host = endpoint.split("/", 1)[-1].rsplit(":", 1)[0]
    return host in ("127.0.0.1", "localhost", "[::1]") or host.startswith("127.")
