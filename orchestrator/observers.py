"""What the lock-step master hands its observers (MCAP logger, progress bar, tests).

Call order (libcosim's observer idea): ``start(info)`` once, ``step_complete(k, rec)`` for
k = 0, 1, ... in order, then ``finish(result)`` exactly once on every exit path (success,
error, Ctrl-C). Time is the integer step k; seconds are ``k * info.Ts``, nanoseconds
``k * info.Ts_ns``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from ..agents.control.design import Design
from ..agents.control.model import Law, Scenario

__all__ = [
    "FmuInfo",
    "RunInfo",
    "StepRecord",
    "RunResult",
    "Observer",
    "FORMATION_TOL",
    "THIRDPARTY_TOL",
    "formation_converged",
]


@dataclass(frozen=True)
class FmuInfo:
    """One FMU of the run: participant name ("leader", follower names), file, hash, XML."""

    participant: str
    path: str
    sha256: str
    model_description: str


@dataclass(frozen=True)
class RunInfo:
    run_id: str
    scenario: Scenario
    design: Design
    law: Law
    steps: int
    Ts: float
    transport: str
    spec_text: str
    spec_path: str
    fmus: tuple[FmuInfo, ...] = ()
    versions: dict[str, str] = field(default_factory=dict)
    forced: bool = False

    @property
    def Ts_ns(self) -> int:
        return int(round(self.Ts * 1e9))

    def time_ns(self, k: int) -> int:
        return k * self.Ts_ns


@dataclass(frozen=True)
class StepRecord:
    """Every signal of step k; lists are per agent (index i-1).

    x_i(k), y_i(k) (read after u_i(k) was set: direct feedthrough included), u_i(k),
    eta_i(k), xhat_i(k) (law 50, else None), e_i(k) = y_i - d_i y_r - delta_i, and r(k).
    """

    k: int
    r: np.ndarray
    x: list[np.ndarray]
    y: list[np.ndarray]
    u: list[np.ndarray]
    eta: list[np.ndarray]
    xhat: list[np.ndarray] | None
    e: list[np.ndarray]


@dataclass
class RunResult:
    """How a run ended. ``completed`` = number of finished steps (0..completed-1 logged)."""

    status: str  # "ok" | "error" | "interrupted"
    completed: int
    error: str | None = None
    stats: dict[str, Any] = field(default_factory=dict)
    max_error_final: float | None = None
    converged: bool | None = None
    steps_per_second: float | None = None
    log_path: str | None = None


#: "converged": max_i |e_i(K-1)| below this for bipform's own plants (run summary = verify)
FORMATION_TOL = 1e-6
#: ... and below this for third-party plants (identified models: a nonlinear plant keeps a
#: residual); ``bipform verify --tol-thirdparty`` defaults to it
THIRDPARTY_TOL = 0.1


def formation_converged(final_errors: Sequence[float], third_party: Sequence[bool]) -> bool:
    """The one rule of "formation converged": each agent's max|e_i(K-1)| below its tolerance."""
    return all(
        math.isfinite(e) and e < (THIRDPARTY_TOL if tp else FORMATION_TOL)
        for e, tp in zip(final_errors, third_party, strict=True)
    )


class Observer(Protocol):
    def start(self, info: RunInfo) -> None: ...

    def step_complete(self, k: int, rec: StepRecord) -> None: ...

    def finish(self, result: RunResult) -> None: ...
