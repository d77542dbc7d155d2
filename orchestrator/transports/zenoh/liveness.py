"""Signed liveness of a run (specs/protocol.md 12.1): a liveliness token proves nothing.

Anyone on the network can declare ``alive/orchestrator`` or ``alive/agent/<i>``, so a peer
counts as present only while it sends signed messages:

- :class:`Beats`: the orchestrator's side: a signed CONTROL beat every :data:`BEAT_PERIOD`
  (the transport skips one after a round of MEAS, which are signed too)
  from the moment agents can join until close (agents and plant hosts that hear no signed
  message for their alive timeout stop, whatever the token says; the orchestrator may be
  busy elsewhere meanwhile, e.g. waiting for a plant host).
- :class:`Silence`: when each agent last sent a signed message (BEAT, READY, U) and the
  error of a step whose missing U(k) belongs to an agent silent for ``alive_timeout``.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Sequence

from ....agents.control.laws import AgentConfig
from ....agents.peer.keys import RunKeys
from ....errors import PeerError
from ...transport import AgentReply

__all__ = ["BEAT_PERIOD", "Beats", "Silence"]

BEAT_PERIOD = 0.1  # s between the orchestrator's signed CONTROL beats


class Beats:
    """A daemon thread calling ``beat()`` every ``period`` seconds until :meth:`stop`.

    ``beat`` puts one signed CONTROL beat (it shares the CONTROL sequence with the other
    commands: the caller serialises them); an exception ends the thread (the session is
    closing)."""

    def __init__(self, beat: Callable[[], object], *, period: float = BEAT_PERIOD) -> None:
        if period <= 0:
            raise ValueError(f"period: expected > 0 s, got {period}")
        self._beat = beat
        self.period = float(period)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        """Start beating (idempotent)."""
        if self._thread is not None:
            return
        stop, beat, period = self._stop, self._beat, self.period

        def run() -> None:
            while not stop.wait(period):
                try:
                    beat()
                except Exception:  # noqa: BLE001 - the session is closing
                    return

        self._thread = threading.Thread(target=run, name="bipform-beats", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop beating and wait (bounded) for the thread (idempotent)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
            self._thread = None


class Silence:
    """When each agent last sent a signed message; silent agents named at a step.

    Parameters
    ----------
    alive_timeout : seconds without a signed message after which an agent counts as gone.
    """

    def __init__(self, *, alive_timeout: float = 2.0) -> None:
        self.alive_timeout = float(alive_timeout)
        self.seen: dict[int, float] = {}  # agent -> last signed message (monotonic s)

    def saw(self, i: int) -> None:
        """Agent ``i`` sent a signed message now."""
        self.seen[i] = time.monotonic()

    def started(self, ids: Sequence[int]) -> None:
        """The run started: every agent's silence counts from now at the latest."""
        now = time.monotonic()
        for i in ids:
            self.seen[i] = max(self.seen.get(i, now), now)

    def check(
        self,
        keys: RunKeys,
        configs: Sequence[AgentConfig],
        k: int,
        replies: Sequence[AgentReply | None],
        *,
        timeout: float,
        alive: set[int],
        host_of: Callable[[int], str],
        note: Callable[[int], str],
        drain: Callable[[float], None],
    ) -> None:
        """PeerError when an agent whose U(k) is missing sent no signed message for
        ``alive_timeout`` (its liveliness token may be anyone's); nothing to do when the
        step ``timeout`` is no longer (it ends the wait first, naming the missing u).
        ``drain(seconds)`` reads what is queued first (an ERROR names the real cause)."""
        if self.alive_timeout >= timeout:
            return
        now = time.monotonic()
        for c, rep in zip(configs, replies, strict=True):
            if rep is not None:
                continue
            seen = self.seen.get(c.i)
            if seen is not None and now - seen > self.alive_timeout:
                token = (
                    f"its liveliness token {keys.alive_agent(c.i)} is still present: "
                    "someone else declares it (a forged token)"
                    if c.i in alive
                    else "its liveliness token is gone too"
                )
                drain(0.2)
                raise PeerError(
                    f"agent {c.i} ({c.name}){host_of(c.i)} silent during step {k} of run "
                    f"{keys.run_id}: no signed message for {now - seen:.1f} s ({token})"
                    f"{note(c.i)}"
                )
