"""The lock-step barrier of one step: put r(k) and every MEAS(k), then collect every U(k).

While a step is collected, the subscriber callback of each agent's ``u`` key gathers a
message whose header says it is U of that step without waking the worker, and wakes it once
when every agent has sent one; the worker verifies them all (a forged or wrong one is
counted and waited past). Every other message goes onto the transport's queue, handled by
``on_other`` (READY, STATS, ERROR, late U) and ``idle`` (queries, liveliness, plants).
A missing U(k) raises TransportTimeout naming the agent, its key and k (bounded by the step
timeout); ``poll`` (the children, every 250 ms) raises when a process exited and ``check``
(every 250 ms too, even while beats keep the queue busy) when an agent whose U(k) is missing
fell silent (:class:`.liveness.Silence`). ``saw(slot)`` hears of every verified U. Replies
come back in agent order.
"""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import zenoh

from ....agents.control.laws import AgentConfig
from ....agents.peer.keys import RunKeys
from ....agents.peer.wire import (
    FloatEncoder,
    FloatStream,
    Kind,
    Signer,
    is_kind_at_step,
    peek_kind,
    step_tag,
)
from ....errors import TransportTimeout
from ...transport import AgentReply

__all__ = ["EV_U", "EV_UWAKE", "StepBarrier"]

EV_U = 1  # a message on an agent's u key, for the worker: (EV_U, slot, bytes)
EV_UWAKE = 7  # every agent's U of the step being collected has (probably) arrived

_POLL_PERIOD = 0.25
_U = int(Kind.U)

Event = tuple[int, int, Any]


class StepBarrier:
    """Step k's puts and the collection of every agent's U(k).

    Parameters
    ----------
    q : the transport's event queue.
    configs : the agents, in slot order.
    sizes : ``(m_i, h, n_i)`` of every agent's U payload (u | eta | xhat).
    signer : the orchestrator's signer (empty MEAS).
    enc_r, enc_meas : the step encoders of r (``agent/0/eta``) and of every MEAS.
    u_in : the step checkers of every agent's U.
    """

    def __init__(
        self,
        *,
        q: queue.SimpleQueue,
        configs: Sequence[AgentConfig],
        sizes: Sequence[tuple[int, int, int]],
        signer: Signer,
        enc_r: FloatEncoder,
        enc_meas: Sequence[FloatEncoder],
        u_in: Sequence[FloatStream],
    ) -> None:
        self.q = q
        self.configs = tuple(configs)
        self.sizes = list(sizes)
        # law (50) agents report xhat even when it is empty (a static plant, n = 0)
        self.has_xhat = [c.xhat0 is not None for c in self.configs]
        self.signer = signer
        self.enc_r = enc_r
        self.enc_meas = list(enc_meas)
        self.u_in = list(u_in)
        self.pub_r: Any = None  # set once declared
        self.pub_meas: list[Any] = []
        self._lock = threading.Lock()
        self._collect: bytes | None = None  # step_tag(k) while step k is collected
        self._buf: list[tuple[int, bytes]] = []
        self._seen: set[int] = set()
        self._saw: Callable[[int], None] | None = None

    def callback(self, slot: int) -> zenoh.handlers.Callback:
        """The subscriber callback of agent ``slot``'s u key (see the module docstring)."""
        put = self.q.put
        lock = self._lock
        seen = self._seen
        n = len(self.configs)

        def on_sample(sample: zenoh.Sample) -> None:
            data = sample.payload.to_bytes()
            with lock:
                tag = self._collect
                if tag is not None and is_kind_at_step(data, _U, tag):
                    self._buf.append((slot, data))
                    if slot not in seen:
                        seen.add(slot)
                        if len(seen) == n:
                            put((EV_UWAKE, 0, None))
                    return
            put((EV_U, slot, data))

        return zenoh.handlers.Callback(on_sample, indirect=False)

    def _take(self, k: int | None) -> list[tuple[int, bytes]]:
        """The gathered U messages; ``k``: collect step k's from now on (None: stop)."""
        with self._lock:
            buf, self._buf = self._buf, []
            if k is None:
                self._collect = None
            elif self._collect is None:
                self._collect = step_tag(k)
                self._seen.clear()
        return buf

    def exchange(
        self,
        k: int,
        r: np.ndarray,
        meas: Sequence[np.ndarray | None],
        meanwhile: Callable[[], None] | None,
        *,
        timeout: float,
        on_other: Callable[[int, bytes, int], None],
        idle: Callable[[Event, int], None],
        poll: Callable[[int], None],
        on_timeout: Callable[[int, list[AgentReply | None]], None],
        check: Callable[[int, list[AgentReply | None]], None] | None = None,
        saw: Callable[[int], None] | None = None,
    ) -> list[AgentReply]:
        """Put r(k) and every MEAS(k), call ``meanwhile``, then collect every U(k)."""
        if check is None:
            check = _nothing
        self._saw = saw
        self._take(k)
        replies: list[AgentReply | None] = [None] * len(self.configs)
        try:
            self.pub_r.put(self.enc_r.encode(k, r))
            for pub, enc, cfg, mi in zip(
                self.pub_meas, self.enc_meas, self.configs, meas, strict=True
            ):
                pub.put(
                    self.signer.floats(Kind.MEAS, 0, cfg.i, k, mi)
                    if mi is None
                    else enc.encode(k, mi)
                )
            if meanwhile is not None:
                meanwhile()
            missing = len(replies)
            deadline = time.monotonic() + timeout
            next_check = time.monotonic() + _POLL_PERIOD
            get = self.q.get
            while missing:
                now = time.monotonic()
                try:
                    ev = get(timeout=max(min(deadline - now, _POLL_PERIOD), 0.0))
                except queue.Empty:
                    for slot, data in self._take(k):
                        missing -= self._on_step_u(slot, data, k, replies, on_other)
                    if not missing:
                        break
                    poll(k)
                    check(k, replies)
                    if time.monotonic() >= deadline:
                        on_timeout(k, replies)
                    continue
                tag, val, data = ev
                if tag == EV_U:
                    missing -= self._on_step_u(val, data, k, replies, on_other)
                elif tag != EV_UWAKE:
                    idle(ev, k)
                if now >= next_check:  # beats keep the queue busy: check anyway
                    next_check = now + _POLL_PERIOD
                    check(k, replies)
                for slot, data in self._take(k):
                    missing -= self._on_step_u(slot, data, k, replies, on_other)
        finally:
            late = self._take(None)
        for slot, data in late:  # duplicates that came in meanwhile: verified and counted
            self._on_step_u(slot, data, k, replies, on_other)
        return replies  # type: ignore[return-value]

    def _on_step_u(
        self,
        slot: int,
        data: bytes,
        k: int,
        replies: list[AgentReply | None],
        on_other: Callable[[int, bytes, int], None],
    ) -> int:
        """One message on agent ``slot``'s u key during step k; 1 when it is the awaited U(k)."""
        if replies[slot] is not None or peek_kind(data) != _U:
            on_other(slot, data, k)  # a duplicate is counted; READY, ERROR, ...
            return 0
        got = self.u_in[slot].verify(data, k, k)
        if got is None:
            return 0
        if self._saw is not None:
            self._saw(slot)
        vals = got[1]
        m, h, n = self.sizes[slot]
        replies[slot] = AgentReply(
            vals[:m].copy(),
            vals[m : m + h].copy(),
            vals[m + h :].copy() if n or self.has_xhat[slot] else None,
        )
        return 1

    @staticmethod
    def timeout_error(
        keys: RunKeys,
        configs: Sequence[AgentConfig],
        k: int,
        replies: list[AgentReply | None],
        *,
        alive: set[int],
        host_of: Callable[[int], str],
        timeout: float,
    ) -> TransportTimeout:
        """The error of a step whose U did not all come: the first missing agent, its key."""
        missing = [c for c, rep in zip(configs, replies, strict=True) if rep is None]
        first = missing[0]
        others = ", ".join(str(c.i) for c in missing[1:])
        gone = [c.i for c in missing if c.i not in alive]
        note = f"; liveliness lost: agents {gone}" if gone else ""
        return TransportTimeout(
            f"step {k}: no u_{first.i}({k}) from agent {first.i} ({first.name})"
            f"{host_of(first.i)} on {keys.u(first.i)} within {timeout:g} s"
            + (f" (also missing: agents {others})" if others else "")
            + note,
            agent=first.i,
            step=k,
            link=keys.u(first.i),
        )


def _nothing(k: int, replies: list[AgentReply | None]) -> None:
    return None
