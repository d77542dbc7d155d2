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
    estimate_initial_state,
    fit_errors,
    identify_from_pulses,
    simulate_lti,
)
from ...agents.control.model import Follower, Scenario, frozen_array
from ...errors import BipformError, ParticipantError

if TYPE_CHECKING:
    from .fmu import FmuPlant

__all__ = [
    "IdentificationError",
    "ThirdPartyFmuError",
    "VariableInfo",
    "FmuInspection",
    "inspect_fmu",
    "inspect_main",
    "check_follower_fmu",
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
            kinds.append("Model Exchange")
        lines = [
            f"FMU          {self.path}",
            f"model        {self.model_name}  (FMI {self.fmi_version}"
            + (f", generated by {self.generation_tool})" if self.generation_tool else ")"),
        ]
        if self.description:
            lines.append(f"description  {self.description}")
        lines.append(
            f"kind         {' + '.join(kinds) if kinds else 'none declared'}"
            f"   [CS: {yn(self.co_simulation)}, ME: {yn(self.model_exchange)}]"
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
        ins = [v.name for v in self.by_causality("input") if v.is_real and v.is_scalar]
        outs = [v.name for v in self.by_causality("output") if v.is_real and v.is_scalar]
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


def _try_load(path: Path, member: str, fmi3: bool) -> tuple[bool, str]:
    """Extract one binary and dlopen it; (loads, error)."""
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
        try:
            getattr(lib, "fmi3DoStep" if fmi3 else "fmi2DoStep")
            ok, err = True, ""
        except AttributeError:
            ok, err = (
                False,
                f"{Path(member).name} exports no {'fmi3DoStep' if fmi3 else 'fmi2DoStep'}",
            )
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
        md = fmpy.read_model_description(str(path), validate=False)
        with zipfile.ZipFile(path) as z:
            names = z.namelist()
    except Exception as exc:  # fmpy raises bare Exception types for broken archives
        raise ThirdPartyFmuError(f"{path.name}: not a readable FMU: {exc}") from None
    if (md.generationTool or "").lower().startswith("pythonfmu"):
        pythonfmu_exit_guard()
    fmi3 = md.fmiVersion.startswith("3")
    cs = md.coSimulation
    me = md.modelExchange
    ident = (
        cs.modelIdentifier if cs is not None else (me.modelIdentifier if me is not None else None)
    )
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
        loads, load_error = _try_load(path, member, fmi3)
    variables = tuple(_variable_info(v) for v in md.modelVariables)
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
        can_get_set_state=bool((cs or me).canGetAndSetFMUstate)
        if (cs or me) is not None
        else False,
        can_serialize_state=bool((cs or me).canSerializeFMUstate)
        if (cs or me) is not None
        else False,
        needs_execution_tool=bool(getattr(cs or me, "needsExecutionTool", False)),
        variables=variables,
    )
    return dataclasses.replace(ins, reasons=tuple(_general_problems(ins)))


def _variable_info(v: Any) -> VariableInfo:
    shape = tuple(int(d.start) if d.start is not None else -1 for d in (v.dimensions or []))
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
    if not ins.co_simulation:
        kind = "Model Exchange only" if ins.model_exchange else "no FMI interface declared"
        out.append(
            f"{name} is {kind} (no <CoSimulation>): bipform advances followers with "
            "doStep; export the model as a Co-Simulation FMU"
        )
    if ins.co_simulation and not ins.binary_here:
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
        elif not any(v.is_scalar for v in real):
            arrays = ", ".join(f"{v.name}[{'x'.join(map(str, v.shape))}]" for v in real)
            out.append(
                f"{name} has only array {causality} variables ({arrays}): the fmu mapping "
                f"names scalar variables, one per {role} component"
            )
    return out


# ---------------------------------------------------------------------------- mapping check


def _fmu_label(f: Follower) -> str:
    assert f.fmu is not None
    return f"follower {f.name}: FMU {Path(f.fmu.path).name}"


def check_follower_fmu(follower: Follower, Ts: float | None = None) -> FmuInspection:
    """Refuse (with every problem named) an FMU that cannot be stepped as this follower.

    Checks the interface (Co-Simulation, a binary for this platform that loads), and the
    mapping: each of ``fmu.inputs`` an existing scalar Real (FMI 3 Float64) variable of
    causality input, each of ``fmu.outputs`` / ``fmu.states`` one of causality output (or
    local) and not constant, each parameter a Real parameter. With ``Ts``, an FMU that declares
    a fixed internal step must divide it. Returns the inspection.
    """
    ref = follower.fmu
    if ref is None:
        raise ThirdPartyFmuError(f"follower {follower.name}: has no fmu mapping")
    label = _fmu_label(follower)
    try:
        ins = inspect_fmu(ref.path)
    except ThirdPartyFmuError as exc:
        raise ThirdPartyFmuError(f"follower {follower.name}: {exc}") from None
    fname = Path(ref.path).name
    problems = list(_general_problems(ins))
    if ins.co_simulation:
        problems = [p for p in problems if "real-valued" not in p and "only array" not in p]

        def check(names: Sequence[str], key: str, causalities: tuple[str, ...]) -> None:
            seen = set()
            avail = [v.name for v in ins.variables if v.causality in causalities]
            for nm in names:
                if nm in seen:
                    problems.append(f"fmu.{key}: {nm!r} is mapped twice")
                    continue
                seen.add(nm)
                v = ins.variable(nm)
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
                elif not v.is_scalar:
                    problems.append(
                        f"fmu.{key}: variable {nm!r} of {fname} is an array "
                        f"{list(v.shape)}; map scalar variables"
                    )
                if key != "inputs" and key != "parameters" and v.variability == "constant":
                    problems.append(
                        f"fmu.{key}: variable {nm!r} of {fname} is constant: it "
                        "cannot respond to the input"
                    )

        check(ref.inputs, "inputs", ("input",))
        check(ref.outputs, "outputs", ("output", "local"))
        check(ref.states, "states", ("output", "local"))
        check([k for k, _ in ref.parameters], "parameters", ("parameter", "input"))
        if Ts is not None and ins.fixed_step:
            ratio = Ts / ins.fixed_step
            if abs(ratio - round(ratio)) > 1e-9 * max(1.0, ratio):
                problems.append(
                    f"{fname} declares a fixed internal step {ins.fixed_step:g} s "
                    f"that does not divide Ts = {Ts:g} s"
                )
    if problems:
        raise ThirdPartyFmuError(f"{label} cannot be used: " + "; ".join(problems))
    return ins


# ---------------------------------------------------------------------------- experiments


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
        self.p = len(follower.fmu.outputs)
        self.plant: FmuPlant | None = None
        self.state: Any = None
        self.note = ""
        self.experiments = 0

    def _new_plant(self) -> FmuPlant:
        from .fmu import FmuPlant

        ref = self.f.fmu
        assert ref is not None
        p = FmuPlant(
            ref.path,
            self.f.name,
            inputs=list(ref.inputs),
            outputs=list(ref.outputs),
            Ts=self.Ts,
            start_values=dict(ref.parameters),
            has_feedthrough=True,
        )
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
    ins: FmuInspection, inputs: Sequence[str], u_op: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(pulse amplitudes a_j, validation amplitudes v_j) from each input's nominal and range."""
    a = np.empty(len(inputs))
    v = np.empty(len(inputs))
    for j, nm in enumerate(inputs):
        var = ins.variable(nm)
        if var is None:  # check_follower_fmu refused it already
            raise IdentificationError(f"input {nm!r}: no such variable")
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


def _run_all(rig: _Rig, K: int, u_op: np.ndarray, a: np.ndarray, U_val: np.ndarray):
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
            pair.append(
                rig.run(U, f"pulse {'+' if s > 0 else '-'}{a[j]:g} on {rig.f.fmu.inputs[j]}")
            )
        pulses.append(pair)
    Y_val = rig.run(U_val, "validation")
    return base, pulses, Y_val


def _report_base(follower: Follower, Ts: float, ins: FmuInspection) -> dict[str, Any]:
    from ...fmus.builder import fmu_sha256

    ref = follower.fmu
    assert ref is not None
    return {
        "fmu": str(ref.path),
        "fmu_file": Path(ref.path).name,
        "sha256": fmu_sha256(ref.path),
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
    ins = check_follower_fmu(follower, Ts)
    if ref.states:
        raise IdentificationError(
            f'{label}: fmu.states cannot be used with model = "identify": an identified '
            "model's state has no physical meaning; drop fmu.states and use law (50), or give "
            'the model (model = "given")'
        )
    m, p, K = len(ref.inputs), len(ref.outputs), int(ref.identify_steps)
    if K < 8:
        raise IdentificationError(f"{label}: fmu.identify_steps = {K} is too short (>= 8)")
    u_op = np.zeros(m) if ref.u_op is None else np.asarray(ref.u_op, dtype=float)
    try:
        a, v_amp = _input_scales(ins, ref.inputs, u_op)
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
        base, pulses, Y_val = _run_all(rig, K, u_op, a, U_val)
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
                base, pulses, Y_val = _run_all(rig, K, u_op, a, U_val)
    finally:
        rig.close()
    restart = rig.note or restart

    markov = np.empty((K, p, m))
    peak = np.zeros(p)
    for j, (yp, ym) in enumerate(pulses):
        markov[:, :, j] = (yp - ym) / (2.0 * a[j])
        peak = np.maximum(peak, np.max(np.abs(np.concatenate([yp, ym])), axis=0))
    for i, out in enumerate(ref.outputs):
        resp = float(np.max(np.abs(markov[:, i, :])))
        floor = 1e3 * EPS * max(float(peak[i]), 1e-300) / float(np.min(a))
        if resp <= floor:
            raise IdentificationError(
                f"{label}: output {out!r} does not depend on the inputs {list(ref.inputs)}: all "
                f"{K} Markov parameters (pulse responses) are ~0 (max {resp:.2g}); it is not "
                f"controllable at Ts = {Ts:g} s -- map an output that responds to u"
            )
    dead_inputs = [ref.inputs[j] for j in range(m) if float(np.max(np.abs(markov[:, :, j]))) == 0.0]
    try:
        A, B, C, D, info = identify_from_pulses(markov, order=ref.order)
    except IdentificationError as exc:
        raise IdentificationError(f"{label}: {exc}") from None

    # x0: the model state that explains the free run at u_op (zero for a plant at rest)
    base_U = np.repeat(u_op[None, :], K, axis=0)
    x0 = estimate_initial_state(A, B, C, D, base_U, base)
    free = simulate_lti(A, B, C, D, np.zeros_like(base_U), x0)
    if float(np.linalg.norm(free)) <= 1e-9 * max(float(np.linalg.norm(Y_val)), 1e-300):
        x0 = np.zeros(A.shape[0])
    errs = fit_errors(A, B, C, D, U_val, Y_val, x0)
    fit = float(np.max(errs))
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
        y_op=[float(v) for v in base[0]],
        free_run_drift=float(np.max(np.abs(base - base[0]))),
        pulse_amplitude=[float(v) for v in a],
        validation_amplitude=[float(v) for v in v_amp],
        validation_seed=int(seed),
        fit_error=fit,
        fit_error_per_output={o: float(e) for o, e in zip(ref.outputs, errs, strict=True)},
        x0_estimated=bool(np.any(x0 != 0)),
        inputs_without_effect=dead_inputs,
        restart=restart,
        experiments=rig.experiments,
        elapsed_s=time.perf_counter() - t0,
    )
    if not math.isfinite(fit) or fit > ref.max_fit_error:
        raise IdentificationError(
            f"{label}: the identified model (order {info.order}, {info.order_rule}) fits the "
            f"validation run with a normalised RMS error of {fit:.3g} (worst output "
            f"{ref.outputs[int(np.argmax(errs))]!r}) > fmu.max_fit_error = {ref.max_fit_error:g}; "
            "the plant is too nonlinear over the validation range or needs another order "
            "(fmu.order, fmu.u_op, fmu.identify_steps), or raise fmu.max_fit_error"
        )
    return dataclasses.replace(
        follower,
        A=frozen_array(A),
        B=frozen_array(B),
        C=frozen_array(C),
        D=frozen_array(D),
        x0=frozen_array(x0),
        fit=report,
    )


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
    ins = check_follower_fmu(follower, Ts)
    m, p, K = len(ref.inputs), len(ref.outputs), int(ref.identify_steps)
    if follower.m != m or follower.p != p:
        raise IdentificationError(
            f"{label}: the given model has m = {follower.m} inputs and p = {follower.p} outputs, "
            f"the mapping {m} and {p}"
        )
    u_op = np.zeros(m) if ref.u_op is None else np.asarray(ref.u_op, dtype=float)
    try:
        _, v_amp = _input_scales(ins, ref.inputs, u_op)
    except IdentificationError as exc:
        raise IdentificationError(f"{label}: {exc}") from None
    U_val = _validation_input(K, u_op, v_amp, seed)
    rig = _Rig(follower, Ts, False)
    try:
        Y_val = rig.run(U_val, "validation of the given model")
    finally:
        rig.close()
    errs = fit_errors(follower.A, follower.B, follower.C, follower.D, U_val, Y_val, follower.x0)
    fit = float(np.max(errs))
    report = _report_base(follower, Ts, ins)
    report.update(
        model="given",
        order=follower.n,
        identify_steps=K,
        u_op=[float(v) for v in u_op],
        validation_amplitude=[float(v) for v in v_amp],
        validation_seed=int(seed),
        fit_error=fit,
        fit_error_per_output={o: float(e) for o, e in zip(ref.outputs, errs, strict=True)},
        experiments=1,
        elapsed_s=time.perf_counter() - t0,
    )
    if not math.isfinite(fit) or fit > ref.max_fit_error:
        raise IdentificationError(
            f"{label}: the given model does not match the FMU: normalised RMS error {fit:.3g} on "
            f"the validation run (worst output {ref.outputs[int(np.argmax(errs))]!r}) > "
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
            f = dataclasses.replace(
                f,
                A=frozen_array(d["A"], 2),
                B=frozen_array(d["B"], 2),
                C=frozen_array(d["C"], 2),
                D=frozen_array(d["D"], 2),
                x0=frozen_array(d["x0"]),
                fit=d.get("fit"),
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
