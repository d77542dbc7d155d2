"""A terminal progress bar as a run observer: what the run is doing from its first second
(loading, building FMUs, starting and joining the controllers), then steps, steps/s and the
current max |e_i|.

The rate is the one the summary prints (``RunResult.steps_per_second``): steps completed per
second of the lock-step loop, counted from the "step" phase, the instant the master starts
its first step (the start-up is shown as phases, not averaged into the rate).
"""

from __future__ import annotations

import sys
import threading
import time
from typing import TextIO

import numpy as np

from .observers import RunInfo, RunResult, StepRecord

__all__ = ["ProgressBar"]


class ProgressBar:
    """Redraws at most ~10 times a second on a terminal; silent when not a terminal.

    ``phase(name, detail)`` (the master's ``on_phase``) shows ``detail`` with the seconds
    spent in it, redrawn every second by a small thread until the next phase or step.
    """

    def __init__(
        self, stream: TextIO | None = None, *, force: bool = False, width: int = 30
    ) -> None:
        self.stream = stream or sys.stderr
        self.enabled = force or (hasattr(self.stream, "isatty") and self.stream.isatty())
        self.width = width
        self._t0 = 0.0
        self._last = 0.0
        self._K = 1
        self._label = ""
        self._lock = threading.Lock()
        self._phase: tuple[str, float] | None = None
        self._ticker: threading.Thread | None = None
        self._stop = threading.Event()
        self._closed = False

    # -- phases before the first step -----------------------------------------------------
    def phase(self, name: str, detail: str) -> None:
        """The run is in phase ``name`` ("load", "build", "start"; "step" starts the rate)."""
        now = time.perf_counter()
        if name == "step":
            self._t0 = self._last = now
            with self._lock:
                self._phase = None
            return
        if not self.enabled:
            return
        with self._lock:
            self._phase = (detail, now)
            self._draw_phase(now)
        if self._ticker is None:
            self._ticker = threading.Thread(target=self._tick, name="bipform-progress", daemon=True)
            self._ticker.start()

    def _draw_phase(self, now: float) -> None:
        if self._phase is None:
            return
        detail, since = self._phase
        prefix = f"{self._label} " if self._label else ""
        self.stream.write(f"\r{prefix}{detail} ... {now - since:.0f} s\033[K")
        self.stream.flush()

    def _tick(self) -> None:
        while not self._stop.wait(1.0):
            with self._lock:
                if self._phase is None:
                    continue
                self._draw_phase(time.perf_counter())

    # -- observer protocol ----------------------------------------------------------------
    def start(self, info: RunInfo) -> None:
        self._t0 = self._last = time.perf_counter()
        self._K = max(1, info.steps)
        self._label = f"{info.scenario.name} [{info.transport}]"

    def step_complete(self, k: int, rec: StepRecord) -> None:
        if not self.enabled:
            return
        now = time.perf_counter()
        if now - self._last < 0.1 and k + 1 < self._K:
            return
        self._last = now
        done = k + 1
        frac = done / self._K
        bar = "#" * int(frac * self.width)
        rate = done / max(now - self._t0, 1e-9)
        err = max(float(np.max(np.abs(e))) for e in rec.e) if rec.e else 0.0
        with self._lock:
            self._phase = None
            self.stream.write(
                f"\r{self._label} [{bar:<{self.width}}] {done}/{self._K} "
                f"{rate:,.0f} steps/s  max|e| {err:.2e}\033[K"
            )
            self.stream.flush()

    def finish(self, result: RunResult) -> None:
        self.close()

    def close(self) -> None:
        """Stop redrawing and end the line (idempotent; also for a run that never started)."""
        self._stop.set()
        if self._ticker is not None:
            self._ticker.join(timeout=2.0)
            self._ticker = None
        if self.enabled and not self._closed:
            self.stream.write("\n")
            self.stream.flush()
        self._closed = True
