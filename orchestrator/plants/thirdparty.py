"""Third-party FMUs as follower plants: inspect them, check the mapping, identify their model.

A scenario's follower may be any Co-Simulation FMU (``[[followers]] fmu = {...}``): its
variables are mapped to u and y, and its linear model at Ts is either given in the spec
(``model = "given"``) or identified here (``model = "identify"``):

1. :func:`check_follower_fmu` refuses, before anything runs, an FMU that bipform cannot step:
   Model Exchange only, no binary for this platform, a mapped name that does not exist, a
   variable of the wrong causality or type (an Integer or Boolean mapped as u), an array.
2. :func:`identify_follower` runs experiments on the FMU through the lock-step wrapper
   (:class:`~bipform.orchestrator.plants.fmu.FmuPlant`, same step semantics as the run: u held
   over [k Ts, (k+1) Ts), y sampled at k Ts after setting u(k)): a free run at the operating
   point ``u_op``, then for each input j the pulses u(0) = u_op +- a_j e_j (central
   differences: even-order nonlinearity cancels), then a random validation sequence. Every
   experiment starts from the FMU's state at t = 0: saved once and restored
   (getFMUstate / setFMUstate) when the FMU supports it -- checked by repeating the free run --
   otherwise a fresh instance per experiment. The Markov parameters go to ERA
   (:mod:`bipform.agents.control.identify`); the model is refused when its validation fit is worse
   than ``fmu.max_fit_error`` or an output does not respond to the inputs.
3. :func:`resolve_scenario` does this for every follower that needs it and returns the
   scenario ready for :func:`~bipform.agents.control.design.design`.

:func:`inspect_fmu` / :func:`inspect_main` are ``bipform fmus inspect FMU``.

pythonfmu FMUs run only inside a Python host process (fmpy in-process is fine). Their binary
(pythonfmu 0.7) double-frees a static at process exit when the library is still loaded, which
aborts the process ("corrupted double-linked list") after everything else has finished;
:func:`pythonfmu_exit_guard` releases that static at interpreter exit, and is installed as soon
as this module meets a pythonfmu FMU.
"""

from __future__ import annotations

import argparse
import atexit
import ctypes
import dataclasses
import json
import math
import os
import shutil
import sys
import tempfile
import time
import zipfile
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ...agents.control.identify import (
    IdentificationError,
    estimate_operating_point,
    fit_errors,
    identify_from_pulses,
    simulate_lti,
)
from ...agents.control.model import Follower, Scenario, frozen_array
from ...errors import BipformError, ParticipantError
from .fmu import PlantValueError, read_fmu_description

if TYPE_CHECKING:
    from .fmu import FmuPlant
    from .system import SystemPlant

__all__ = [
    "IdentificationError",
    "ThirdPartyFmuError",
    "VariableInfo",
    "FmuInspection",
    "inspect_fmu",
    "inspect_main",
    "check_follower_fmu",
    "check_follower_plant",
    "PlantInspection",
    "follower_plant",
    "identify_follower",
    "check_given_model",
    "resolve_scenario",
    "identification_metadata",
    "apply_identification",
    "pythonfmu_exit_guard",
    "PULSE_FRACTION",
]

#: pulse amplitude a_j = PULSE_FRACTION * (the input's nominal value, default 1)
PULSE_FRACTION = 1e-3
#: validation inputs are held for this fraction of the experiment length (at least one step)
VALIDATION_HOLD = 1 / 40
_REAL_TYPES = {"Real", "Float64"}
EPS = float(np.finfo(float).eps)


class ThirdPartyFmuError(BipformError, ValueError):
    """A third-party FMU cannot stand in for a follower (interface, platform, mapping)."""


# ---------------------------------------------------------------------------- inspection


@dataclass(frozen=True)
class VariableInfo:
    name: str
    causality: str
    variability: str
    type: str
    value_reference: int
    start: str | None = None
    unit: str | None = None
    nominal: str | None = None
    min: str | None = None
    max: str | None = None
    shape: tuple[int, ...] = ()
    description: str = ""

    @property
    def is_real(self) -> bool:
        return self.type in _REAL_TYPES

    @property
    def is_scalar(self) -> bool:
        return not self.shape


@dataclass(frozen=True)
class FmuInspection:
    """What an FMU offers a lock-step master, and whether it can be a follower (and why not)."""

    path: str
    fmi_version: str
    model_name: str
    generation_tool: str
    description: str
    guid: str
    co_simulation: bool
    model_exchange: bool
    model_identifier: str | None
    platforms: tuple[str, ...]
    this_platform: str
    binary_here: bool
    loads_here: bool | None
    load_error: str
    sources: bool
    can_handle_variable_step: bool | None
    fixed_step: float | None
    default_step: float | None
    can_get_set_state: bool
    can_serialize_state: bool
    needs_execution_tool: bool
    variables: tuple[VariableInfo, ...]
    reasons: tuple[str, ...] = field(default=())
    scheduled_execution: bool = False

    @property
    def usable(self) -> bool:
        return not self.reasons

    @property
    def python_host(self) -> bool:
        """A pythonfmu FMU: its binary needs a Python host process."""
        return self.generation_tool.lower().startswith("pythonfmu")

    def by_causality(self, causality: str) -> list[VariableInfo]:
        return [v for v in self.variables if v.causality == causality]

    def variable(self, name: str) -> VariableInfo | None:
        for v in self.variables:
            if v.name == name:
                return v
        return None

    def to_json(self) -> dict[str, Any]:
        out = dataclasses.asdict(self)
        out["usable"] = self.usable
        out["python_host"] = self.python_host
        return out

    def report(self) -> str:
        """The readable text ``bipform fmus inspect`` prints."""

        def yn(v: bool | None) -> str:
            return "unknown" if v is None else ("yes" if v else "no")

        kinds = []
        if self.co_simulation:
            kinds.append(f"Co-Simulation (modelIdentifier {self.model_identifier})")
        if self.model_exchange:
            kinds.append(
                "Model Exchange" + ("" if self.co_simulation else " (integrated by fmpy's CVode)")
            )
        if self.scheduled_execution:
            kinds.append("Scheduled Execution")
        lines = [
            f"FMU          {self.path}",
            f"model        {self.model_name}  (FMI {self.fmi_version}"
            + (f", generated by {self.generation_tool})" if self.generation_tool else ")"),
        ]
        if self.description:
            lines.append(f"description  {self.description}")
        lines.append(
            f"kind         {' + '.join(kinds) if kinds else 'none declared'}"
            f"   [CS: {yn(self.co_simulation)}, ME: {yn(self.model_exchange)}"
            + (", SE: yes]" if self.scheduled_execution else "]")
        )
        here = "binary present" if self.binary_here else "NO binary"
        if self.binary_here:
            if self.loads_here is True:
                here += ", loads here"
            elif self.loads_here is False:
                here += f", does NOT load here ({self.load_error})"
            else:
                here += ", load not tried"
        plats = ", ".join(self.platforms) if self.platforms else "none"
        if self.sources:
            plats += " (+ C sources)"
        lines.append(f"platforms    {plats}; this platform {self.this_platform}: {here}")
        if self.python_host:
            lines.append(
                "             pythonfmu FMU: its binary runs only inside a Python host "
                "process (bipform runs it in-process through fmpy)"
            )
        if self.needs_execution_tool:
            lines.append("             needsExecutionTool = true")
        fixed = f"{self.fixed_step:g} s" if self.fixed_step is not None else "not declared"
        dflt = f"{self.default_step:g} s" if self.default_step is not None else "not declared"
        lines.append(
            f"step size    canHandleVariableCommunicationStepSize: "
            f"{yn(self.can_handle_variable_step)}; fixed internal step: {fixed}; "
            f"default experiment step: {dflt}"
        )
        lines.append(
            f"FMU state    canGetAndSetFMUstate: {yn(self.can_get_set_state)}; "
            f"canSerializeFMUstate: {yn(self.can_serialize_state)}"
        )
        lines.append(f"variables    {len(self.variables)}")
        order = {
            "input": 0,
            "output": 1,
            "parameter": 2,
            "calculatedParameter": 3,
            "structuralParameter": 4,
            "local": 5,
            "independent": 6,
        }
        rows = []
        for v in sorted(
            self.variables, key=lambda v: (order.get(v.causality, 9), v.value_reference)
        ):
            typ = v.type + (f"[{'x'.join(map(str, v.shape))}]" if v.shape else "")
            start = ("" if v.start is None else v.start) + (f" {v.unit}" if v.unit else "")
            rows.append((v.name, v.causality, v.variability, typ, start))
        head = ("name", "causality", "variability", "type", "start")
        widths = [max(len(r[c]) for r in [head, *rows]) for c in range(4)]
        for r in [head, *rows]:
            lines.append(
                ("  " + "  ".join(f"{r[c]:<{widths[c]}}" for c in range(4)) + "  " + r[4]).rstrip()
            )

        def shown(v: VariableInfo) -> str:  # arrays map whole or by element (u[1])
            return v.name + (f"[{'x'.join(map(str, v.shape))}]" if v.shape else "")

        ins = [shown(v) for v in self.by_causality("input") if v.is_real]
        outs = [shown(v) for v in self.by_causality("output") if v.is_real]
        if self.usable:
            lines.append(
                f"follower     usable: yes -- real inputs (u): {', '.join(ins)}; "
                f"real outputs (y): {', '.join(outs)}"
            )
        else:
            lines.append("follower     usable: NO")
            lines += [f"  - {r}" for r in self.reasons]
        return "\n".join(lines)


def _binary_dir(fmi_version: str) -> str:
    import fmpy

    return fmpy.platform_tuple if fmi_version.startswith("3") else fmpy.platform


def _try_load(path: Path, member: str, fmi3: bool, kind: str = "cs") -> tuple[bool, str]:
    """Extract one binary and dlopen it; (loads, error). ``kind``: cs, me or se."""
    import _ctypes

    tmp = tempfile.mkdtemp(prefix="bipform-inspect-")
    try:
        with zipfile.ZipFile(path) as z:
            target = Path(tmp) / Path(member).name
            target.write_bytes(z.read(member))
        try:
            lib = ctypes.CDLL(str(target))
        except OSError as exc:
            return False, str(exc).replace(str(target), Path(member).name)
        symbol = {
            "cs": "fmi3DoStep" if fmi3 else "fmi2DoStep",
            "me": "fmi3GetContinuousStateDerivatives" if fmi3 else "fmi2GetDerivatives",
            "se": "fmi3ActivateModelPartition",
        }[kind]
        try:
            getattr(lib, symbol)
            ok, err = True, ""
        except AttributeError:
            ok, err = False, f"{Path(member).name} exports no {symbol}"
        try:
            _ctypes.dlclose(lib._handle)
        except OSError:  # pragma: no cover - a pinned library stays loaded, harmless
            pass
        return ok, err
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def inspect_fmu(path: str | Path, *, load: bool = True) -> FmuInspection:
    """Read an FMU and report what a lock-step master needs to know (see the module docstring).

    ``load``: also dlopen the binary of this platform (extracted to a temporary folder) to
    tell whether it runs here. Raises :class:`ThirdPartyFmuError` if the file is not an FMU.
    """
    import fmpy

    path = Path(path)
    if not path.is_file():
        raise ThirdPartyFmuError(f"FMU file not found: {path}")
    try:
        md = read_fmu_description(path)
        with zipfile.ZipFile(path) as z:
            names = z.namelist()
    except (ValueError, OSError, zipfile.BadZipFile) as exc:
        raise ThirdPartyFmuError(str(exc)) from None
    if (md.generationTool or "").lower().startswith("pythonfmu"):
        pythonfmu_exit_guard()
    fmi3 = md.fmiVersion.startswith("3")
    cs = md.coSimulation
    me = md.modelExchange
    se = getattr(md, "scheduledExecution", None)
    iface = cs or me or se
    ident = iface.modelIdentifier if iface is not None else None
    kind = "cs" if cs is not None else ("me" if me is not None else "se")
    plats = sorted(
        {
            n.split("/")[1]
            for n in names
            if n.startswith("binaries/") and n.count("/") >= 2 and not n.endswith("/")
        }
    )
    sources = any(n.startswith("sources/") and n.endswith(".c") for n in names)
    here = _binary_dir(md.fmiVersion)
    member = f"binaries/{here}/{ident}{fmpy.sharedLibraryExtension}" if ident else ""
    binary_here = bool(member) and member in names
    loads: bool | None = None
    load_error = ""
    if binary_here and load:
        loads, load_error = _try_load(path, member, fmi3, kind)
    by_vr = {int(v.valueReference): v for v in md.modelVariables}
    variables = tuple(_variable_info(v, by_vr) for v in md.modelVariables)
    de = md.defaultExperiment
    default_step = float(de.stepSize) if de is not None and de.stepSize not in (None, "") else None
    fixed = getattr(cs, "fixedInternalStepSize", None) if cs is not None else None
    ins = FmuInspection(
        path=str(path),
        fmi_version=md.fmiVersion,
        model_name=md.modelName or "",
        generation_tool=md.generationTool or "",
        description=md.description or "",
        guid=md.guid or "",
        co_simulation=cs is not None,
        model_exchange=me is not None,
        model_identifier=ident,
        platforms=tuple(plats),
        this_platform=here,
        binary_here=binary_here,
        loads_here=loads,
        load_error=load_error,
        sources=sources,
        can_handle_variable_step=bool(cs.canHandleVariableCommunicationStepSize)
        if cs is not None
        else None,
        fixed_step=float(fixed) if fixed not in (None, "") else None,
        default_step=default_step,
        can_get_set_state=bool(getattr(iface, "canGetAndSetFMUstate", False)),
        can_serialize_state=bool(getattr(iface, "canSerializeFMUstate", False)),
        needs_execution_tool=bool(getattr(iface, "needsExecutionTool", False)),
        variables=variables,
        scheduled_execution=se is not None,
    )
    return dataclasses.replace(ins, reasons=tuple(_general_problems(ins)))


def _variable_info(v: Any, by_vr: dict[int, Any]) -> VariableInfo:
    from .fmu import variable_shape

    shape = variable_shape(v, by_vr)  # dimensions by structural parameters resolved
    return VariableInfo(
        name=v.name,
        causality=str(v.causality or "local"),
        variability=str(v.variability or "continuous"),
        type=str(v.type),
        value_reference=int(v.valueReference),
        start=None if v.start is None else str(v.start),
        unit=v.unit
        or (
            v.declaredType.unit
            if getattr(v, "declaredType", None) is not None
            and getattr(v.declaredType, "unit", None)
            else None
        ),
        nominal=None if v.nominal is None else str(v.nominal),
        min=None if v.min is None else str(v.min),
        max=None if v.max is None else str(v.max),
        shape=shape,
        description=v.description or "",
    )


def _general_problems(ins: FmuInspection) -> list[str]:
    """Why this FMU cannot be a follower at all (independent of a mapping)."""
    name = Path(ins.path).name
    out = []
    steppable = ins.co_simulation or ins.model_exchange
    if not steppable:
        kind = (
            "Scheduled Execution only (no <CoSimulation> or <ModelExchange>)"
            if ins.scheduled_execution
            else "of no FMI interface (no <CoSimulation>, <ModelExchange> or <ScheduledExecution>)"
        )
        out.append(
            f"{name} is {kind}: bipform advances a follower with doStep (Co-Simulation) or "
            "integrates it (Model Exchange); export the model as one of those"
        )
    if steppable and not ins.binary_here:
        has = ", ".join(ins.platforms) if ins.platforms else "no binaries at all"
        hint = (
            f"; it has C sources: build the binary with `fmpy compile {name}`"
            if ins.sources
            else ""
        )
        out.append(
            f"{name} has no binary for this platform ({ins.this_platform}; "
            f"binaries/ holds: {has}){hint}"
        )
    elif ins.loads_here is False:
        out.append(f"the {ins.this_platform} binary of {name} does not load here: {ins.load_error}")
    for causality, role in (("input", "u"), ("output", "y")):
        real = [v for v in ins.by_causality(causality) if v.is_real]
        if not real:
            out.append(
                f"{name} has no real-valued {causality} variable ({role} needs at least one)"
            )
    return out


# ---------------------------------------------------------------------------- mapping check


def _fmu_label(f: Follower) -> str:
    assert f.fmu is not None
    return f"follower {f.name}: {f.fmu.label}"


def check_follower_fmu(follower: Follower, Ts: float | None = None) -> FmuInspection:
    """Refuse (with every problem named) an FMU that cannot be stepped as this follower.

    Checks the interface (Co-Simulation, a binary for this platform that loads), and the
    mapping: each of ``fmu.inputs`` an existing scalar Real (FMI 3 Float64) variable of
    causality input, each of ``fmu.outputs`` / ``fmu.states`` one of causality output (or
    local) and not constant, each parameter a Real parameter. With ``Ts``, an FMU that declares
    a fixed internal step must divide it. Returns the inspection (for a plant system: the
    first component's; :func:`check_follower_plant` returns all of them).
    """
    return check_follower_plant(follower, Ts).inspections[0][1]


@dataclass(frozen=True)
class PlantInspection:
    """A follower's FMU(s) checked: each component's inspection and the follower's u variables.

    inspections : ((component name, or "" for a single FMU), inspection) in system order.
    input_vars : the variables behind u[1..m], in order (their nominal and range scale the
        identification experiments).
    """

    inspections: tuple[tuple[str, FmuInspection], ...]
    input_vars: tuple[VariableInfo, ...]
    input_labels: tuple[str, ...] = ()
    output_labels: tuple[str, ...] = ()

    @property
    def can_get_set_state(self) -> bool:
        return all(ins.can_get_set_state for _, ins in self.inspections)

    @property
    def generation_tool(self) -> str:
        tools = dict.fromkeys(ins.generation_tool for _, ins in self.inspections)
        return ", ".join(t for t in tools if t)


def check_follower_plant(follower: Follower, Ts: float | None = None) -> PlantInspection:
    """:func:`check_follower_fmu` for one FMU or every component of a plant system."""
    ref = follower.fmu
    if ref is None:
        raise ThirdPartyFmuError(f"follower {follower.name}: has no fmu mapping")
    label = _fmu_label(follower)
    problems: list[str] = []
    found: list[tuple[str, FmuInspection]] = []
    parts: list[tuple[str, str, Sequence[str], Sequence[str], Sequence[str], list[str]]]
    if ref.system is None:
        parts = [
            ("", ref.path, ref.inputs, ref.outputs, ref.states, [k for k, _ in ref.parameters])
        ]
    else:
        sysm = ref.system
        parts = []
        extra = [k for k, _ in ref.parameters]
        for c in sysm.components:

            def mine(ports: Sequence[Any], c: Any = c) -> list[str]:
                return [p.variable for p in ports if p.component == c.name]

            parts.append(
                (
                    c.name,
                    c.path,
                    mine(sysm.inputs)
                    + [x.dst.variable for x in sysm.connections if x.dst.component == c.name],
                    list(  # an output may feed y and connections: checked once
                        dict.fromkeys(
                            mine(sysm.outputs)
                            + [
                                x.src.variable
                                for x in sysm.connections
                                if x.src.component == c.name
                            ]
                        )
                    ),
                    mine(sysm.states),
                    [k for k, _ in c.parameters]
                    + [k.split(".", 1)[1] for k in extra if k.split(".", 1)[0] == c.name],
                )
            )
    for comp, fpath, ins_, outs, states, params in parts:
        try:
            ins = inspect_fmu(fpath)
        except ThirdPartyFmuError as exc:
            raise ThirdPartyFmuError(f"follower {follower.name}: {exc}") from None
        found.append((comp, ins))
        where = f"component {comp}: " if comp else ""
        problems += [where + p for p in _mapping_problems(ins, ins_, outs, states, params, Ts)]
    if problems:
        raise ThirdPartyFmuError(f"{label} cannot be used: " + "; ".join(problems))
    by_comp = dict(found)

    def values(names: Sequence[str], ports: Sequence[Any] | None):
        pairs = (
            [("", v) for v in names]
            if ports is None
            else [(p.component, p.variable) for p in ports]
        )
        out_vars: list[VariableInfo] = []
        labels: list[str] = []
        for (comp, nm), shown in zip(pairs, names, strict=True):
            v, labs = _resolve(by_comp[comp], nm)
            assert v is not None  # checked above
            out_vars += [v] * len(labs)
            labels += [shown + lab[len(nm) :] for lab in labs]
        return out_vars, labels

    sysm = ref.system
    input_vars, in_labels = values(ref.inputs, None if sysm is None else sysm.inputs)
    _, out_labels = values(ref.outputs, None if sysm is None else sysm.outputs)
    p = int(np.asarray(follower.delta).size)
    count = []
    if len(out_labels) != p:
        count.append(
            f"fmu.outputs maps {len(out_labels)} values ({', '.join(out_labels)}), the "
            f"formation has p = {p} outputs"
        )
    if ref.u_op is not None and len(ref.u_op) != len(in_labels):
        count.append(
            f"fmu.u_op has {len(ref.u_op)} values, fmu.inputs maps {len(in_labels)} "
            f"({', '.join(in_labels)})"
        )
    if count:
        raise ThirdPartyFmuError(f"{label} cannot be used: " + "; ".join(count))
    return PlantInspection(
        inspections=tuple(found),
        input_vars=tuple(input_vars),
        input_labels=tuple(in_labels),
        output_labels=tuple(out_labels),
    )


def _resolve(ins: FmuInspection, name: str) -> tuple[VariableInfo | None, list[str]]:
    """The variable behind a mapped name and one label per value it carries.

    ``name``: a variable (an FMI 3 array: all its values, ``name[1]``, ``name[2]``, ...), or
    an element ``u[i]`` / ``u[i,j]`` (1-based) of an FMI 3 array variable ``u``.
    """
    v = ins.variable(name)
    if v is not None:
        if v.is_scalar:
            return v, [name]
        size = int(np.prod(v.shape))
        return v, [f"{name}[{i}]" for i in range(1, max(size, 0) + 1)]
    if not ins.fmi_version.startswith("3") or not name.endswith("]") or "[" not in name:
        return None, []
    base, _, idx = name[:-1].rpartition("[")
    v = ins.variable(base)
    try:
        ix = [int(t) for t in idx.split(",")]
    except ValueError:
        return None, []
    if v is None or len(ix) != len(v.shape) or any(not 1 <= i <= n for i, n in zip(ix, v.shape)):
        return None, []
    return v, [name]


def _mapping_problems(
    ins: FmuInspection,
    inputs: Sequence[str],
    outputs: Sequence[str],
    states: Sequence[str],
    parameters: Sequence[str],
    Ts: float | None,
) -> list[str]:
    """Every problem of mapping these variables of one FMU (interface problems included)."""
    fname = Path(ins.path).name
    problems = list(_general_problems(ins))
    if ins.co_simulation or ins.model_exchange:
        problems = [p for p in problems if "real-valued" not in p]

        def check(names: Sequence[str], key: str, causalities: tuple[str, ...]) -> None:
            seen = set()
            avail = [v.name for v in ins.variables if v.causality in causalities]
            for nm in names:
                if nm in seen:
                    problems.append(f"fmu.{key}: {nm!r} is mapped twice")
                    continue
                seen.add(nm)
                v, _ = _resolve(ins, nm)
                if v is None:
                    problems.append(
                        f"fmu.{key}: {fname} has no variable {nm!r} "
                        f"(its {'/'.join(causalities)} variables: "
                        f"{', '.join(avail) if avail else 'none'})"
                    )
                    continue
                if v.causality not in causalities:
                    problems.append(
                        f"fmu.{key}: variable {nm!r} of {fname} has causality "
                        f"{v.causality}, expected {' or '.join(causalities)}"
                    )
                if not v.is_real:
                    problems.append(
                        f"fmu.{key}: variable {nm!r} of {fname} is {v.type}, expected "
                        f"Real (FMI 3: Float64): bipform exchanges u and y as real values"
                    )
                elif v.name == nm and not v.is_scalar and any(d < 0 for d in v.shape):
                    problems.append(
                        f"fmu.{key}: array {nm!r} of {fname} has dimensions {list(v.shape)} "
                        "that cannot be resolved (a structural parameter without a start value)"
                    )
                if key != "inputs" and key != "parameters" and v.variability == "constant":
                    problems.append(
                        f"fmu.{key}: variable {nm!r} of {fname} is constant: it "
                        "cannot respond to the input"
                    )

        check(inputs, "inputs", ("input",))
        check(outputs, "outputs", ("output", "local"))
        check(states, "states", ("output", "local"))
        check(parameters, "parameters", ("parameter", "input"))
        if Ts is not None and ins.fixed_step:
            ratio = Ts / ins.fixed_step
            if abs(ratio - round(ratio)) > 1e-9 * max(1.0, ratio):
                problems.append(
                    f"{fname} declares a fixed internal step {ins.fixed_step:g} s "
                    f"that does not divide Ts = {Ts:g} s"
                )
    return problems


# ---------------------------------------------------------------------------- experiments


#: what to change when identification diverges (the FMU's outputs blow up or the fit fails)
_DIVERGE_HINT = (
    "the plant is unstable or its integration is (a stiff model integrated explicitly at "
    "Ts = {Ts:g} s) -- use a smaller Ts (run.Ts) or fewer steps (fmu.identify_steps), "
    "another operating point (fmu.u_op, at an equilibrium), or other FMU parameters "
    "(fmu.parameters)"
)


def follower_plant(follower: Follower, Ts: float, *, states: bool = True) -> FmuPlant | SystemPlant:
    """The lock-step plant of a third-party follower: its FMU, or its plant system.

    ``states``: also read the mapped states (law (16)); not set up yet.
    """
    from .system import PlantSystem, SystemPlant

    ref = follower.fmu
    if ref is None:
        raise ThirdPartyFmuError(f"follower {follower.name}: has no fmu mapping")
    if ref.system is not None:
        sysm = ref.system
        if not states and sysm.states:
            sysm = PlantSystem(
                components=sysm.components,
                connections=sysm.connections,
                inputs=sysm.inputs,
                outputs=sysm.outputs,
            )
        return SystemPlant(sysm, follower.name, Ts=Ts, start_values=dict(ref.parameters))
    return _fmu_plant_class(ref.path)(
        ref.path,
        follower.name,
        inputs=list(ref.inputs),
        outputs=list(ref.outputs),
        states=list(ref.states) if states else [],
        Ts=Ts,
        start_values=dict(ref.parameters),
        has_feedthrough=True,
    )


def _fmu_plant_class(path: str | Path) -> type[FmuPlant]:
    """FmuPlant for a Co-Simulation FMU, MePlant (fmpy's CVode) for a Model Exchange-only one."""
    import fmpy

    from .fmu import FmuPlant
    from .me import MePlant

    try:
        md = fmpy.read_model_description(str(path), validate=False)
    except Exception:  # noqa: BLE001 - FmuPlant reports an unreadable FMU by name
        return FmuPlant
    return MePlant if md.coSimulation is None and md.modelExchange is not None else FmuPlant


class _Rig:
    """Runs experiments of K steps on one FMU, each from the FMU's state at t = 0.

    With ``use_state`` the instance set up first is kept and its t = 0 state restored before
    every experiment; otherwise each experiment gets a fresh instance.
    """

    def __init__(self, follower: Follower, Ts: float, use_state: bool) -> None:
        self.f = follower
        self.Ts = Ts
        self.use_state = use_state
        assert follower.fmu is not None
        self.p = int(np.asarray(follower.delta).size)
        self.plant: FmuPlant | SystemPlant | None = None
        self.state: Any = None
        self.note = ""
        self.experiments = 0

    def _new_plant(self) -> FmuPlant | SystemPlant:
        p = follower_plant(self.f, self.Ts, states=False)
        p.setup()
        return p

    def run(self, U: np.ndarray, label: str) -> np.ndarray:
        K = U.shape[0]
        try:
            if self.use_state and self.plant is not None:
                p = self.plant
                p.restore_state(self.state, 0)
            else:
                self.close()
                p = self.plant = self._new_plant()
                if self.use_state:
                    try:
                        self.state = p.save_state()
                    except Exception as exc:  # noqa: BLE001 - fmpy: FMICallException
                        self.use_state = False
                        self.note = f"getFMUstate failed ({exc}): a fresh instance per experiment"
            Y = np.empty((K, self.p))
            for k in range(K):
                p.set_inputs(U[k])
                Y[k] = p.get_outputs()
                p.do_step(k)
        except PlantValueError as exc:
            raise IdentificationError(
                f"{_fmu_label(self.f)}: identification diverged: experiment '{label}': "
                f"{exc.variable!r} = {exc.value!r} at step {exc.step} "
                f"(t = {(exc.step or 0) * self.Ts:g} s); {_DIVERGE_HINT.format(Ts=self.Ts)}"
            ) from None
        except ParticipantError as exc:
            raise ParticipantError(
                f"{_fmu_label(self.f)}: identification experiment '{label}' failed: {exc}",
                participant=self.f.name,
                step=exc.step,
            ) from None
        except BipformError:
            raise
        except Exception as exc:  # fmpy's state calls raise FMICallException (bare Exception)
            raise ParticipantError(
                f"{_fmu_label(self.f)}: identification experiment '{label}' failed: "
                f"{type(exc).__name__}: {exc}",
                participant=self.f.name,
            ) from None
        self.experiments += 1
        return Y

    def close(self) -> None:
        p, self.plant = self.plant, None
        if p is None:
            return
        if self.state is not None:
            try:
                p.free_state(self.state)
            except Exception:  # noqa: BLE001 - freeing a state must not hide the real result
                pass
        self.state = None
        p.terminate()


def _input_scales(
    variables: Sequence[VariableInfo], u_op: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(pulse amplitudes a_j, validation amplitudes v_j) from each input's nominal and range."""
    a = np.empty(len(variables))
    v = np.empty(len(variables))
    for j, var in enumerate(variables):
        nm = var.name
        scale = 1.0
        if var.nominal not in (None, ""):
            try:
                scale = abs(float(var.nominal)) or 1.0
            except ValueError:
                scale = 1.0
        room = math.inf
        for bound, sign in ((var.max, 1.0), (var.min, -1.0)):
            if bound is not None and bound != "":
                try:
                    room = min(room, sign * (float(bound) - u_op[j]))
                except ValueError:
                    pass
        if room <= 0:
            raise IdentificationError(
                f"input {nm!r}: u_op = {u_op[j]:g} is on or outside its range "
                f"[{var.min}, {var.max}]"
            )
        a[j] = min(PULSE_FRACTION * scale, 0.5 * room)
        v[j] = min(scale, 0.9 * room)
    return a, v


def _validation_input(K: int, u_op: np.ndarray, amp: np.ndarray, seed: int) -> np.ndarray:
    """Piecewise-constant uniform random levels in u_op +- amp (held a few steps)."""
    rng = np.random.default_rng(seed)
    hold = max(1, int(round(K * VALIDATION_HOLD)))
    levels = rng.uniform(-1.0, 1.0, size=(-(-K // hold), len(u_op)))
    return u_op[None, :] + np.repeat(levels, hold, axis=0)[:K] * amp[None, :]


def _run_all(
    rig: _Rig, K: int, u_op: np.ndarray, a: np.ndarray, U_val: np.ndarray, names: Sequence[str]
):
    m = len(u_op)
    base_U = np.repeat(u_op[None, :], K, axis=0)
    base = rig.run(base_U, "free run at u_op")
    pulses = []
    for j in range(m):
        pair = []
        assert rig.f.fmu is not None  # only FMU followers are identified
        for s in (1.0, -1.0):
            U = base_U.copy()
            U[0, j] += s * a[j]
            pair.append(rig.run(U, f"pulse {'+' if s > 0 else '-'}{a[j]:g} on {names[j]}"))
        pulses.append(pair)
    Y_val = rig.run(U_val, "validation")
    return base, pulses, Y_val


def _report_base(follower: Follower, Ts: float, ins: PlantInspection) -> dict[str, Any]:
    from ...fmus.builder import fmu_sha256

    ref = follower.fmu
    assert ref is not None
    out: dict[str, Any] = {}
    if ref.system is not None:
        out["components"] = {
            c.name: {"fmu": c.path, "fmu_file": Path(c.path).name, "sha256": fmu_sha256(c.path)}
            for c in ref.system.components
        }
    else:
        out.update(fmu=str(ref.path), fmu_file=Path(ref.path).name, sha256=fmu_sha256(ref.path))
    if any(i.model_exchange and not i.co_simulation for _, i in ins.inspections):
        from .me import ME_RTOL, ME_SOLVER

        # Model Exchange FMUs: integrated over each Ts by fmpy's solver (said in the log)
        out["integrator"] = {"solver": ME_SOLVER, "relative_tolerance": ME_RTOL, "max_step": Ts}
    return {
        **out,
        "generation_tool": ins.generation_tool,
        "Ts": float(Ts),
        "inputs": list(ref.inputs),
        "outputs": list(ref.outputs),
        "parameters": {k: v for k, v in ref.parameters},
        "max_fit_error": float(ref.max_fit_error),
    }


def identify_follower(follower: Follower, Ts: float, *, seed: int = 0) -> Follower:
    """Identify the follower's FMU at Ts; return the follower with A, B, C, D, x0 and ``fit``.

    See the module docstring for the experiments. Raises :class:`ThirdPartyFmuError` (the FMU
    cannot be used), :class:`IdentificationError` (an output does not respond to the inputs,
    or the validation fit exceeds ``fmu.max_fit_error``) and
    :class:`~bipform.errors.ParticipantError` (the FMU failed during an experiment:
    names the experiment, the step and the FMU's log).

    ``fit`` (the identification report) holds: order and how it was chosen, the Hankel
    singular values, the model's relative Markov-parameter error, the validation fit
    (normalised RMS per output and worst), the pulse and validation amplitudes, the operating
    output y_op, how experiments were restarted, their count and the time taken.
    """
    t0 = time.perf_counter()
    ref = follower.fmu
    if ref is None:
        raise ThirdPartyFmuError(f"follower {follower.name}: has no fmu mapping to identify")
    label = _fmu_label(follower)
    ins = check_follower_plant(follower, Ts)
    if ref.states:
        raise IdentificationError(
            f'{label}: fmu.states cannot be used with model = "identify": an identified '
            "model's state has no physical meaning; drop fmu.states and use law (50), or give "
            'the model (model = "given")'
        )
    m, p, K = len(ins.input_labels), len(ins.output_labels), int(ref.identify_steps)
    in_names, out_names = ins.input_labels, ins.output_labels
    if K < 8:
        raise IdentificationError(f"{label}: fmu.identify_steps = {K} is too short (>= 8)")
    u_op = np.zeros(m) if ref.u_op is None else np.asarray(ref.u_op, dtype=float)
    try:
        a, v_amp = _input_scales(ins.input_vars, u_op)
    except IdentificationError as exc:
        raise IdentificationError(f"{label}: {exc}") from None
    U_val = _validation_input(K, u_op, v_amp, seed)

    use_state = ins.can_get_set_state
    restart = (
        "FMU state restore (getFMUstate / setFMUstate)"
        if use_state
        else "a fresh instance per experiment (the FMU cannot get/set its state)"
    )
    rig = _Rig(follower, Ts, use_state)
    try:
        base, pulses, Y_val = _run_all(rig, K, u_op, a, U_val, in_names)
        if rig.use_state:
            again = rig.run(np.repeat(u_op[None, :], K, axis=0), "free run at u_op (repeat)")
            tol = 1e-12 * max(1.0, float(np.max(np.abs(base))))
            if not np.all(np.abs(again - base) <= tol):
                rig.close()
                done = rig.experiments
                rig = _Rig(follower, Ts, False)
                rig.experiments = done
                restart = (
                    "a fresh instance per experiment (restoring the saved FMU state did "
                    "not reproduce the free run)"
                )
                base, pulses, Y_val = _run_all(rig, K, u_op, a, U_val, in_names)
    finally:
        rig.close()
    restart = rig.note or restart

    markov = np.empty((K, p, m))
    peak = np.zeros(p)
    for j, (yp, ym) in enumerate(pulses):
        markov[:, :, j] = (yp - ym) / (2.0 * a[j])
        peak = np.maximum(peak, np.max(np.abs(np.concatenate([yp, ym])), axis=0))
    for i, out in enumerate(out_names):
        resp = float(np.max(np.abs(markov[:, i, :])))
        floor = 1e3 * EPS * max(float(peak[i]), 1e-300) / float(np.min(a))
        if resp <= floor:
            raise IdentificationError(
                f"{label}: output {out!r} does not depend on the inputs {list(in_names)}: all "
                f"{K} Markov parameters (pulse responses) are ~0 (max {resp:.2g}); it is not "
                f"controllable at Ts = {Ts:g} s -- map an output that responds to u"
            )
    dead_inputs = [in_names[j] for j in range(m) if float(np.max(np.abs(markov[:, :, j]))) == 0.0]
    try:
        A, B, C, D, info = identify_from_pulses(markov, order=ref.order, **_order_rtol(ins))
    except IdentificationError as exc:
        raise IdentificationError(f"{label}: {exc}") from None
    except np.linalg.LinAlgError as exc:
        peak_all = float(np.max(np.abs(np.concatenate([base, *[y for pr in pulses for y in pr]]))))
        raise IdentificationError(
            f"{label}: identification diverged: {exc} on pulse responses reaching "
            f"{float(np.max(np.abs(markov))):.3g} (outputs up to {peak_all:.3g}) in {K} steps; "
            + _DIVERGE_HINT.format(Ts=Ts)
        ) from None

    # the operating point: x0 and y_op explaining the free run at u_op (both zero for a plant
    # at rest at zero); the model is in deviations u - u_op, y - y_op
    try:
        x0, y_op, free_res = estimate_operating_point(
            A, C, base, None if ref.y_op is None else np.asarray(ref.y_op, dtype=float)
        )
        free = simulate_lti(A, B, C, D, np.zeros((K, m)), x0)
        if float(np.linalg.norm(free)) <= 1e-9 * max(float(np.linalg.norm(Y_val)), 1e-300):
            x0 = np.zeros(A.shape[0])
        errs = fit_errors(A, B, C, D, U_val - u_op[None, :], Y_val - y_op[None, :], x0)
    except np.linalg.LinAlgError as exc:
        raise IdentificationError(
            f"{label}: identification diverged: {exc} on outputs reaching "
            f"{float(np.max(np.abs(np.concatenate([base, Y_val])))):.3g}; "
            + _DIVERGE_HINT.format(Ts=Ts)
        ) from None
    fit = float(np.max(errs))
    drift = float(np.max(np.abs(base - base[0])))
    report = _report_base(follower, Ts, ins)
    report.update(
        model="identified",
        method="ERA (Ho-Kalman) on central-difference pulse responses",
        order=info.order,
        order_rule=info.order_rule,
        hankel_sv=[float(s) for s in info.hankel_sv[: max(2 * info.order + 4, 8)]],
        markov_error=info.markov_error,
        identify_steps=K,
        u_op=[float(v) for v in u_op],
        y_op=[float(v) for v in y_op],
        y_op_source="given" if ref.y_op is not None else "identified",
        free_run_start=[float(v) for v in base[0]],
        free_run_drift=drift,
        free_run_residual=free_res,
        pulse_amplitude=[float(v) for v in a],
        validation_amplitude=[float(v) for v in v_amp],
        validation_seed=int(seed),
        fit_error=fit,
        fit_error_per_output={o: float(e) for o, e in zip(out_names, errs, strict=True)},
        x0_estimated=bool(np.any(x0 != 0)),
        inputs_without_effect=dead_inputs,
        restart=restart,
        experiments=rig.experiments,
        elapsed_s=time.perf_counter() - t0,
    )
    if not math.isfinite(fit) or fit > ref.max_fit_error:
        sv = info.hankel_sv
        tail = f"{sv[info.order] / sv[0]:.2g}" if len(sv) > info.order and sv[0] > 0 else "0"
        raise IdentificationError(
            f"{label}: the identified model (order {info.order}, {info.order_rule}; next "
            f"Hankel singular value {tail} of the first) fits the validation run with a "
            f"normalised RMS error of {fit:.3g} (worst output "
            f"{out_names[int(np.argmax(errs))]!r}) > fmu.max_fit_error = {ref.max_fit_error:g}. "
            f"Found: operating point u_op = {_fmt(u_op)}, y_op = {_fmt(y_op)} "
            f"({'given' if ref.y_op is not None else 'identified'}); the free run at u_op "
            f"starts at {_fmt(base[0])} and drifts by {drift:.3g} (model residual "
            f"{free_res:.2g}); the Markov-parameter error of the model is "
            f"{info.markov_error:.2g}. The plant is nonlinear over the validation range "
            f"(+- {_fmt(v_amp)} around u_op), or needs another order (fmu.order), "
            "operating point (fmu.u_op, fmu.y_op) or experiment length (fmu.identify_steps); "
            "or raise fmu.max_fit_error"
        )
    ops: dict[str, Any] = {}
    if np.any(u_op != 0):
        ops["u_op"] = frozen_array(u_op)
    if np.any(y_op != 0):
        ops["y_op"] = frozen_array(y_op)
    return dataclasses.replace(
        follower,
        A=frozen_array(A),
        B=frozen_array(B),
        C=frozen_array(C),
        D=frozen_array(D),
        x0=frozen_array(x0),
        fit=report,
        **ops,
    )


def _order_rtol(ins: PlantInspection) -> dict[str, float]:
    """The automatic-order threshold: a Model Exchange FMU's pulses carry integration noise."""
    if any(i.model_exchange and not i.co_simulation for _, i in ins.inspections):
        from .me import ME_ORDER_RTOL

        return {"rtol": ME_ORDER_RTOL}
    return {}


def _fmt(v: Any) -> str:
    return "[" + ", ".join(f"{float(x):.4g}" for x in np.atleast_1d(v)) + "]"


def check_given_model(follower: Follower, Ts: float, *, seed: int = 0) -> Follower:
    """Check a spec-given model against its FMU on a random validation run; add the report.

    The model (A, B, C, D, x0) is kept; raises :class:`IdentificationError` when its fit is
    worse than ``fmu.max_fit_error`` (or the sizes do not match the mapping).
    """
    t0 = time.perf_counter()
    ref = follower.fmu
    if ref is None:
        raise ThirdPartyFmuError(f"follower {follower.name}: has no fmu mapping to check")
    label = _fmu_label(follower)
    ins = check_follower_plant(follower, Ts)
    m, p, K = len(ins.input_labels), len(ins.output_labels), int(ref.identify_steps)
    out_names = ins.output_labels
    if follower.m != m or follower.p != p:
        raise IdentificationError(
            f"{label}: the given model has m = {follower.m} inputs and p = {follower.p} outputs, "
            f"the mapping {m} and {p}"
        )
    u_op = np.zeros(m) if ref.u_op is None else np.asarray(ref.u_op, dtype=float)
    try:
        _, v_amp = _input_scales(ins.input_vars, u_op)
    except IdentificationError as exc:
        raise IdentificationError(f"{label}: {exc}") from None
    U_val = _validation_input(K, u_op, v_amp, seed)
    rig = _Rig(follower, Ts, False)
    try:
        Y_val = rig.run(U_val, "validation of the given model")
    finally:
        rig.close()
    errs = fit_errors(
        follower.A,
        follower.B,
        follower.C,
        follower.D,
        U_val - follower.u_offset[None, :],
        Y_val - follower.y_offset[None, :],
        follower.x0,
    )
    fit = float(np.max(errs))
    report = _report_base(follower, Ts, ins)
    report.update(
        model="given",
        order=follower.n,
        identify_steps=K,
        u_op=[float(v) for v in u_op],
        y_op=[float(v) for v in follower.y_offset],
        validation_amplitude=[float(v) for v in v_amp],
        validation_seed=int(seed),
        fit_error=fit,
        fit_error_per_output={o: float(e) for o, e in zip(out_names, errs, strict=True)},
        experiments=1,
        elapsed_s=time.perf_counter() - t0,
    )
    if not math.isfinite(fit) or fit > ref.max_fit_error:
        raise IdentificationError(
            f"{label}: the given model does not match the FMU: normalised RMS error {fit:.3g} on "
            f"the validation run (worst output {out_names[int(np.argmax(errs))]!r}) > "
            f"fmu.max_fit_error = {ref.max_fit_error:g}; fix A, B, C, D, x0 or use "
            'model = "identify"'
        )
    return dataclasses.replace(follower, fit=report)


def resolve_scenario(scenario: Scenario, *, seed: int = 0) -> Scenario:
    """The scenario with every third-party follower's model identified (or checked).

    Followers without an FMU are kept as they are; ``model = "identify"`` followers get their
    identified model (:func:`identify_follower`); ``model = "given"`` followers keep their
    model and get a fit report (:func:`check_given_model`). Returns a new scenario (text and
    source unchanged), ready for :func:`~bipform.agents.control.design.design`.
    """
    Ts = scenario.run.Ts
    out = []
    for f in scenario.followers:
        if f.fmu is None or f.fit is not None:
            out.append(f)
        elif f.needs_model:
            out.append(identify_follower(f, Ts, seed=seed))
        else:
            out.append(check_given_model(f, Ts, seed=seed))
    return dataclasses.replace(scenario, followers=tuple(out))


# ---------------------------------------------------------------------------- log metadata


def identification_metadata(scenario: Scenario) -> dict[str, str]:
    """{follower name: JSON of its identified model and fit report} for an MCAP metadata record.

    Only followers whose model was identified; :func:`apply_identification` restores them
    into a scenario parsed from the log's embedded spec.
    """
    out = {}
    for f in scenario.followers:
        if f.fit is not None and f.fit.get("model") == "identified":
            out[f.name] = json.dumps(
                {
                    "A": f.A.tolist(),
                    "B": f.B.tolist(),
                    "C": f.C.tolist(),
                    "D": f.D.tolist(),
                    "x0": f.x0.tolist(),
                    "fit": f.fit,
                    **({"u_op": f.u_op.tolist()} if f.u_op is not None else {}),
                    **({"y_op": f.y_op.tolist()} if f.y_op is not None else {}),
                },
                sort_keys=True,
            )
    return out


def apply_identification(scenario: Scenario, metadata: dict[str, str]) -> Scenario:
    """Fill the identified models of :func:`identification_metadata` into ``scenario``."""
    out = []
    for f in scenario.followers:
        if f.name in metadata and f.needs_model:
            d = json.loads(metadata[f.name])
            D = frozen_array(d["D"], 2)
            n = len(d["A"])  # n = 0 (a static plant): B (0, m), C (p, 0) from D's shape
            f = dataclasses.replace(
                f,
                A=frozen_array(np.reshape(d["A"], (n, n)), 2),
                B=frozen_array(np.reshape(d["B"], (n, D.shape[1])), 2),
                C=frozen_array(np.reshape(d["C"], (D.shape[0], n)), 2),
                D=D,
                x0=frozen_array(d["x0"]),
                fit=d.get("fit"),
                u_op=frozen_array(d["u_op"]) if "u_op" in d else None,
                y_op=frozen_array(d["y_op"]) if "y_op" in d else None,
            )
        out.append(f)
    return dataclasses.replace(scenario, followers=tuple(out))


# ---------------------------------------------------------------------------- pythonfmu


_GUARD = {"installed": False}


def pythonfmu_exit_guard() -> None:
    """Install (once) the atexit hook that makes pythonfmu FMU binaries exit cleanly.

    pythonfmu 0.7's binary keeps a static ``std::shared_ptr`` whose destructor runs at
    process exit *before* the library's own ``__attribute__((destructor))``, which then
    assigns to the destroyed pointer: a double free that corrupts the heap and aborts the
    process at exit (measured: "corrupted double-linked list", SIGABRT, after the work is
    done). At interpreter exit this hook calls the library's exported
    ``finalizePythonInterpreter()`` itself, for every pythonfmu binary still mapped, so the
    pointer is empty before the C++ destructors run. Linux only (Windows uses DllMain).
    """
    if _GUARD["installed"] or not sys.platform.startswith("linux"):
        return
    _GUARD["installed"] = True
    atexit.register(_release_pythonfmu_libraries)


def _release_pythonfmu_libraries() -> None:
    try:
        with open("/proc/self/maps", encoding="utf-8", errors="replace") as fh:
            lines = fh.readlines()
    except OSError:
        return
    seen: set[str] = set()
    for line in lines:
        parts = line.split(None, 5)
        if len(parts) < 6:
            continue
        path = parts[5].strip()
        if path.endswith(" (deleted)"):
            path = path[: -len(" (deleted)")]
        if path in seen or not path.endswith(".so") or "/binaries/" not in path:
            continue
        seen.add(path)
        try:
            lib = ctypes.CDLL(path, mode=os.RTLD_NOLOAD | os.RTLD_NOW)
            fn = lib.finalizePythonInterpreter
        except (OSError, AttributeError):
            continue
        fn.restype = None
        fn.argtypes = []
        fn()


# ---------------------------------------------------------------------------- CLI


def inspect_main(argv: Sequence[str] | None = None) -> int:
    """``bipform fmus inspect FMU [--json] [--no-load]``.

    Exit 0: usable as a follower; 1: not usable, or not a readable FMU; 2: usage error.
    """
    ap = argparse.ArgumentParser(
        prog="bipform fmus inspect",
        description="Show what an FMU offers a lock-step master (FMI version, CS/ME, platforms, "
        "variables, step size and state capabilities) and whether it can be a follower.",
    )
    ap.add_argument("fmu", help="the .fmu file")
    ap.add_argument("--json", action="store_true", help="print the inspection as JSON")
    ap.add_argument(
        "--no-load", action="store_true", help="do not try to load this platform's binary"
    )
    ap.add_argument("--debug", action="store_true", help="show tracebacks")
    try:
        args = ap.parse_args(list(argv) if argv is not None else None)
    except SystemExit as exc:
        return int(exc.code) if isinstance(exc.code, int) else 2
    try:
        ins = inspect_fmu(args.fmu, load=not args.no_load)
    except BipformError as exc:
        if args.debug:
            import traceback

            traceback.print_exc()
        print(f"error: {exc}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(ins.to_json(), indent=2))
    else:
        print(ins.report())
    return 0 if ins.usable else 1
