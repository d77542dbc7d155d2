"""Fault injection of one process's outgoing messages (tests and robustness demonstrations).

``--inject`` (or ``$BIPFORM_INJECT``) text parses to an :class:`InjectSpec`; an
:class:`Injector` thread puts the messages late, out of order across keys and twice
(:class:`InjectedPublisher` wraps a publisher so); ``stop=K`` makes an agent process stop
itself (:func:`self_stop`). Off by default, and then nothing of it is on the message path.
Imports no Zenoh, so the command lines can parse ``--inject`` before opening a session.
"""

from __future__ import annotations

import heapq
import math
import os
import random
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

__all__ = ["INJECT_ENV", "InjectSpec", "InjectedPublisher", "Injector", "self_stop"]

#: the environment variable read by ``bipform agent`` / ``bipform run`` when ``--inject`` is
#: not given; ZenohTransport sets it for the agents it spawns
INJECT_ENV = "BIPFORM_INJECT"

_INJECT_KEYS = ("delay", "jitter", "reorder", "duplicate", "seed", "stop", "resume")
_INJECT_SYNTAX = (
    "delay=MS[,jitter=MS][,reorder=P][,duplicate=P][,seed=S][,stop=K[,resume=MS]] or off"
)


@dataclass(frozen=True)
class InjectSpec:
    """What ``--inject`` (or ``$BIPFORM_INJECT``) asks of one process's outgoing messages.

    Text form ``delay=MS,jitter=MS,reorder=P,duplicate=P,seed=S,stop=K,resume=MS`` (every
    key optional, milliseconds in the text, seconds here):

    delay, jitter : every message is put ``delay + U(0, jitter)`` after the worker asked
        for it; the messages of one key keep their order (Zenoh delivers a key's messages in
        order; the protocol's stream rule, specs/protocol.md 8.2, relies on it).
    reorder : probability that a message is held back by a further ``delay + jitter + 1 ms``
        so that messages put after it on other keys overtake it.
    duplicate : probability that a message is put twice (the copy right after it).
    seed : seeds the draws (with the process's role), so a run's injection repeats.
    stop, resume : agent processes only: after putting U(stop), as soon as MEAS(stop + 1)
        is in (the orchestrator has U(stop)), the process stops itself (SIGSTOP) before it
        computes eta(stop + 1); with ``resume`` a helper process continues it (SIGCONT) that
        many ms later, else something else must (``kill -CONT <pid>``).
    """

    delay: float = 0.0
    jitter: float = 0.0
    reorder: float = 0.0
    duplicate: float = 0.0
    seed: int | None = None
    stop: int | None = None
    resume: float | None = None

    @property
    def shapes_traffic(self) -> bool:
        """True when messages go through an :class:`Injector` (not only a stop)."""
        return bool(self.delay or self.jitter or self.reorder or self.duplicate)

    @classmethod
    def parse(cls, text: str | None, *, source: str = "--inject") -> InjectSpec | None:
        """The spec of ``text``; None for None, "", "off" or "none". Raises ValueError."""
        if text is None:
            return None
        t = text.strip()
        if t.lower() in ("", "off", "none"):
            return None
        got: dict[str, float | int] = {}
        for part in t.split(","):
            part = part.strip()
            if not part:
                continue
            key, sep, val = part.partition("=")
            key, val = key.strip(), val.strip()
            if not sep or key not in _INJECT_KEYS:
                raise ValueError(f"{source}: expected {_INJECT_SYNTAX}, got {part!r}")
            if key in got:
                raise ValueError(f"{source}: {key} given twice")
            try:
                num: float | int = int(val) if key in ("seed", "stop") else float(val)
            except ValueError:
                kind = "an integer" if key in ("seed", "stop") else "a number"
                raise ValueError(f"{source}: {key}: expected {kind}, got {val!r}") from None
            if key in ("delay", "jitter", "resume"):
                if not (math.isfinite(num) and 0 <= num <= 600_000):
                    raise ValueError(f"{source}: {key}: expected 0..600000 ms, got {val}")
                if key == "resume" and num <= 0:
                    raise ValueError(f"{source}: resume: expected ms > 0, got {val}")
            elif key in ("reorder", "duplicate"):
                if not (math.isfinite(num) and 0 <= num <= 1):
                    raise ValueError(f"{source}: {key}: expected a probability 0..1, got {val}")
            elif num < 0:
                raise ValueError(f"{source}: {key}: expected an integer >= 0, got {val}")
            got[key] = num
        if "resume" in got and "stop" not in got:
            raise ValueError(f"{source}: resume needs stop=K")
        spec = cls(
            delay=float(got.get("delay", 0.0)) / 1000.0,
            jitter=float(got.get("jitter", 0.0)) / 1000.0,
            reorder=float(got.get("reorder", 0.0)),
            duplicate=float(got.get("duplicate", 0.0)),
            seed=None if "seed" not in got else int(got["seed"]),
            stop=None if "stop" not in got else int(got["stop"]),
            resume=None if "resume" not in got else float(got["resume"]) / 1000.0,
        )
        if not spec.shapes_traffic and spec.stop is None:
            return None
        return spec

    def text(self) -> str:
        """The text form (``parse(spec.text()) == spec``)."""
        parts = []
        for key in _INJECT_KEYS:
            v = getattr(self, key)
            if v is None or (key not in ("seed", "stop") and v == 0):
                continue
            if key in ("delay", "jitter", "resume"):
                parts.append(f"{key}={v * 1000.0:g}")
            else:
                parts.append(f"{key}={v:g}" if isinstance(v, float) else f"{key}={v}")
        return ",".join(parts) or "off"


class Injector:
    """Puts this process's outgoing messages late, out of order and twice (fault injection).

    :meth:`put` takes the key and a function that sends the message; a daemon thread calls
    it when the message is due (one heap of due times: messages put together go out
    together, each ``delay`` after its put, never one sleep after another). The messages of
    one key keep their order. Counts: ``messages`` (put through here), ``delayed`` (put > 0 s
    late), ``held_back`` (drawn for reordering), ``overtaken`` (sent after a message that
    was put later), ``duplicated``, ``max_delay_ms`` (the largest delay drawn),
    ``late_mean_ms`` / ``late_max_ms`` (how long past its due time a send started: this
    thread's wake-up, what the emulation adds to the delay asked for).
    """

    def __init__(self, spec: InjectSpec, role: str) -> None:
        self.spec = spec
        self._rng = (
            random.Random(f"bipform-inject/{spec.seed}/{role}")
            if spec.seed is not None
            else random.Random()
        )
        self._heap: list[tuple[float, int, Callable[[], None]]] = []
        self._seq = 0
        self._sent_seq = -1
        self._in_flight = 0
        self._last_due: dict[str, float] = {}
        self._cv = threading.Condition()
        self._closed = False
        self.counts: dict[str, Any] = {
            "messages": 0,
            "delayed": 0,
            "held_back": 0,
            "overtaken": 0,
            "duplicated": 0,
            "max_delay_ms": 0.0,
            "late_mean_ms": 0.0,
            "late_max_ms": 0.0,
        }
        self._late_sum = 0.0  # seconds past their due time, summed over the sends
        self._sends = 0
        self._thread = threading.Thread(target=self._run, name="bipform-inject", daemon=True)
        self._thread.start()

    def put(self, key: str, send: Callable[[], None]) -> None:
        s, rng, c = self.spec, self._rng, self.counts
        now = time.monotonic()
        with self._cv:
            head = self._heap[0][0] if self._heap else math.inf
            d = s.delay + (rng.random() * s.jitter if s.jitter else 0.0)
            if s.reorder and rng.random() < s.reorder:
                d += s.delay + s.jitter + 0.001
                c["held_back"] += 1
            due = max(now + d, self._last_due.get(key, 0.0))
            self._push(due, send)
            if s.duplicate and rng.random() < s.duplicate:
                due += rng.random() * s.jitter if s.jitter else 0.0
                self._push(due, send)
                c["duplicated"] += 1
            self._last_due[key] = due
            c["messages"] += 1
            late = due - now
            if late > 0:
                c["delayed"] += 1
                c["max_delay_ms"] = max(c["max_delay_ms"], round(late * 1000.0, 3))
            if self._heap[0][0] < head:  # due before what the thread waits for: wake it
                self._cv.notify_all()

    def _push(self, due: float, send: Callable[[], None]) -> None:
        heapq.heappush(self._heap, (due, self._seq, send))
        self._seq += 1
        self._in_flight += 1

    def _run(self) -> None:
        while True:
            with self._cv:
                while True:
                    if self._heap:
                        wait = self._heap[0][0] - time.monotonic()
                        if wait <= 0:
                            _, seq, send = heapq.heappop(self._heap)
                            break
                        self._cv.wait(wait)
                    elif self._closed:
                        return
                    else:
                        self._cv.wait()
                if seq < self._sent_seq:
                    self.counts["overtaken"] += 1
                self._sent_seq = max(self._sent_seq, seq)
                # what the emulation adds on top of the delay asked for: this thread's
                # wake-up past the due time (on the step's critical path, README
                # "Performance"); ``wait`` is the last one, <= 0
                c, late = self.counts, -wait
                self._late_sum += late
                self._sends += 1
                c["late_mean_ms"] = round(self._late_sum / self._sends * 1000.0, 3)
                if late * 1000.0 > c["late_max_ms"]:
                    c["late_max_ms"] = round(late * 1000.0, 3)
            try:
                send()
            except Exception:  # noqa: BLE001 - the session went away: nothing to send to
                pass
            with self._cv:
                self._in_flight -= 1
                self._cv.notify_all()

    def flush(self, timeout: float) -> bool:
        """Wait (bounded) until every message put so far has been sent."""
        deadline = time.monotonic() + timeout
        with self._cv:
            while self._in_flight > 0:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cv.wait(left)
        return True

    def close(self, timeout: float = 1.0) -> None:
        """Send what is pending (bounded by ``timeout``), then stop the thread."""
        self.flush(timeout)
        with self._cv:
            self._closed = True
            self._heap.clear()
            self._cv.notify_all()


class InjectedPublisher:
    """A publisher whose puts go through an :class:`Injector` (same ``put`` / ``undeclare``)."""

    def __init__(self, pub: Any, key: str, injector: Injector) -> None:
        self._pub = pub
        self._key = key
        self._inj = injector

    def put(self, data: bytes) -> None:
        pub = self._pub
        self._inj.put(self._key, lambda: pub.put(data))

    def undeclare(self) -> None:
        self._pub.undeclare()


_RESUME_HELPER = (
    "import os, signal, sys, time\n"
    "pid, due = int(sys.argv[1]), float(sys.argv[2])\n"
    "time.sleep(max(due - time.monotonic(), 0.0))\n"
    "if os.getppid() == pid:\n"
    "    os.kill(pid, signal.SIGCONT)\n"
)


def self_stop(spec: InjectSpec, k: int, log: Callable[[str], None], name: str) -> dict[str, Any]:
    """``--inject stop=K``: stop this process (SIGSTOP) between U(K) and eta(K+1); with
    ``spec.resume`` a helper process continues it (SIGCONT) that many seconds later.
    Returns what STATS reports (``stopped_at``, ``stopped_s``)."""
    helper = None
    if spec.resume is not None:
        helper = subprocess.Popen(
            [
                sys.executable,
                "-c",
                _RESUME_HELPER,
                str(os.getpid()),
                repr(time.monotonic() + spec.resume),
            ],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            close_fds=True,
        )
    log(
        f"bipform {name}: step {k}: stopping this process (SIGSTOP, --inject stop={k})"
        + (f"; resumed in {spec.resume * 1000:g} ms" if spec.resume else "")
    )
    t0 = time.monotonic()
    os.kill(os.getpid(), signal.SIGSTOP)
    stopped = time.monotonic() - t0
    if helper is not None:
        try:
            helper.wait(timeout=5.0)
        except subprocess.TimeoutExpired:
            helper.kill()
    return {"stopped_at": k, "stopped_s": round(stopped, 4)}
