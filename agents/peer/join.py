"""The join of a long-lived peer: wait for the orchestrator, then query its configuration.

One loop for agent processes (:class:`bipform.agents.peer.runtime.PeerProcess`, JOIN on
``config/agent/<i>``) and plant hosts (:class:`bipform.orchestrator.plants.host.PlantHost`,
PLANT_JOIN on ``config/plants``), specs/protocol.md sections 4 and 11:

1. :meth:`Joiner.watch`: subscribe to the control key and to the orchestrator's liveliness
   token (with history); :meth:`Joiner.await_orchestrator` waits (bounded) for the token.
2. :meth:`Joiner.query`: put the signed join payload as a query on the configuration key
   (each attempt bounded by 5 s), hand every ok reply to ``accept``; an error reply is a
   refusal (PeerError naming it) unless another reply was accepted; no reply at all: the
   orchestrator is still coming up, ask again (bounded by the join deadline).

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

    def watch(self) -> list[Any]:
        """Subscribe to the control key and the orchestrator's token; the declared objects
        (the caller keeps them declared)."""
        from .session import queue_callback, token_callback

        s, keys, q = self.session, self.keys, self.q
        return [
            s.declare_subscriber(keys.control, queue_callback(q, EV_CTL, 0)),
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
        no_answer: str,
        refused: str,
    ) -> T:
        """Ask ``key`` with ``payload`` until a reply is accepted.

        ``accept(body)`` returns ``(value, None)`` for an accepted reply, ``(None, reason)``
        for a rejected one (it may raise, e.g. ProtocolError). ``no_answer``: the PeerError
        text when the deadline passes without an answer; ``refused``: its prefix when every
        reply was an error (the first error follows)."""
        from .session import reply_callback

        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise PeerError(no_answer)
            self.session.get(
                key,
                reply_callback(self.q, EV_REPLY, EV_REPLY_DONE),
                payload=payload,
                timeout=min(remaining, _QUERY_TIMEOUT),
            )
            errors: list[str] = []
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
                if tag != EV_REPLY:
                    continue
                if data[:1] == b"E":
                    errors.append(data[1:].decode("utf-8", "replace"))
                    continue
                value, reason = accept(data[1:])
                if value is None:
                    errors.append(reason or "reply rejected")
                else:
                    got = value
            if got is not None:
                return got
            if errors:
                raise PeerError(f"{refused}: {errors[0]}")
            time.sleep(_RETRY_PAUSE)  # no queryable answered yet: still coming up
