"""The join of a long-lived peer: wait for the orchestrator, then query its configuration.

One loop for agent processes (:class:`bipform.agents.peer.runtime.PeerProcess`, JOIN on
``config/agent/<i>``) and plant hosts (:class:`bipform.orchestrator.plants.host.PlantHost`,
PLANT_JOIN on ``config/plants``), specs/protocol.md sections 4 and 11:

1. :meth:`Joiner.watch`: subscribe to the control key and to the orchestrator's liveliness
   token (with history); :meth:`Joiner.await_orchestrator` waits (bounded) for the token.
2. :meth:`Joiner.query`: put the join payload (signed with the process's join key) as a
   query on the configuration key (each attempt bounded by 5 s) with consolidation off, so
   every reply arrives: an outsider's queryable can add replies but cannot displace the
   orchestrator's, which is the one that verifies (specs/protocol.md 9). Every reply that is
   a bipform message (ok, or an error reply carrying a signed refusal) goes to ``accept``;
   a plain-text error reply is unauthenticated (anyone's) and counts as forged, like a reply
   ``accept`` rejects. No authentic reply: ask again until the join deadline, whose error
   names the forged replies.

The worker reads the peer's event queue through ``get(deadline)``; a signal event raises
:class:`Interrupted`. Control messages before the configuration are ignored (probes repeat).
"""

from __future__ import annotations

import queue
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, TypeVar

from ...errors import PeerError
from .keys import RunKeys
from .wire import MAGIC

if TYPE_CHECKING:  # imported zenoh-free: the plant host's module is loaded without a session
    import zenoh

__all__ = [
    "EV_ALIVE",
    "EV_CTL",
    "EV_REPLY",
    "EV_REPLY_DONE",
    "EV_SIGNAL",
    "Interrupted",
    "Joiner",
]

# queue event tags of the join, shared by every peer that joins (the peer's own tags differ)
EV_CTL = 3
EV_ALIVE = 4
EV_SIGNAL = 5
EV_REPLY = 6
EV_REPLY_DONE = 7

_QUERY_TIMEOUT = 5.0
_RETRY_PAUSE = 0.05

T = TypeVar("T")
Event = tuple[int, int, Any]


class Interrupted(Exception):
    """SIGINT / SIGTERM reached the worker (``request_stop``): the peer exits 128 + signal."""

    def __init__(self, signum: int) -> None:
        super().__init__(f"signal {signum}")
        self.signum = signum


class Joiner:
    """The join steps of one peer process (see the module docstring).

    Parameters
    ----------
    session : the peer's open Zenoh session.
    keys : the run's key expressions.
    q : the peer's event queue (Zenoh callbacks put onto it).
    get : the worker's read of ``q``: an event, or None once ``deadline`` has passed.
    name : how errors name the peer (``agent 3``, ``plant host h2 (leader)``).
    join_timeout : seconds the whole join may take (for the messages).
    """

    def __init__(
        self,
        session: zenoh.Session,
        keys: RunKeys,
        q: queue.SimpleQueue,
        get: Callable[[float | None], Event | None],
        *,
        name: str,
        join_timeout: float,
    ) -> None:
        self.session = session
        self.keys = keys
        self.q = q
        self.get = get
        self.name = name
        self.join_timeout = join_timeout
        self.forged_replies = 0  # replies of every query that did not verify

    def watch(self) -> list[Any]:
        """Subscribe to the control key and the orchestrator's token; the declared objects
        (the caller keeps them declared)."""
        from .session import stamped_callback, token_callback

        s, keys, q = self.session, self.keys, self.q
        return [
            s.declare_subscriber(keys.control, stamped_callback(q, EV_CTL)),
            s.liveliness().declare_subscriber(
                keys.alive_orchestrator, token_callback(q, EV_ALIVE), history=True
            ),
        ]

    def await_orchestrator(self, deadline: float) -> None:
        """Wait until the orchestrator's liveliness token is seen (PeerError at ``deadline``)."""
        while True:
            ev = self.get(deadline)
            if ev is None:
                raise PeerError(
                    f"{self.name}: no orchestrator for run {self.keys.run_id!r} within "
                    f"{self.join_timeout:g} s (is it running? are the connect endpoints right?)"
                )
            tag, val, _ = ev
            if tag == EV_SIGNAL:
                raise Interrupted(val)
            if tag == EV_ALIVE and val == 1:
                return

    def query(
        self,
        key: str,
        payload: bytes,
        deadline: float,
        accept: Callable[[bytes], tuple[T | None, str | None]],
        *,
        no_answer: Callable[[list[str]], str],
        on_forged: Callable[[list[str]], None] | None = None,
    ) -> T:
        """Ask ``key`` with ``payload`` until a reply is accepted (protocol v2, every reply).

        ``accept(body)`` returns ``(value, None)`` for an authentic reply, ``(None, reason)``
        for one that does not verify (counted as forged); it raises for an authentic refusal
        (PeerError) or an unusable configuration (ProtocolError). Replies after the accepted
        one in the same round are ignored. ``no_answer(forged)``: the PeerError text when
        the deadline passes, given this query's forged replies (reasons, oldest first);
        ``on_forged(forged)``: called after every round that saw forged replies (so far).
        :attr:`forged_replies` counts the forged replies of every query of this joiner."""
        import zenoh

        from .session import reply_callback

        forged: list[str] = []
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise PeerError(no_answer(forged))
            self.session.get(
                key,
                reply_callback(self.q, EV_REPLY, EV_REPLY_DONE),
                payload=payload,
                timeout=min(remaining, _QUERY_TIMEOUT),
                consolidation=zenoh.ConsolidationMode.NONE,
            )
            seen = len(forged)
            got: T | None = None
            while True:
                ev = self.get(deadline + 1.0)
                if ev is None:
                    break
                tag, val, data = ev
                if tag == EV_SIGNAL:
                    raise Interrupted(val)
                if tag == EV_REPLY_DONE:
                    break
                if tag != EV_REPLY or got is not None:
                    continue
                body = data[1:]
                if data[:1] == b"E" and body[: len(MAGIC)] != MAGIC:
                    # plain text: a v1 orchestrator's refusal, or anyone's; not authenticated
                    forged.append(f"unauthenticated refusal: {body.decode('utf-8', 'replace')}")
                    continue
                value, reason = accept(body)
                if value is None:
                    forged.append(reason or "reply rejected")
                else:
                    got = value
            self.forged_replies += len(forged) - seen
            if forged and on_forged is not None:
                on_forged(forged)
            if got is not None:
                return got
            # no authentic reply yet: the orchestrator is still coming up (or someone else
            # answered): ask again
            time.sleep(_RETRY_PAUSE)
