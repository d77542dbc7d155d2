"""Plain data of a bipartite formation scenario: plants, leader, signed links, design settings.

Everything here is numpy-only and immutable (frozen dataclasses, read-only arrays), so a
scenario can be shared between threads, hashed into a log and compared bit for bit.
The loader that builds these from TOML lives in :mod:`bipform.orchestrator.spec`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

__all__ = [
    "Law",
    "Follower",
    "Leader",
    "Link",
    "GainSetting",
    "ObserverSetting",
    "DesignSettings",
    "RunSettings",
    "Scenario",
    "FmuRef",
    "frozen_array",
]

Law = Literal["state", "output"]


def frozen_array(value: object, ndim: int | None = None) -> np.ndarray:
    """Return a read-only float64 copy of ``value`` (optionally reshaped to ``ndim``)."""
    arr = np.array(value, dtype=np.float64)
    if ndim == 2 and arr.ndim == 1:
        arr = arr.reshape(1, -1) if arr.size else arr.reshape(0, 0)
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True)
class FmuRef:
    """A third-party FMU standing in for a follower plant.

    ``inputs`` / ``outputs`` map the FMU's variable names to u[1..m] / y[1..p] (zero-order hold
    on the inputs, outputs sampled at k*Ts); ``states`` optionally maps variables to x for law
    (16). ``model`` is ``"given"`` (A, B, C, D in the spec) or ``"identify"`` (bipform
    identifies a discrete-time model at Ts around the operating point ``u_op``).

    ``u_op`` / ``y_op``: the operating point (the plant is affine around it, see
    :class:`Follower`); ``y_op`` given is taken as the equilibrium output instead of the one
    identification finds. ``system``: when several FMUs make the plant, a
    :class:`bipform.orchestrator.plants.system.PlantSystem` (then ``path`` is ``""`` and the
    names are ``component.variable``).
    """

    path: str
    inputs: tuple[str, ...]
    outputs: tuple[str, ...]
    states: tuple[str, ...] = ()
    parameters: tuple[tuple[str, float], ...] = ()
    model: str = "identify"
    order: int | None = None
    u_op: tuple[float, ...] | None = None
    max_fit_error: float = 0.05
    identify_steps: int = 200
    y_op: tuple[float, ...] | None = None
    system: Any = None  # PlantSystem (orchestrator layer; typed loosely: numpy-only here)

    @property
    def files(self) -> tuple[str, ...]:
        """Every .fmu file of the plant (one, or the system's components in order)."""
        return tuple(self.system.paths) if self.system is not None else (self.path,)

    @property
    def label(self) -> str:
        """``FMU a.fmu`` or ``system x=a.fmu + y=b.fmu`` (for messages)."""
        if self.system is not None:
            return f"system {self.system.label()}"
        return f"FMU {self.path.replace(chr(92), '/').rsplit('/', 1)[-1]}"


@dataclass(frozen=True)
class Follower:
    """Follower plant (5): ``x(k+1) = A x + B u``, ``y = C x + D u``; offset ``delta`` (7).

    Shapes: A (n, n), B (n, m), C (p, n), D (p, m), x0 (n,), delta (p,).

    With an operating point (``u_op`` (m,), ``y_op`` (p,); None: zero) the plant is affine,

        x(k+1) = A x(k) + B (u(k) - u_op),   y(k) = C x(k) + D (u(k) - u_op) + y_op,

    x is the deviation state, u and y are absolute: the design works on the deviations,
    the controller applies u_op + (its deviation input) and the formation (9) is in the
    absolute outputs, i.e. in deviations the offset is delta - y_op.
    ``K1``, ``K2``, ``K3``, ``Gamma``, ``gamma`` and ``mu`` are optional per-agent
    overrides of the design settings (given gains).
    """

    name: str
    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    x0: np.ndarray
    delta: np.ndarray
    K1: np.ndarray | None = None
    K2: np.ndarray | None = None
    K3: np.ndarray | None = None
    Gamma: np.ndarray | None = None
    gamma: float | None = None
    mu: float | None = None
    xhat0: np.ndarray | None = None
    eta0: np.ndarray | None = None
    fmu: FmuRef | None = None
    fit: dict | None = None  # identification report (third-party FMUs)
    u_op: np.ndarray | None = None
    y_op: np.ndarray | None = None

    @property
    def affine(self) -> bool:
        """True when the plant has a nonzero operating point (u_op or y_op)."""
        return bool(
            (self.u_op is not None and np.any(self.u_op != 0))
            or (self.y_op is not None and np.any(self.y_op != 0))
        )

    @property
    def u_offset(self) -> np.ndarray:
        """u_op, or zeros (m,)."""
        return np.zeros(self.m) if self.u_op is None else np.asarray(self.u_op, dtype=float)

    @property
    def y_offset(self) -> np.ndarray:
        """y_op, or zeros (p,)."""
        return np.zeros(self.p) if self.y_op is None else np.asarray(self.y_op, dtype=float)

    @property
    def needs_model(self) -> bool:
        """True while a third-party FMU's linear model still has to be identified."""
        return self.D.size == 0  # an identified static plant has A (0, 0) but D (p, m)

    @property
    def n(self) -> int:
        return int(self.A.shape[0])

    @property
    def m(self) -> int:
        return int(self.B.shape[1])

    @property
    def p(self) -> int:
        return int(self.C.shape[0])


@dataclass(frozen=True)
class Leader:
    """Leader / exosystem (6): ``r(k+1) = S r``, ``y_r = C r``; shapes S (h, h), C (p, h)."""

    S: np.ndarray
    C: np.ndarray
    r0: np.ndarray

    @property
    def h(self) -> int:
        return int(self.S.shape[0])

    @property
    def p(self) -> int:
        return int(self.C.shape[0])


@dataclass(frozen=True)
class Link:
    """Signed link ``src -> dst`` of the augmented digraph (node 0 is the leader).

    ``weight`` is a_{dst,src}; a pinning gain is the link ``0 -> i`` of weight ``d_i g_i``.
    """

    src: int
    dst: int
    weight: float


@dataclass(frozen=True)
class GainSetting:
    """How one family of gains is designed.

    method: ``"lqr"`` / ``"dare"`` (weights Q, R), ``"place"`` (poles) or ``"given"``
    (the per-follower matrices are used as they are).
    """

    method: str
    Q: np.ndarray | None = None
    R: np.ndarray | None = None
    poles: tuple[complex, ...] | None = None


@dataclass(frozen=True)
class ObserverSetting:
    """Distributed observer gains of (16): H given (default C_r), F by DARE (17)/(19) or given."""

    H: np.ndarray | None = None
    F: np.ndarray | None = None
    F_method: str = "dare"
    Q: np.ndarray | None = None
    R: np.ndarray | None = None


@dataclass(frozen=True)
class DesignSettings:
    K1: GainSetting = field(default_factory=lambda: GainSetting("lqr"))
    observer: ObserverSetting = field(default_factory=ObserverSetting)
    Gamma: GainSetting = field(default_factory=lambda: GainSetting("dare"))
    gamma: float = 1.0
    mu: str = "formula"


@dataclass(frozen=True)
class RunSettings:
    steps: int = 200
    Ts: float = 0.1
    law: Law = "state"


@dataclass(frozen=True)
class Scenario:
    """A whole bipartite formation problem: what a spec file describes."""

    name: str
    leader: Leader
    followers: tuple[Follower, ...]
    links: tuple[Link, ...]
    design: DesignSettings = field(default_factory=DesignSettings)
    run: RunSettings = field(default_factory=RunSettings)
    description: str = ""
    source: str = field(default="", compare=False)
    text: str = field(default="", repr=False, compare=False)

    @property
    def N(self) -> int:
        return len(self.followers)

    @property
    def p(self) -> int:
        return self.leader.p

    @property
    def h(self) -> int:
        return self.leader.h
