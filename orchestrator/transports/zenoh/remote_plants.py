"""The orchestrator's side of remote plants: FMUs stepped by a plant host over Zenoh.

:class:`PlantDesk` serves the :class:`~bipform.orchestrator.plants.host.RemotePlant` objects of
one run (specs/protocol.md section 11). A RemotePlant's setup() waits (bounded by the join
timeout) for a plant host to ask ``config/plants`` (PLANT_JOIN signed with the join key of
the ``plants/<p>,...`` process it claims, answered with PLANT_CONFIG signed with that key and
carrying the keys of its participants' ``fmu/<p>`` channels sealed for that process, when its
FMUs have the orchestrator's SHA-256 and its key covers them; refusals are signed the same
way, so an outsider cannot end a host's join) and for its liveliness token
``alive/fmu/<p>``, then sends PLANT_INIT; each call afterwards is one request on
``fmu/<p>/call`` and one reply on ``fmu/<p>/reply`` (bounded by the step timeout). A
PLANT_ERROR reply raises ParticipantError with the FMU's own message, the host and the step;
a missing reply or a lost token raises ParticipantError naming the host, the participant and
the step. While it waits, every other event goes to the transport (``core.handle_idle``), so
agents' configuration queries are answered as usual. :meth:`PlantDesk.end_all` ends them
with PLANT_END.
"""

from __future__ import annotations

import os
import queue
import time
from typing import Any, Protocol

import numpy as np
import zenoh

from ....agents.peer.keyring import RunKeyRing
from ....agents.peer.keys import RunKeys
from ....agents.peer.sealing import seal_keys
from ....agents.peer.session import queue_callback, token_callback
from ....agents.peer.wire import VERSION, Kind, Signer, Verifier, check_version
from ....errors import BipformError, ParticipantError, ProtocolError
from ...plants.host import RemotePlant
from .join import claimed_process

__all__ = ["EV_PALIVE", "EV_PLANT", "EV_PQUERY", "PlantDesk"]

EV_PLANT = 4  # a reply on fmu/<p>/reply: (EV_PLANT, p, bytes)
EV_PALIVE = 5  # a plant host's token: (EV_PALIVE, 1 | 0, key)
EV_PQUERY = 6  # a PLANT_JOIN query: (EV_PQUERY, 0, zenoh.Query)
_PLANT_REPLIES = frozenset({Kind.PLANT_VALUES, Kind.PLANT_INFO, Kind.PLANT_ERROR})
_POLL_PERIOD = 0.25


class _Core(Protocol):
    """What the desk needs of the transport."""

    keys: RunKeys
    ring: RunKeyRing
    signer: Signer
    verifier: Verifier
    timeout: float
    join_timeout: float

    @property
    def q(self) -> queue.SimpleQueue: ...

    @property
    def is_open(self) -> bool: ...

    @property
    def failed_reason(self) -> str | None: ...

    def fail(self, reason: str) -> None: ...

    def handle_idle(self, ev: tuple[int, int, Any], step: int | None) -> None: ...


class PlantDesk:
    """The remote plants of one run, by participant name and number."""

    def __init__(self, plant_hosts: dict[str, str | None]) -> None:
        self.hosts = plant_hosts  # participant name -> host (None: any)
        self.remote: dict[str, RemotePlant] = {}  # by participant name
        self.by_index: dict[int, RemotePlant] = {}
        self.alive: set[int] = set()
        self.core: _Core | None = None  # set by bind()
        self._bound = False

    # -- before the run ----------------------------------------------------------------------
    def make(self, path: str | os.PathLike[str], name: str, **settings: Any) -> RemotePlant:
        """A RemotePlant of participant ``name``; its calls come here (the desk is its
        :class:`~bipform.orchestrator.plants.host.PlantLink`)."""
        if self._bound:
            raise BipformError(f"{name}: remote plants must be made before the run starts")
        if name in self.remote:
            raise BipformError(f"{name}: a remote plant of that name exists already")
        self.hosts.setdefault(name, None)
        rp = RemotePlant(self, path, name, host=self.hosts[name], **settings)
        self.remote[name] = rp
        return rp

    def bind(self, core: _Core, numbers: dict[str, int]) -> None:
        """Participant numbers of the remote plants (``numbers``: 0 the leader, i follower i)."""
        run_id = core.keys.run_id
        self.core = core
        self._bound = True
        for name in self.hosts:
            if name not in numbers:
                raise BipformError(
                    f"plants: run {run_id} has no participant {name!r} "
                    f"(participants: {', '.join(numbers)})"
                )
            if name not in self.remote:
                raise BipformError(
                    f"plants: participant {name!r} is to be served by a plant host, but the "
                    "run's participant is local (make it with plant_factory / remote_plant)"
                )
        for name, rp in self.remote.items():
            rp.index = numbers[name]
            self.by_index[rp.index] = rp

    def declare(self, s: zenoh.Session, q: queue.SimpleQueue, keep: list[Any]) -> None:
        """Subscribe to the replies and the hosts' tokens, publish the calls, serve
        ``config/plants``; the declared objects go to ``keep``."""
        assert self.core is not None
        keys = self.core.keys
        block = zenoh.CongestionControl.BLOCK
        for p, rp in sorted(self.by_index.items()):
            keep.append(s.declare_subscriber(keys.fmu_reply(p), queue_callback(q, EV_PLANT, p)))
            rp.pub = s.declare_publisher(keys.fmu_call(p), congestion_control=block)
            keep.append(rp.pub)
        keep.append(
            s.liveliness().declare_subscriber(
                keys.all_alive_fmus, token_callback(q, EV_PALIVE), history=True
            )
        )

        def on_query(query: zenoh.Query, put=q.put) -> None:
            put((EV_PQUERY, 0, query))

        keep.append(
            s.declare_queryable(
                keys.plant_config, zenoh.handlers.Callback(on_query, indirect=False)
            )
        )

    # -- events ------------------------------------------------------------------------------
    def text(self, rp: RemotePlant) -> str:
        host = rp.host if rp.host is not None else "?"
        pid = f" (pid {rp.pid})" if rp.pid else ""
        return f"plant host {host}{pid} serving {rp.name} (participant {rp.index})"

    def answer(self, query: zenoh.Query) -> None:
        """A plant host asks for its participants (signed PLANT_JOIN -> PLANT_CONFIG)."""
        core = self.core
        assert core is not None
        verifier = core.verifier
        run_id = core.keys.run_id
        try:
            payload = query.payload.to_bytes() if query.payload is not None else b""
            try:
                check_version(payload, peer="plant host", me="orchestrator")
            except ProtocolError as exc:
                query.reply_err(str(exc))
                return
            label, role, covers = claimed_process(payload)
            if label is None or role != "plants":
                _count(verifier, "bad_mac")
                query.reply_err(f"plant host join rejected (no plant host key: {label!r})")
                return
            ring = core.ring.join_ring(label)
            signer = Signer(ring, run_id)
            join_verifier = Verifier(ring, run_id, me=0, role="orchestrator")
            msg = join_verifier.verify(payload, kinds=Kind.PLANT_JOIN, sender=0, subject=0)
            if msg is None or msg.obj is None:
                _count(verifier, join_verifier.last_reason or "malformed")
                query.reply_err(f"plant host join rejected ({join_verifier.last_reason})")
                return
            verifier.accepted += 1
            asked = msg.obj.get("participants")
            host = str(msg.obj.get("host") or "?")
            if not isinstance(asked, dict) or not asked:
                refusal = {"error": "plant host join: no participants"}
                query.reply_err(signer.json(Kind.PLANT_CONFIG, 0, 0, 0, refusal))
                return
            problems = []
            plants = {}
            for name, info in asked.items():
                rp = self.remote.get(name)
                if rp is None:
                    served = ", ".join(self.remote) or "none"
                    problems.append(
                        f"run {run_id} has no remote plant {name!r} (remote plants: {served})"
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
                    problems.append(f"{name}: already served by {self.text(rp)}")
                    continue
                if rp.index not in covers:
                    problems.append(
                        f"{name}: the key of plant host process {label!r} does not cover "
                        f"participant {rp.index}"
                    )
                    continue
                plants[name] = {"index": rp.index, **rp.settings}
            if problems:
                # signed with the host's join key: the host can tell it from a forgery
                refusal = {"error": "; ".join(problems)}
                query.reply_err(signer.json(Kind.PLANT_CONFIG, 0, 0, 0, refusal))
                return
            for name in plants:
                rp = self.remote[name]
                rp.host = host
                rp.pid = msg.obj.get("pid")
                rp.joined = True
            keys = {}
            for name in plants:
                pi = self.remote[name].index
                keys[f"fmu/{pi}"] = core.ring.key(f"fmu/{pi}")
            reply = signer.json(
                Kind.PLANT_CONFIG,
                0,
                0,
                0,
                {
                    "plants": plants,
                    "run": run_id,
                    "protocol": VERSION,
                    "timeout": core.timeout,
                    "keys": seal_keys(
                        core.ring.process_secret(label),
                        run_id,
                        0,
                        {c: k for c, k in keys.items() if k is not None},
                    ),
                },
            )
            query.reply(query.key_expr, reply)
        finally:
            query.drop()

    def on_alive(self, present: int, key: str, step: int | None, closed: bool) -> None:
        """A plant host's token appeared or went (ParticipantError while its plant runs)."""
        assert self.core is not None
        p = self.core.keys.participant_of(key)
        rp = self.by_index.get(p) if p is not None else None
        if rp is None or p is None:
            return
        if present:
            self.alive.add(p)
            return
        self.alive.discard(p)
        if rp.setup_done and not rp.ended and not closed:
            rp.failed = True
            k = rp.step if step is None else step
            raise self._failed(
                rp, f"{self.text(rp)} left at step {k} (liveliness token {key} lost)", k
            )

    def on_stray(self, p: int, data: bytes) -> None:
        """A reply nobody waits for (late, replayed, forged): verified and counted."""
        assert self.core is not None
        n = self.by_index[p].calls if p in self.by_index else 0
        self.core.verifier.verify(
            data, kinds=_PLANT_REPLIES, sender=p, subject=p, min_k=n + 1, max_k=n
        )

    def _failed(self, rp: RemotePlant, text: str, k: int | None) -> ParticipantError:
        assert self.core is not None
        self.core.fail(text)
        return ParticipantError(text, participant=rp.name, step=k)

    # -- the RemotePlant's calls -------------------------------------------------------------
    def plant_setup(self, rp: RemotePlant) -> None:
        """RemotePlant.setup(): wait for its host, then instantiate and initialise the FMU."""
        core = self.core
        if core is None or not core.is_open:
            raise BipformError(f"{rp.name}: remote plant set up before the transport is prepared")
        deadline = time.monotonic() + core.join_timeout
        p = rp.index
        while not (rp.joined and p in self.alive):
            left = deadline - time.monotonic()
            if left <= 0:
                if rp.joined:
                    state = f"{self.text(rp)} joined but its liveliness token is not seen"
                elif rp.refusal:
                    state = f"a plant host was refused: {rp.refusal}"
                else:
                    state = "no plant host asked for it"
                where = f" (placed on host {rp.host})" if rp.host is not None else ""
                raise self._failed(
                    rp,
                    f"participant {rp.name}{where}: no plant host within "
                    f"{core.join_timeout:g} s: {state}",
                    0,
                )
            try:
                ev = core.q.get(timeout=min(left, _POLL_PERIOD))
            except queue.Empty:
                continue
            core.handle_idle(ev, None)
        info = self.plant_call(rp, Kind.PLANT_INIT, 0, None, what="instantiate")
        assert isinstance(info, dict)
        rp.setup_done = True
        if info.get("sha256") not in (None, rp.sha256):
            raise self._failed(rp, f"{self.text(rp)}: instantiated an FMU with another SHA-256", 0)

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
        core = self.core
        if core is None or not core.is_open:
            text = f"{rp.name}: {what} at step {step}: transport closed"
            if core is None:
                raise ParticipantError(text, participant=rp.name, step=step)
            raise self._failed(rp, text, step)
        if rp.failed:
            raise ParticipantError(
                f"{self.text(rp)}: {what} at step {step}: the plant failed before",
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
                obj["reason"] = core.failed_reason or "run complete"
            data = core.signer.json(kind, 0, p, n, obj)
            want = None
        else:
            data = core.signer.floats(kind, 0, p, n, np.array([float(step)]), u)
            want = rp.ny if kind == Kind.PLANT_OUT else rp.ny + rp.nx
        rp.pub.put(data)
        limit = core.timeout if timeout is None else timeout
        deadline = time.monotonic() + limit
        v = core.verifier
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                rp.failed = True
                alive = "seen" if p in self.alive else "lost"
                raise self._failed(
                    rp,
                    f"step {step}: no reply from {self.text(rp)} to {what} within "
                    f"{limit:g} s (its liveliness token: {alive}; link down or host stalled?)",
                    step,
                )
            try:
                ev = core.q.get(timeout=min(left, _POLL_PERIOD))
            except queue.Empty:
                continue
            tag, val, payload = ev
            if tag != EV_PLANT or val != p:
                core.handle_idle(ev, None if kind == Kind.PLANT_INIT else step)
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
                raise self._failed(
                    rp,
                    f"step {k}: {what} failed on {self.text(rp)}: {o.get('error')}",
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
        core = self.core
        if not rp.setup_done or rp.failed or core is None or not core.is_open:
            return
        try:
            rp.end_info = self.plant_call(  # type: ignore[assignment]
                rp, Kind.PLANT_END, rp.step, None, what="terminate", timeout=min(core.timeout, 5.0)
            )
        except BipformError:
            pass
        finally:
            rp.ended = True

    def end_all(self) -> None:
        for rp in self.remote.values():
            self.plant_end(rp)


def _count(verifier: Verifier, reason: str) -> None:
    """Count a PLANT_JOIN dropped by a verifier other than the orchestrator's."""
    verifier.rejected[reason] = verifier.rejected.get(reason, 0) + 1
