"""A follower's plant made of several FMUs: components, connections, stepped in a fixed order.

A :class:`PlantSystem` is what one follower's plant is when it is more than one FMU: e.g.
one SISO FMU per axis of a 2-D vehicle, or an actuator FMU whose output drives a vehicle FMU.
It is plain data (frozen, validated at construction):

- :class:`Component`: a name (unique in the system, no ``.``), an ``.fmu`` file and its
  parameter bindings (start values set before initialisation);
- :class:`Port`: ``component.variable`` (the variable name may itself hold dots, as in
  Modelica's ``mass.s``: the component is what comes before the first dot);
- :class:`Connection`: an output port feeding an input port through the linear
  transformation ``dst = factor * src + offset`` (SSP's LinearTransformation; 1 and 0 by
  default);
- the follower's u[1..m] (``inputs``: component input ports), y[1..p] (``outputs``: component
  output ports) and optionally x (``states``) for law (16).

Every component input is set either by the follower's u or by exactly one connection (or
left at its start value). The connections must not form a loop: :attr:`PlantSystem.order`
is the topological order of the components (ties in declaration order), and a loop is
refused (:class:`AlgebraicLoopError` naming the components on it) -- bipform steps a
follower's components one after the other and solves no algebraic loops.

:class:`SystemPlant` steps a system as one lock-step plant
(:class:`~bipform.orchestrator.plants.fmu.Plant`):

- ``get()``: every component's outputs as they are now; (y, x) from the mapped ports;
- ``set_inputs(u)``: u on the follower's input ports, then, component by component in
  :attr:`PlantSystem.order`, its connected inputs from its sources' outputs read now
  (after the sources' own inputs of this step: feedthrough through a chain is exact);
- ``get_outputs()``: y now; ``do_step(k)``: doStep of every component, in order.

Each component is an :class:`~bipform.orchestrator.plants.fmu.FmuPlant` named
``<follower>.<component>`` (its errors name the follower, the component and the FMU).
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ...errors import BipformError

__all__ = [
    "PlantSystemError",
    "AlgebraicLoopError",
    "Component",
    "Port",
    "Connection",
    "PlantSystem",
    "SystemPlant",
]

_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_-]*$")


class PlantSystemError(BipformError, ValueError):
    """A follower's plant system is malformed (names, ports, connections)."""


class AlgebraicLoopError(PlantSystemError):
    """The connections inside a follower's plant system form a loop (named in the message)."""

    def __init__(self, message: str, *, loop: tuple[str, ...]) -> None:
        super().__init__(message)
        self.loop = loop


@dataclass(frozen=True)
class Component:
    """One FMU of a follower's plant system.

    name : unique in the system; letters, digits, ``_`` and ``-`` (no ``.``).
    path : the ``.fmu`` file.
    parameters : (variable, value) bindings set before initialisation, in order.
    """

    name: str
    path: str
    parameters: tuple[tuple[str, float], ...] = ()

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not _NAME.match(self.name):
            raise PlantSystemError(
                f"component name {self.name!r}: expected letters, digits, '_' or '-' "
                "(starting with a letter or '_'; no '.', which separates component and variable)"
            )
        if not isinstance(self.path, str) or not self.path:
            raise PlantSystemError(f"component {self.name}: path: expected an .fmu file")
        object.__setattr__(
            self, "parameters", tuple((str(k), float(v)) for k, v in self.parameters)
        )


@dataclass(frozen=True)
class Port:
    """``component.variable``: a variable of one component."""

    component: str
    variable: str

    @classmethod
    def parse(cls, text: str, *, where: str = "port") -> Port:
        """``"comp.var"`` -> Port("comp", "var"); the variable may hold further dots."""
        if not isinstance(text, str) or "." not in text:
            raise PlantSystemError(f"{where}: expected 'component.variable', got {text!r}")
        comp, var = text.split(".", 1)
        if not comp or not var:
            raise PlantSystemError(f"{where}: expected 'component.variable', got {text!r}")
        return cls(comp, var)

    def __str__(self) -> str:
        return f"{self.component}.{self.variable}"


@dataclass(frozen=True)
class Connection:
    """``dst = factor * src + offset`` each step (src an output, dst an input port)."""

    src: Port
    dst: Port
    factor: float = 1.0
    offset: float = 0.0

    def __post_init__(self) -> None:
        for nm in ("factor", "offset"):
            v = float(getattr(self, nm))
            if not np.isfinite(v):
                raise PlantSystemError(f"connection {self.src} -> {self.dst}: {nm} must be finite")
            object.__setattr__(self, nm, v)


@dataclass(frozen=True)
class PlantSystem:
    """Several FMUs making one follower's plant (see the module docstring).

    components : in declaration order (the tie-break of :attr:`order`).
    connections : inside the system, each ``src`` an output and ``dst`` an input port.
    inputs : the follower's u[1..m], each a component input port.
    outputs : the follower's y[1..p], each a component output port.
    states : optionally the follower's x (law (16)), component output or local ports.
    """

    components: tuple[Component, ...]
    connections: tuple[Connection, ...] = ()
    inputs: tuple[Port, ...] = ()
    outputs: tuple[Port, ...] = ()
    states: tuple[Port, ...] = ()

    def __post_init__(self) -> None:
        for nm in ("components", "connections", "inputs", "outputs", "states"):
            object.__setattr__(self, nm, tuple(getattr(self, nm)))
        if not self.components:
            raise PlantSystemError("a plant system needs at least one component")
        names = [c.name for c in self.components]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise PlantSystemError(f"components: the name {dup[0]!r} is used twice")
        known = set(names)

        def check(port: Port, where: str) -> None:
            if port.component not in known:
                raise PlantSystemError(
                    f"{where}: {port}: no component {port.component!r} "
                    f"(components: {', '.join(names)})"
                )

        driven: dict[Port, str] = {}
        for j, p in enumerate(self.inputs):
            check(p, f"inputs[{j}]")
            if p in driven:
                raise PlantSystemError(f"inputs[{j}]: {p} is mapped twice")
            driven[p] = f"u[{j + 1}]"
        for key in ("outputs", "states"):
            for j, p in enumerate(getattr(self, key)):
                check(p, f"{key}[{j}]")
        for j, c in enumerate(self.connections):
            check(c.src, f"connections[{j}].from")
            check(c.dst, f"connections[{j}].to")
            if c.dst in driven:
                raise PlantSystemError(
                    f"connections[{j}]: {c.dst} is already set by {driven[c.dst]}; "
                    "an input takes one source"
                )
            driven[c.dst] = f"connection from {c.src}"
        self.order  # noqa: B018 - refuses a loop at construction

    @property
    def order(self) -> tuple[str, ...]:
        """The components in stepping order (sources before the components they feed).

        Raises :class:`AlgebraicLoopError` naming the loop when the connections form one.
        """
        names = [c.name for c in self.components]
        succ: dict[str, list[str]] = {n: [] for n in names}
        indeg = dict.fromkeys(names, 0)
        for c in self.connections:
            a, b = c.src.component, c.dst.component
            if b not in succ[a]:
                succ[a].append(b)
                indeg[b] += 1
        out: list[str] = []
        ready = [n for n in names if indeg[n] == 0]
        while ready:
            n = ready.pop(0)
            out.append(n)
            for b in succ[n]:
                indeg[b] -= 1
                if indeg[b] == 0:
                    ready.append(b)
                    ready.sort(key=names.index)
        if len(out) < len(names):
            loop = _find_loop({n: succ[n] for n in names if n not in out})
            raise AlgebraicLoopError(
                "connections: the components form a loop "
                + " -> ".join([*loop, loop[0]])
                + ": bipform steps a follower's components one after the other and solves "
                "no algebraic loops; break the loop (move the feedback into the controller, "
                "or export the loop as one FMU)",
                loop=tuple(loop),
            )
        return tuple(out)

    def component(self, name: str) -> Component:
        for c in self.components:
            if c.name == name:
                return c
        raise PlantSystemError(f"no component {name!r}")

    @property
    def paths(self) -> tuple[str, ...]:
        return tuple(c.path for c in self.components)

    def label(self) -> str:
        """``a.fmu + b.fmu`` (for messages)."""
        return " + ".join(f"{c.name}={Path(c.path).name}" for c in self.components)


def _find_loop(succ: dict[str, list[str]]) -> list[str]:
    """One cycle of a graph in which every node lies on or leads into a cycle."""
    start = next(iter(succ))
    path: list[str] = []
    n = start
    while n not in path:
        path.append(n)
        n = next(b for b in succ[n] if b in succ)
    return path[path.index(n) :]


class SystemPlant:
    """A :class:`PlantSystem` as one lock-step plant (see the module docstring).

    Parameters
    ----------
    system : the follower's plant system.
    name : the follower (participant) name; components are ``<name>.<component>``.
    Ts : the communication step (seconds).
    start_values : extra bindings ``{"component.variable": value}`` (after the components').
    """

    def __init__(
        self,
        system: PlantSystem,
        name: str,
        *,
        Ts: float,
        start_values: dict[str, float] | None = None,
        has_feedthrough: bool = True,
    ) -> None:
        from .fmu import FmuPlant
        from .thirdparty import _fmu_plant_class

        self.system = system
        self.name = name
        self.Ts = float(Ts)
        self.has_feedthrough = has_feedthrough
        extra: dict[str, dict[str, float]] = {}
        for key, v in (start_values or {}).items():
            p = Port.parse(key, where=f"{name}: parameter")
            extra.setdefault(p.component, {})[p.variable] = float(v)
        order = system.order
        self._order = order
        # per component: its input variables (u ports, then connected ones) and output ones
        ins: dict[str, list[str]] = {c: [] for c in order}
        outs: dict[str, list[str]] = {c: [] for c in order}

        def add(d: dict[str, list[str]], p: Port) -> int:
            lst = d[p.component]
            if p.variable not in lst:
                lst.append(p.variable)
            return lst.index(p.variable)

        self._u_at = [(p.component, add(ins, p)) for p in system.inputs]
        self._conn: dict[str, list[tuple[int, str, int, float, float]]] = {c: [] for c in order}
        conn_src = []
        for c in system.connections:
            conn_src.append((c, add(outs, c.src)))
        for c, si in conn_src:
            di = add(ins, c.dst)
            self._conn[c.dst.component].append((di, c.src.component, si, c.factor, c.offset))
        self._y_at = [(p.component, add(outs, p)) for p in system.outputs]
        self._x_at = [(p.component, add(outs, p)) for p in system.states]
        self.plants: dict[str, FmuPlant] = {}
        for cname in order:
            comp = system.component(cname)
            sv = dict(comp.parameters)
            sv.update(extra.get(cname, {}))
            self.plants[cname] = _fmu_plant_class(comp.path)(
                comp.path,
                f"{name}.{cname}",
                inputs=ins[cname],
                outputs=outs[cname],
                Ts=Ts,
                start_values=sv,
                has_feedthrough=True,
            )
        self._u = {c: np.zeros(len(ins[c])) for c in order}
        self._o: dict[str, np.ndarray] = {c: np.zeros(len(outs[c])) for c in order}
        self.nu, self.ny, self.nx = len(system.inputs), len(system.outputs), len(system.states)

    # -- lifecycle ---------------------------------------------------------------------------
    def setup(self) -> None:
        done = []
        try:
            for c in self._order:
                self.plants[c].setup()
                done.append(c)
        except BaseException:
            for c in done:
                self.plants[c].terminate()
            raise

    def terminate(self) -> None:
        for c in self._order:
            self.plants[c].terminate()

    # -- hot loop ----------------------------------------------------------------------------
    def _pick(self, at: Sequence[tuple[str, int]]) -> np.ndarray:
        return np.array([self._o[c][i] for c, i in at], dtype=float)

    def get(self) -> tuple[np.ndarray, np.ndarray]:
        for c in self._order:
            self._o[c] = self.plants[c].get()[0]
        return self._pick(self._y_at), self._pick(self._x_at)

    def set_inputs(self, u: np.ndarray) -> None:
        u = np.asarray(u, dtype=float)
        for (c, i), v in zip(self._u_at, u, strict=True):
            self._u[c][i] = v
        for c in self._order:
            buf = self._u[c]
            for di, src, si, factor, offset in self._conn[c]:
                buf[di] = factor * self._o[src][si] + offset
            p = self.plants[c]
            if buf.size:
                p.set_inputs(buf)
                self._o[c] = p.get_outputs()

    def get_outputs(self) -> np.ndarray:
        return self._pick(self._y_at)

    def do_step(self, k: int) -> None:
        for c in self._order:
            self.plants[c].do_step(k)

    # -- FMU state (identification experiments) -------------------------------------------
    @property
    def can_save_state(self) -> bool:
        return all(p.can_save_state for p in self.plants.values())

    def save_state(self) -> Any:
        return {c: self.plants[c].save_state() for c in self._order}

    def restore_state(self, state: Any, k: int) -> None:
        for c in self._order:
            self.plants[c].restore_state(state[c], k)

    def free_state(self, state: Any) -> None:
        for c in self._order:
            self.plants[c].free_state(state[c])
