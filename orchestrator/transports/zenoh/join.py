"""The orchestrator's side of the agents' join (specs/protocol.md section 4).

:class:`JoinDesk` answers the configuration queries on ``config/agent/<i>`` (JOIN signed with
the join key of the process it claims -> CONFIG signed with that key, carrying the agent's
link keys sealed for that process (:mod:`bipform.agents.peer.sealing`); a JOIN that does not
verify gets a refusal signed with the claimed process's key, so only that process can take
it as the orchestrator's, and counts as forged; another protocol version is refused, naming
both versions, and counted), keeps
who asked (``joined``: host, pid), who is READY and whose liveliness token is seen, and says
in words where a missing agent got stuck. :meth:`JoinDesk.wait` is the join loop: until every
agent is READY and alive (bounded by the join timeout), put a CONTROL probe every 50 ms (up
to 1 s once more than 100 agents answer each probe: :func:`probe_period`) and poll the
spawned children; the transport handles every event that comes in meanwhile.
"""

from __future__ import annotations

import queue
import time
from collections.abc import Callable, Sequence
from typing import Any

import zenoh

from ....agents.control.laws import AgentConfig
from ....agents.peer.keyring import RunKeyRing, parse_process_label
from ....agents.peer.keys import RunKeys
from ....agents.peer.sealing import seal_keys
from ....agents.peer.wire import VERSION, Kind, Signer, Verifier, check_version, peek_json_field
from ....errors import ProtocolError, TransportTimeout

__all__ = ["JoinDesk", "claimed_process", "probe_period"]

_PROBE_PERIOD = 0.05
_PROBE_MAX = 1.0
#: READY answers per second the probes may ask for: every READY agent answers every probe
#: (a signed READY each), so at N agents a fixed 50 ms period costs 20 N READYs a second
#: while the last agents join; the period grows with the agents that answer instead
_READY_RATE = 2000.0
_POLL_PERIOD = 0.25


def probe_period(answering: int) -> float:
    """Seconds between two join probes when ``answering`` agents answer each with a READY:
    50 ms up to 100 agents, then ``answering / 2000`` s (at most 1 s), so the READY traffic
    of the join stays about 2,000 messages a second whatever N."""
    return min(_PROBE_MAX, max(_PROBE_PERIOD, answering / _READY_RATE))


def claimed_process(payload: bytes) -> tuple[str | None, str, frozenset[int]]:
    """``(label, role, ids)`` of the process a JOIN / PLANT_JOIN claims (``"process"``, read
    before it is verified: it says which process's join key verifies it); ``role`` is ``""``
    and ``ids`` empty when the label is missing or not a process label."""
    label = peek_json_field(payload, "process")
    try:
        role, ids = parse_process_label(label or "")
    except ValueError:
        return label, "", frozenset()
    return label, role, ids


class JoinDesk:
    """The join state of one run's agents.

    Parameters
    ----------
    keys : the run's key expressions.
    ring : the run's key ring (process join keys and secrets, every agent's link keys).
    verifier : the orchestrator's verifier (its counts take the join's too).
    configs : every agent's configuration (the CONFIG replies carry them).
    timeout : the step timeout (told to the agents).
    agent_hosts : ``{agent id: host}`` the agents were placed on (for the messages).
    """

    def __init__(
        self,
        *,
        keys: RunKeys,
        ring: RunKeyRing,
        verifier: Verifier,
        configs: Sequence[AgentConfig],
        timeout: float,
        agent_hosts: dict[int, str],
    ) -> None:
        self.keys = keys
        self.ring = ring
        self.verifier = verifier
        self.configs = tuple(configs)
        self.slot = {c.i: n for n, c in enumerate(self.configs)}
        self.timeout = timeout
        self.agent_hosts = agent_hosts
        self.alive: set[int] = set()
        self.ready: set[int] = set()
        self.joined: dict[int, dict[str, Any]] = {}
        self.refused: dict[int, str] = {}
        self.forged_joins = 0  # JOINs that did not verify (or claimed a process without i)

    def answer(self, query: zenoh.Query) -> None:
        """One configuration query: reply CONFIG, or an error reply saying why not."""
        run_id = self.keys.run_id
        try:
            key = str(query.key_expr)
            i = self.keys.agent_of(key)
            payload = query.payload.to_bytes() if query.payload is not None else b""
            if i is None or i not in self.slot:
                query.reply_err(
                    f"run {run_id} has no agent {key.rsplit('/', 1)[-1]} "
                    f"(agents {', '.join(str(c.i) for c in self.configs)})"
                )
                return
            try:
                check_version(payload, peer=f"agent {i}", me="orchestrator")
            except ProtocolError as exc:
                # refuse (the peer learns both versions) and count; an unauthenticated
                # message must not end the run: the join timeout names the refusal
                query.reply_err(str(exc))
                self.refused[i] = str(exc)
                self.verifier.rejected["version"] = self.verifier.rejected.get("version", 0) + 1
                return
            label, role, ids = claimed_process(payload)
            if label is None or role != "agents" or i not in ids:
                self._count("bad_mac")
                self.forged_joins += 1
                query.reply_err(
                    f"join of agent {i} rejected (no key of a process hosting agent {i}: "
                    f"process {label!r})"
                )
                return
            ring = self.ring.join_ring(label)
            verifier = Verifier(ring, run_id, me=0, role="orchestrator")
            msg = verifier.verify(payload, kinds=Kind.JOIN, sender=i, subject=i)
            signer = Signer(ring, run_id)
            if msg is None or msg.obj is None:
                self._count(verifier.last_reason or "malformed")
                self.forged_joins += 1
                text = f"join of agent {i} rejected ({verifier.last_reason})"
                # signed with the key of the process the JOIN claims: only that process
                # can take the refusal as the orchestrator's
                query.reply_err(signer.json(Kind.CONFIG, 0, i, 0, {"error": text}))
                return
            self.verifier.accepted += 1
            cfg = self.configs[self.slot[i]]
            self.joined[i] = msg.obj
            sealed = seal_keys(
                self.ring.process_secret(label),
                run_id,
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
                    "run": run_id,
                    "protocol": VERSION,
                    "timeout": self.timeout,
                    "keys": sealed,
                },
            )
            query.reply(query.key_expr, reply)
        finally:
            query.drop()

    def _count(self, reason: str) -> None:
        """Count a JOIN dropped by a verifier other than :attr:`verifier` (under its reason)."""
        self.verifier.rejected[reason] = self.verifier.rejected.get(reason, 0) + 1

    def host_of(self, i: int) -> str:
        """`` on host H (pid N)`` for a joined agent, else the host it was placed on."""
        info = self.joined.get(i)
        if info is not None and info.get("host"):
            pid = info.get("pid")
            return f" on host {info['host']}" + (f" (pid {pid})" if pid else "")
        host = self.agent_hosts.get(i)
        return f" (placed on host {host})" if host is not None else ""

    def state(self, i: int) -> str:
        """Where agent i's join got stuck, in words."""
        if i in self.refused and i not in self.joined:
            return f"agent {i}{self.host_of(i)} was refused ({self.refused[i]})"
        if i not in self.joined:
            return f"agent {i}{self.host_of(i)} never asked for its configuration"
        if i not in self.alive:
            return f"agent {i} configured but its liveliness token is not seen"
        return f"agent {i} configured but not ready (waiting for its in-neighbours' eta(0))"

    def wait(
        self,
        q: queue.SimpleQueue,
        join_timeout: float,
        *,
        probe: Callable[[], object],
        poll: Callable[[], None],
        handle: Callable[[tuple[int, int, Any]], None],
    ) -> None:
        """Until every agent is READY and alive: ``probe()`` every :func:`probe_period`,
        ``poll()`` (the children) every 250 ms, ``handle`` every event of ``q``.
        TransportTimeout (or, when agents were refused, ProtocolError) names the missing
        agents and where they are."""
        ids = [c.i for c in self.configs]
        n = len(ids)
        deadline = time.monotonic() + join_timeout
        next_probe = time.monotonic()
        next_poll = next_probe + _POLL_PERIOD

        def done() -> bool:  # the sizes first: the set test is O(N), events come O(N) times
            return (
                len(self.ready) >= n
                and len(self.alive) >= n
                and self.ready.issuperset(ids)
                and self.alive.issuperset(ids)
            )

        while not done():
            now = time.monotonic()
            if now >= deadline:
                self._timed_out(ids, join_timeout)
            if now >= next_probe:
                probe()
                next_probe = now + probe_period(len(self.ready))
            if now >= next_poll:
                poll()
                next_poll = now + _POLL_PERIOD
            try:
                ev = q.get(timeout=max(min(next_probe, deadline, next_poll) - now, 0.0))
            except queue.Empty:
                continue
            handle(ev)

    def _timed_out(self, ids: list[int], join_timeout: float) -> None:
        run_id = self.keys.run_id
        missing = [i for i in ids if i not in self.ready or i not in self.alive]
        detail = "; ".join(self.state(i) for i in missing[:8])
        if len(missing) > 8:
            detail += f"; ... ({len(missing) - 8} more)"
        refused = [i for i in missing if i in self.refused]
        if refused:
            raise ProtocolError(
                "; ".join(self.refused[i] for i in refused)
                + f" (run {run_id}: {len(missing)} of {len(ids)} agents did not "
                f"join within {join_timeout:g} s: {detail})"
            )
        raise TransportTimeout(
            f"run {run_id}: {len(missing)} of {len(ids)} agents did not join "
            f"within {join_timeout:g} s: {detail}",
            agent=missing[0],
            step=None,
            link=self.keys.config(missing[0]),
        )
