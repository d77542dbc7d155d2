"""Plant participants: FMUs stepped through fmpy with a cheap hot loop.

The master knows one small interface (:class:`Plant`); its call order per lock step:

    setup()  ->  ( get() -> set_inputs(u) [-> get_outputs()] -> do_step(k) )*  ->  terminate()

``get()`` returns (y, x) as they are now (x(k), and y(k) with the previous input); after
``set_inputs`` the feedthrough plants are read again with ``get_outputs()``, whose y includes
the direct feedthrough D u(k). Value references are resolved once; each step costs one batched set
(inputs), one batched get (outputs and states) and one doStep, through fmpy's raw ctypes
functions with preallocated buffers (the status is checked here and turned into a
:class:`~bipform.errors.ParticipantError` naming the participant, the call, the step
and the FMU's own log).

:class:`PlantBatch` steps the plants of a run phase by phase (get, set, doStep) the way the
master does. The FmuPlants in it go through a small compiled stepper (``bipform/fmus/batch.c``,
built into the FMU cache at first use) that makes the same FMI calls for all of them in one
call from Python; any other plant keeps its own calls, in the same order. Without a C compiler,
or with ``$BIPFORM_NATIVE_BATCH=0``, every plant is called one by one (same results, bit for
bit).
"""

from __future__ import annotations

import ctypes
import functools
import itertools
import operator
import os
import re
import shutil
import warnings
from collections import deque
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NoReturn, Protocol, cast

import numpy as np

from ...errors import ParticipantError
from .. import scratch

__all__ = [
    "Plant",
    "FmuPlant",
    "PlantBatch",
    "PlantValueError",
    "fmu_variables",
    "read_fmu_description",
]


class PlantValueError(ParticipantError):
    """A plant produced a non-finite output or state (NaN, +-inf) at a step.

    Raised at the plant boundary, before the value reaches a controller or the log; names
    the participant, the FMU file, the variable and the step (``variable``, ``step``).
    """

    def __init__(
        self, message: str, *, participant: str, step: int, variable: str, value: float
    ) -> None:
        super().__init__(message, participant=participant, step=step)
        self.variable = variable
        self.value = value


def variable_shape(var: Any, by_vr: dict[int, Any]) -> tuple[int, ...]:
    """An FMI 3 variable's array shape; dimensions given by structural parameters resolved.

    ``by_vr``: the model's variables by value reference. A dimension that cannot be resolved
    is -1. Scalars (and every FMI 2 variable) have the shape ().
    """
    out = []
    for d in getattr(var, "dimensions", None) or []:
        if d.start not in (None, ""):
            out.append(int(d.start))
            continue
        ref = by_vr.get(int(d.valueReference)) if d.valueReference is not None else None
        try:
            out.append(int(ref.start) if ref is not None and ref.start is not None else -1)
        except (TypeError, ValueError):
            out.append(-1)
    return tuple(out)


_ELEMENT = re.compile(r"^(?P<base>.+)\[(?P<idx>\s*\d+\s*(?:,\s*\d+\s*)*)\]$")


def resolve_value(
    md: Any, name: str, by_name: dict[str, Any], by_vr: dict[int, Any]
) -> tuple[Any, tuple[int, ...], int | None] | None:
    """(variable, its shape, flat 0-based element or None for the whole variable) of a name.

    ``name`` is a variable's name (FMI 2 scalars such as ``u[1]`` are names too), or, for an
    FMI 3 array variable ``u``, ``u[i]`` / ``u[i,j]`` (1-based, row-major). None: no such
    variable or element.
    """
    v = by_name.get(name)
    if v is not None:
        return v, variable_shape(v, by_vr), None
    m = _ELEMENT.match(name)
    if m is None or not md.fmiVersion.startswith("3"):
        return None
    v = by_name.get(m.group("base"))
    if v is None:
        return None
    shape = variable_shape(v, by_vr)
    idx = [int(t) for t in m.group("idx").split(",")]
    if len(idx) != len(shape) or any(not 1 <= i <= n for i, n in zip(idx, shape)):
        return None
    flat = 0
    for i, n in zip(idx, shape):
        flat = flat * n + (i - 1)
    return v, shape, flat


def _labels(names: Sequence[str], size: int) -> list[str]:
    """One label per value: the names themselves, or ``name[i]`` for FMI 3 arrays (1-based)."""
    if len(names) == size:
        return list(names)
    if len(names) == 1:
        return [f"{names[0]}[{i}]" for i in range(1, size + 1)]
    return [f"value {i} of {', '.join(names)}" for i in range(1, size + 1)]


_STATUS = ["OK", "WARNING", "DISCARD", "ERROR", "FATAL", "PENDING"]


# FMI 2 log messages. fmpy's variadic-logger proxy keeps ONE process-wide Python callback, so
# every FMI 2 instance shares one callback table whose logger hands each message to the
# plant named by the FMU's instanceName (the participant name, unique in a run).
_FMI2_LOGS: dict[str, deque[str]] = {}
_FMI2_CALLBACKS: list = []


def _fmi2_logger(env, instance, status, category, message) -> None:
    name = instance.decode("utf-8", "replace") if instance else ""
    log = _FMI2_LOGS.get(name)
    if log is not None:
        log.append(message.decode("utf-8", "replace") if message else "")


def _fmi2_callbacks():
    """The shared fmi2CallbackFunctions (created once, kept alive for the process)."""
    if not _FMI2_CALLBACKS:
        from fmpy.fmi2 import (
            fmi2CallbackAllocateMemoryTYPE,
            fmi2CallbackFreeMemoryTYPE,
            fmi2CallbackFunctions,
            fmi2CallbackLoggerTYPE,
        )
        from fmpy.logging import addLoggerProxy

        cb = fmi2CallbackFunctions()
        cb.logger = fmi2CallbackLoggerTYPE(_fmi2_logger)
        libc = ctypes.CDLL(None)
        cb.allocateMemory = fmi2CallbackAllocateMemoryTYPE(("calloc", libc))
        cb.freeMemory = fmi2CallbackFreeMemoryTYPE(("free", libc))
        addLoggerProxy(ctypes.byref(cb))
        _FMI2_CALLBACKS.append(cb)
    return _FMI2_CALLBACKS[0]


class Plant(Protocol):
    name: str
    has_feedthrough: bool

    def setup(self) -> None: ...

    def set_inputs(self, u: np.ndarray) -> None: ...

    def get(self) -> tuple[np.ndarray, np.ndarray]: ...

    def get_outputs(self) -> np.ndarray: ...

    def do_step(self, k: int) -> None: ...

    def terminate(self) -> None: ...


def fmu_variables(md, role: str, count: int) -> list[str]:
    """Variable names of bipform's plant FMUs for ``role`` in {u, y, x}.

    FMI 2: ``u[1]``, ``u[2]``, ...; FMI 3: the array ``u``.
    """
    if md.fmiVersion.startswith("3"):
        return [role] if count else []
    return [f"{role}[{j}]" for j in range(1, count + 1)]


def read_fmu_description(path: str | os.PathLike[str]) -> Any:
    """fmpy's model description of the FMU at ``path``, after checking it is an FMU.

    Raises ValueError naming the file and what is wrong with it: not a file, not a zip
    archive, no ``modelDescription.xml`` (with what the archive holds instead), a
    modelDescription.xml fmpy cannot read or without an FMI 2.0 / 3.0 ``fmiVersion``.
    """
    import zipfile

    import fmpy

    p = Path(path)
    if not p.is_file():
        raise ValueError(f"FMU file not found: {p}")
    if not zipfile.is_zipfile(p):
        raise ValueError(f"{p}: not an FMU (an FMU is a zip archive; this file is not one)")
    try:
        with zipfile.ZipFile(p) as z:
            names = z.namelist()
    except (OSError, zipfile.BadZipFile) as exc:
        raise ValueError(f"{p}: not a readable FMU archive: {exc}") from None
    if "modelDescription.xml" not in names:
        held = ", ".join(names[:4]) + (f" (+{len(names) - 4})" if len(names) > 4 else "")
        raise ValueError(
            f"{p}: not an FMU: the archive has no modelDescription.xml (it holds "
            f"{held or 'nothing'})"
        )
    from xml.etree import ElementTree

    try:
        with zipfile.ZipFile(p) as z:
            root = ElementTree.fromstring(z.read("modelDescription.xml"))
    except (OSError, zipfile.BadZipFile, ElementTree.ParseError) as exc:
        raise ValueError(f"{p}: modelDescription.xml is not readable XML: {exc}") from None
    version = root.get("fmiVersion")
    if root.tag != "fmiModelDescription" or not (version or "").startswith(("2.", "3.")):
        raise ValueError(
            f"{p}: modelDescription.xml is not an FMI 2.0 or 3.0 model description "
            f"(<{root.tag}> with fmiVersion {version!r})"
        )
    try:
        md = fmpy.read_model_description(str(p), validate=False)
    except Exception as exc:  # noqa: BLE001 - fmpy raises bare Exception types for bad XML
        raise ValueError(f"{p}: modelDescription.xml cannot be read: {exc}") from None
    return md


class FmuPlant:
    """One FMU (FMI 2.0 or 3.0 Co-Simulation) as a lock-step plant.

    Parameters
    ----------
    path : the .fmu file.
    name : the participant name (used in every error message).
    inputs, outputs, states : variable names (FMI 3: array variable names allowed).
    sizes : number of values behind each of inputs/outputs/states (FMI 3 arrays); default 1 each.
    Ts : the communication step (seconds); step k runs from k*Ts to (k+1)*Ts.
    start_values : parameters set before initialisation {name: value}.
    has_feedthrough : whether y depends on u (then ``get_outputs`` after ``set_inputs``).
    """

    #: the FMI interface this class steps ("model_exchange": :class:`~.me.MePlant`)
    INTERFACE = "co_simulation"

    def __init__(
        self,
        path: str | Path,
        name: str,
        *,
        inputs: Sequence[str],
        outputs: Sequence[str],
        states: Sequence[str] = (),
        Ts: float,
        sizes: tuple[int, int, int] | None = None,
        start_values: dict[str, float] | None = None,
        has_feedthrough: bool = True,
    ) -> None:
        self.path = Path(path)
        self.name = name
        self.Ts = float(Ts)
        self.has_feedthrough = has_feedthrough
        self._start_values = dict(start_values or {})
        self._log: deque[str] = deque(maxlen=50)
        try:
            self.md = read_fmu_description(self.path)
        except ValueError as exc:
            raise ParticipantError(f"{name}: {exc}", participant=name) from None
        self.fmi3 = self.md.fmiVersion.startswith("3")
        if self.INTERFACE == "co_simulation" and self.md.coSimulation is None:
            raise ParticipantError(
                f"{name}: {self.path.name} has no Co-Simulation interface"
                + (" (Model Exchange only: MePlant)" if self.md.modelExchange else ""),
                participant=name,
            )
        if self.INTERFACE == "model_exchange" and self.md.modelExchange is None:
            raise ParticipantError(
                f"{name}: {self.path.name} has no Model Exchange interface", participant=name
            )
        by_name = {v.name: v for v in self.md.modelVariables}
        by_vr = {int(v.valueReference): v for v in self.md.modelVariables}
        self._by_name = by_name
        # each name: (value reference, values behind it, element or None, labels)
        resolved: dict[str, list[tuple[int, int, int | None, list[str]]]] = {}
        for what, names in (("input", inputs), ("output", outputs), ("state", states)):
            out = []
            for nm in names:
                r = resolve_value(self.md, nm, by_name, by_vr)
                if r is None:
                    raise ParticipantError(
                        f"{name}: {self.path.name} has no variable {nm!r} ({what})",
                        participant=name,
                    )
                v, shape, elem = r
                size = int(np.prod(shape)) if shape else 1
                if elem is None and shape and size < 0:
                    raise ParticipantError(
                        f"{name}: {self.path.name}: the size of array {nm!r} is not known "
                        f"(dimensions {list(shape)})",
                        participant=name,
                    )
                labels = (
                    [nm]
                    if elem is not None or not shape
                    else [f"{nm}[{i}]" for i in range(1, size + 1)]
                )
                out.append((int(v.valueReference), size, elem, labels))
            resolved[what] = out
        #: elements of FMI 3 arrays are mapped: whole arrays are read and written, and the
        #: mapped values gathered / scattered (such a plant is stepped on its own, not batched)
        self._gather = any(e is not None for r in resolved.values() for _, _, e, _ in r)
        self._vr_u = [vr for vr, *_ in resolved["input"]]
        self._vr_y = [vr for vr, *_ in resolved["output"]]
        self._vr_x = [vr for vr, *_ in resolved["state"]]
        self._resolved = resolved
        counts = tuple(
            sum(len(lab) for *_, lab in resolved[w]) for w in ("input", "output", "state")
        )
        if sizes is not None:
            # the native batch stepper trusts these counts: each must be what the variables hold
            for what, got, want in zip(("inputs", "outputs", "states"), sizes, counts):
                if isinstance(got, bool) or not isinstance(got, int) or got != want:
                    raise ParticipantError(
                        f"{name}: sizes: {got!r} values for the {what} of {self.path.name}, "
                        f"expected {want}",
                        participant=name,
                    )
        nu, ny, nx = counts
        self.nu, self.ny, self.nx = nu, ny, nx
        #: one label per output value, then per state value (non-finite value errors)
        if sizes is not None:
            self._value_labels = [("output", n) for n in _labels(outputs, ny)] + [
                ("state", n) for n in _labels(states, nx)
            ]
        else:
            self._value_labels = [
                (w, lab) for w in ("output", "state") for *_, labs in resolved[w] for lab in labs
            ]
        self._tmp = ""
        self._slave = None
        self._k = 0
        self._alive = False

    # -- lifecycle -------------------------------------------------------------------------
    def setup(self) -> None:
        """Instantiate, set parameters, initialise at t = 0."""
        import fmpy

        self._tmp = scratch.mkdtemp(prefix=f"bipform-{self.name}-")
        unzip = fmpy.extract(str(self.path), unzipdir=self._tmp)
        cls, ident = self._instance_class()
        try:
            self._slave = cls(
                guid=self.md.guid,
                unzipDirectory=unzip,
                modelIdentifier=ident,
                instanceName=self.name,
            )
        except Exception as exc:
            raise ParticipantError(
                f"{self.name}: cannot load the binary of {self.path.name} for this platform: {exc}",
                participant=self.name,
            ) from None
        if (self.md.generationTool or "").startswith("PythonFMU"):
            from .thirdparty import pythonfmu_exit_guard

            pythonfmu_exit_guard()
        s = self._slave
        assert s is not None
        try:
            if self.fmi3:
                s.instantiate(loggingOn=True, logMessage=self._logger3)
                s.enterInitializationMode(startTime=0.0)
            else:
                _FMI2_LOGS[self.name] = self._log
                s.instantiate(callbacks=_fmi2_callbacks(), loggingOn=True)
                s.setupExperiment(startTime=0.0)
                s.enterInitializationMode()
            self._alive = True
            for nm, val in self._start_values.items():
                v = self._by_name.get(nm)
                if v is None:
                    raise ParticipantError(f"{self.name}: no parameter {nm!r} in {self.path.name}")
                vals = np.atleast_1d(np.asarray(val, dtype=float))
                if self.fmi3:
                    s.setFloat64([v.valueReference], list(vals))
                else:
                    s.setReal([v.valueReference], list(vals))
            s.exitInitializationMode()
            self._initialised(s)
        except ParticipantError:
            raise
        except Exception as exc:
            raise ParticipantError(
                f"{self.name}: initialisation failed: {exc}{self._log_tail()}",
                participant=self.name,
            ) from None
        self._prepare_raw()

    def _instance_class(self) -> tuple[Any, str]:
        """The fmpy class that instantiates this FMU and the model identifier (here: CS)."""
        from fmpy.fmi2 import FMU2Slave
        from fmpy.fmi3 import FMU3Slave

        return (FMU3Slave if self.fmi3 else FMU2Slave), self.md.coSimulation.modelIdentifier

    def _initialised(self, s: Any) -> None:
        """Called after exitInitializationMode (a Model Exchange plant's event iteration)."""

    def _prepare_raw(self) -> None:
        s: Any = self._slave
        assert s is not None
        f = s._functions  # fmpy's ctypes functions, argtypes set, no Python wrappers
        self._c = s.component
        if self.fmi3:
            VR: Any = ctypes.c_uint32
            self._set = f["fmi3SetFloat64"]
            self._get = f["fmi3GetFloat64"]
            self._do = f["fmi3DoStep"]
            self._b = [ctypes.c_bool() for _ in range(3)]
            self._last = ctypes.c_double()
        else:
            VR = ctypes.c_uint
            self._set = f["fmi2SetReal"]
            self._get = f["fmi2GetReal"]
            self._do = f["fmi2DoStep"]
        if self._gather:
            self._prepare_gather(VR)
            return
        self._u_vr = (VR * len(self._vr_u))(*self._vr_u)
        out_vr = self._vr_y + self._vr_x
        self._o_vr = (VR * len(out_vr))(*out_vr)
        self._y_vr = (VR * len(self._vr_y))(*self._vr_y)
        self._u_buf = np.zeros(self.nu)
        self._o_buf = np.zeros(self.ny + self.nx)
        self._u_ptr = self._u_buf.ctypes.data_as(ctypes.POINTER(ctypes.c_double))
        self._o_ptr = self._o_buf.ctypes.data_as(ctypes.POINTER(ctypes.c_double))

    def _prepare_gather(self, VR: Any) -> None:
        """Whole-array buffers and the index of every mapped value in them (FMI 3 elements)."""

        def layout(entries: list[tuple[int, int, int | None, list[str]]]):
            vrs: list[int] = []
            at: dict[int, int] = {}
            total = 0
            idx: list[int] = []
            for vr, size, elem, labels in entries:
                if vr not in at:
                    at[vr] = total
                    vrs.append(vr)
                    total += size
                if elem is not None:
                    idx.append(at[vr] + elem)
                else:
                    idx.extend(range(at[vr], at[vr] + len(labels)))
            return vrs, total, np.array(idx, dtype=np.intp)

        u_vrs, nu_all, self._u_idx = layout(self._resolved["input"])
        o_vrs, no_all, self._o_idx = layout(self._resolved["output"] + self._resolved["state"])
        self._u_vr = (VR * len(u_vrs))(*u_vrs)
        self._o_vr = (VR * len(o_vrs))(*o_vrs)
        self._y_vr = self._o_vr
        self._u_all = np.zeros(nu_all)
        self._o_all = np.zeros(no_all)
        self._u_ptr = self._u_all.ctypes.data_as(ctypes.POINTER(ctypes.c_double))
        self._o_ptr = self._o_all.ctypes.data_as(ctypes.POINTER(ctypes.c_double))
        self._u_buf = np.zeros(self.nu)
        self._o_buf = np.zeros(self.ny + self.nx)
        if len(u_vrs):  # the unmapped elements of an input array keep their values
            st = self._get(self._c, self._u_vr, len(u_vrs), self._u_ptr, nu_all)
            if st > 1:
                self._fail("get inputs", st)

    def _read_gather(self) -> np.ndarray:
        st = self._get(self._c, self._o_vr, len(self._o_vr), self._o_ptr, self._o_all.size)
        if st > 1:
            self._fail("get outputs", st)
        self._o_buf[:] = self._o_all[self._o_idx]
        return self._o_buf

    def _batch_entry(self) -> _BatchPlant:
        """This plant's FMI calls for the batched stepper (its buffers are set by the batch)."""
        if self._slave is None:
            raise ParticipantError(f"{self.name}: batched before setup", participant=self.name)

        def address(f: Any) -> int | None:
            return ctypes.cast(f, ctypes.c_void_p).value

        return _BatchPlant(
            fmi_version=3 if self.fmi3 else 2,
            feedthrough=self.has_feedthrough,
            instance=self._c,
            get=address(self._get),
            set=address(self._set),
            do_step=address(self._do),
            u_vr=ctypes.addressof(self._u_vr),
            n_u_vr=len(self._u_vr),
            nu=self.nu,
            o_vr=ctypes.addressof(self._o_vr),
            n_o_vr=len(self._o_vr),
            no=self.ny + self.nx,
            n_y_vr=len(self._y_vr),
            ny=self.ny,
            Ts=self.Ts,
        )

    # -- hot loop ----------------------------------------------------------------------------
    def set_inputs(self, u: np.ndarray) -> None:
        if not self.nu:
            return
        if self._gather:
            self._u_all[self._u_idx] = u
            st = self._set(self._c, self._u_vr, len(self._u_vr), self._u_ptr, self._u_all.size)
            if st > 1:
                self._fail("set inputs", st)
            return
        self._u_buf[:] = u
        if self.fmi3:
            st = self._set(self._c, self._u_vr, len(self._u_vr), self._u_ptr, self.nu)
        else:
            st = self._set(self._c, self._u_vr, len(self._u_vr), self._u_ptr)
        if st > 1:
            self._fail("set inputs", st)

    def get(self) -> tuple[np.ndarray, np.ndarray]:
        """(y, x) now (copies)."""
        n = len(self._o_vr)
        if self._gather:
            self._read_gather()
            st = 0
        elif self.fmi3:
            st = self._get(self._c, self._o_vr, n, self._o_ptr, self.ny + self.nx)
        else:
            st = self._get(self._c, self._o_vr, n, self._o_ptr)
        if st > 1:
            self._fail("get outputs", st)
        o = self._o_buf
        t = o.dot(o)
        if t - t:  # NaN or inf somewhere (or a finite overflow, which check_finite lets pass)
            self.check_finite(o, self._k)
        return o[: self.ny].copy(), o[self.ny :].copy()

    def get_outputs(self) -> np.ndarray:
        """y now (a copy); cheaper than :meth:`get` when only y changed (feedthrough)."""
        if self._gather:
            self._read_gather()
            st = 0
        elif self.fmi3:
            st = self._get(self._c, self._y_vr, len(self._y_vr), self._o_ptr, self.ny)
        else:
            st = self._get(self._c, self._y_vr, len(self._y_vr), self._o_ptr)
        if st > 1:
            self._fail("get outputs", st)
        y = self._o_buf[: self.ny]
        t = y.dot(y)
        if t - t:
            self.check_finite(y, self._k, feedthrough=True)
        return y.copy()

    def do_step(self, k: int) -> None:
        """Advance from k*Ts to (k+1)*Ts (time computed from k, never accumulated)."""
        t = k * self.Ts
        if self.fmi3:
            b = self._b
            st = self._do(
                self._c,
                t,
                self.Ts,
                True,
                ctypes.byref(b[0]),
                ctypes.byref(b[1]),
                ctypes.byref(b[2]),
                ctypes.byref(self._last),
            )
        else:
            st = self._do(self._c, t, self.Ts, 1)
        if st > 1:
            self._fail("doStep", st, k)
        self._k = k + 1

    # -- FMU state (identification experiments, checkpoints) -------------------------------
    @property
    def can_save_state(self) -> bool:
        cs = self.md.coSimulation
        return bool(cs is not None and cs.canGetAndSetFMUstate)

    def save_state(self):
        """An opaque FMU state (fmi2GetFMUstate / fmi3GetFMUState); free it with free_state."""
        if self._slave is None:
            raise ParticipantError(f"{self.name}: save_state before setup", participant=self.name)
        return self._slave.getFMUState() if self.fmi3 else self._slave.getFMUstate()

    def restore_state(self, state, k: int) -> None:
        """Restore a saved state; the plant is then at step k."""
        if self._slave is None:
            raise ParticipantError(
                f"{self.name}: restore_state before setup", participant=self.name
            )
        if self.fmi3:
            self._slave.setFMUState(state)
        else:
            self._slave.setFMUstate(state)
        self._k = k

    def free_state(self, state) -> None:
        if self._slave is not None:
            if self.fmi3:
                self._slave.freeFMUState(state)
            else:
                self._slave.freeFMUstate(state)

    def terminate(self) -> None:
        s, self._slave = self._slave, None
        if s is not None:
            try:
                if self._alive:
                    s.terminate()
            except Exception:  # noqa: BLE001 - terminate after a failure may fail again
                pass
            try:
                s.freeInstance()
            except Exception:  # noqa: BLE001
                pass
        self._alive = False
        if _FMI2_LOGS.get(self.name) is self._log:
            del _FMI2_LOGS[self.name]
        if self._tmp:
            shutil.rmtree(self._tmp, ignore_errors=True)
            self._tmp = ""

    # -- errors ------------------------------------------------------------------------------
    def check_finite(self, values: np.ndarray, k: int, *, feedthrough: bool = False) -> None:
        """Raise :class:`PlantValueError` if ``values`` (y, then x, as read) is not finite.

        ``k``: the step whose values these are (y(k), x(k): read after doStep of step k - 1,
        or, ``feedthrough``, after setting u(k)).
        """
        bad = np.flatnonzero(~np.isfinite(values))
        if not bad.size:
            return
        j = int(bad[0])
        role, var = self._value_labels[j]
        when = (
            f"after setting u({k})"
            if feedthrough
            else ("at initialisation" if k == 0 else f"after doStep of step {k - 1}")
        )
        others = f" (and {bad.size - 1} more values)" if bad.size > 1 else ""
        raise PlantValueError(
            f"{self.name}: FMU {self.path.name}: {role} {var!r} = {float(values[j])!r} at step {k} "
            f"(t = {k * self.Ts:g} s, {when}){others}: the plant diverged or failed "
            "(an unstable or stiff integration at this Ts, or an input outside its range); "
            f"the run stops at step {k}{self._log_tail()}",
            participant=self.name,
            step=k,
            variable=var,
            value=float(values[j]),
        )

    def _fail(self, what: str, status: int, k: int | None = None) -> NoReturn:
        k = self._k if k is None else k
        label = _STATUS[status] if 0 <= status < len(_STATUS) else str(status)
        self._alive = status < 4
        raise ParticipantError(
            f"{self.name}: {what} failed at step {k} (status {label}){self._log_tail()}",
            participant=self.name,
            step=k,
        )

    def _log_tail(self) -> str:
        if not self._log:
            return ""
        return "; FMU log: " + " | ".join(list(self._log)[-5:])

    def _logger3(self, env, status, category, message) -> None:
        self._log.append(message.decode("utf-8", "replace") if message else "")


# -- the batched stepper ------------------------------------------------------------------------
class _BatchPlant(ctypes.Structure):
    """``BatchPlant`` of batch.c (function pointers, value references and buffers as addresses)."""

    _fields_ = [
        ("fmi_version", ctypes.c_int),
        ("feedthrough", ctypes.c_int),
        ("instance", ctypes.c_void_p),
        ("get", ctypes.c_void_p),
        ("set", ctypes.c_void_p),
        ("do_step", ctypes.c_void_p),
        ("u_vr", ctypes.c_void_p),
        ("n_u_vr", ctypes.c_size_t),
        ("nu", ctypes.c_size_t),
        ("o_vr", ctypes.c_void_p),
        ("n_o_vr", ctypes.c_size_t),
        ("no", ctypes.c_size_t),
        ("n_y_vr", ctypes.c_size_t),
        ("ny", ctypes.c_size_t),
        ("u", ctypes.c_void_p),
        ("o", ctypes.c_void_p),
        ("Ts", ctypes.c_double),
    ]


class _BatchFailure(ctypes.Structure):
    _fields_ = [("index", ctypes.c_size_t), ("call", ctypes.c_int), ("status", ctypes.c_int)]


#: BatchFailure.call -> the call as FmuPlant names it in its errors
_BATCH_CALLS = ("get outputs", "set inputs", "doStep")
_HOT_LOOP = ("set_inputs", "get", "get_outputs", "do_step")
_SLAVE = operator.attrgetter("_slave")


@functools.cache
def _load_batch(path: str) -> ctypes.CDLL:
    lib = ctypes.CDLL(path)
    lib.bipform_batch_plant_size.restype = ctypes.c_size_t
    size = lib.bipform_batch_plant_size()
    if size != ctypes.sizeof(_BatchPlant):
        raise RuntimeError(
            f"{path}: BatchPlant has {size} bytes in C but {ctypes.sizeof(_BatchPlant)} in "
            "plants.py (batch.c and _BatchPlant disagree)"
        )
    phase: list[Any] = [ctypes.c_void_p, ctypes.c_size_t, ctypes.c_size_t]  # plants, lo, hi
    lib.bipform_batch_get.argtypes = [*phase, ctypes.c_void_p]
    lib.bipform_batch_set.argtypes = [*phase, ctypes.c_void_p]
    lib.bipform_batch_do_step.argtypes = [*phase, ctypes.c_longlong, ctypes.c_void_p]
    for f in (lib.bipform_batch_get, lib.bipform_batch_set, lib.bipform_batch_do_step):
        f.restype = ctypes.c_int
    return lib


def _batch_library() -> ctypes.CDLL | None:
    """The compiled batched stepper, or None ($BIPFORM_NATIVE_BATCH=0, or it cannot be built)."""
    if os.environ.get("BIPFORM_NATIVE_BATCH", "") == "0":
        return None
    from ...fmus.builder import FmuBuildError, build_batch_library

    try:
        path = build_batch_library()
    except FmuBuildError as exc:
        warnings.warn(
            f"bipform: no batched stepper ({exc}); the FMUs are stepped one by one "
            "(slower; $BIPFORM_NATIVE_BATCH=0 silences this)",
            RuntimeWarning,
            stacklevel=3,
        )
        return None
    return _load_batch(str(path))


def _batchable(p: Plant) -> bool:
    """An FmuPlant whose hot loop is FmuPlant's own (a subclass overriding it keeps its calls)."""
    return (
        isinstance(p, FmuPlant)
        and not p._gather
        and all(getattr(type(p), m) is getattr(FmuPlant, m) for m in _HOT_LOOP)
    )


class _Run:
    """Consecutive batched plants: entries [lo, hi) of the C array, ``plants[members]``."""

    def __init__(self, first: int, lo: int, plants: list[FmuPlant], u_at: int, o_at: int) -> None:
        self.lo, self.hi = lo, lo + len(plants)
        self.members = slice(first, first + len(plants))
        self.at: list[tuple[int, int]] = []  # each plant's offsets in the u and o buffers
        self.yx: list[tuple[slice, slice]] = []  # each plant's (y, x) within self.o
        self.feed: list[tuple[int, slice]] = []  # (plant index, y within self.o) with feedthrough
        u0, o0 = u_at, o_at
        for i, p in enumerate(plants, start=first):
            self.at.append((u_at, o_at))
            y = slice(o_at - o0, o_at - o0 + p.ny)
            self.yx.append((y, slice(y.stop, y.stop + p.nx)))
            if p.has_feedthrough:
                self.feed.append((i, y))
            u_at += p.nu
            o_at += p.ny + p.nx
        self.u, self.o = slice(u0, u_at), slice(o0, o_at)
        self.plants = plants
        #: the FMU instances the batch's entries for these plants were taken from
        self.slaves = [p._slave for p in plants]


class PlantBatch:
    """Set-up plants stepped phase by phase, one C call per phase for the FmuPlants.

    Per lock step, in the master's order: :meth:`get` (every plant's (y, x)), then
    :meth:`set_inputs` (every plant's u; y again for the feedthrough plants), then
    :meth:`do_step`. Each phase calls the plants in list order and makes, for every plant,
    the calls its own methods make; consecutive FmuPlants go through the batched stepper in
    one call, which stops at the first failing FMU. That plant then raises the
    :class:`~bipform.errors.ParticipantError` it raises on its own (participant, call,
    step, the FMU's log) and the plants after it are not called. Any other plant, and an
    FmuPlant subclass that overrides the hot loop, is called through its own methods.

    Parameters
    ----------
    plants : the plants, after ``setup()``, in the master's order (the leader first); the
        batch holds their FMU handles, so it is used until they terminate, not after.
    native : True (default): the FmuPlants go through the batched stepper, unless
        ``$BIPFORM_NATIVE_BATCH=0`` or it cannot be built (then a RuntimeWarning says why);
        False: every plant is called one by one.
    """

    def __init__(self, plants: Sequence[Plant], *, native: bool = True) -> None:
        self.plants = list(plants)
        lib = _batch_library() if native and any(map(_batchable, self.plants)) else None
        #: whether the FmuPlants go through the batched stepper
        self.native = lib is not None
        self._parts: list[_Run | tuple[int, Plant]] = []
        batched: list[FmuPlant] = []
        u_at = o_at = 0
        for fast, group in itertools.groupby(
            enumerate(self.plants), key=lambda ip: self.native and _batchable(ip[1])
        ):
            members = list(group)
            if not fast:
                self._parts += members
                continue
            run_plants = [cast(FmuPlant, p) for _, p in members]
            run = _Run(members[0][0], len(batched), run_plants, u_at, o_at)
            self._parts.append(run)
            batched += run_plants
            u_at, o_at = run.u.stop, run.o.stop
        self._u = np.zeros(u_at)
        self._o = np.zeros(o_at)
        self._entries = (_BatchPlant * len(batched))(*(p._batch_entry() for p in batched))
        offsets = [at for part in self._parts if isinstance(part, _Run) for at in part.at]
        for e, (u, o) in zip(self._entries, offsets):
            e.u = self._u.ctypes.data + u * self._u.itemsize
            e.o = self._o.ctypes.data + o * self._o.itemsize
        self._batched = batched
        # the FMU instances the entries' handles belong to: a plant terminated (handles freed)
        # or set up again since is refused before the C stepper could call a freed handle
        self._slaves = [p._slave for p in batched]
        self._lib: Any = lib
        self._failure = _BatchFailure()
        self._args = (ctypes.addressof(self._entries), ctypes.addressof(self._failure))
        self._ys: list[np.ndarray] = []  # y of every plant at the last get()
        self._k: int | None = None  # steps done by the batch (None: the plants' own count)

    def get(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """Every plant's (y, x) now (new arrays)."""
        ys: list[np.ndarray] = []
        xs: list[np.ndarray] = []
        for part in self._parts:
            if isinstance(part, _Run):
                self._native(self._lib.bipform_batch_get, part)
                o = self._o[part.o].copy()
                t = o.dot(o)
                if t - t:  # NaN or inf: the first plant with one raises its error
                    self._check_finite(part, o)
                ys += [o[y] for y, _ in part.yx]
                xs += [o[x] for _, x in part.yx]
            else:
                y, x = part[1].get()
                ys.append(y)
                xs.append(x)
        self._ys = ys
        return list(zip(ys, xs))

    def set_inputs(self, us: Sequence[np.ndarray]) -> list[np.ndarray]:
        """Set every plant's input ``us[i]`` (empty for a plant without inputs).

        Returns every plant's y now: read again for the feedthrough plants, the one of the last
        :meth:`get` for the others.
        """
        ys = list(self._ys)
        for part in self._parts:
            if isinstance(part, _Run):
                if part.u.stop > part.u.start:
                    np.concatenate(us[part.members], out=self._u[part.u])
                self._native(self._lib.bipform_batch_set, part)
                if part.feed:
                    o = self._o[part.o].copy()
                    for i, y in part.feed:
                        ys[i] = o[y]
                    t = o.dot(o)
                    if t - t:  # NaN or inf: the first feedthrough plant with one raises
                        for i, y in part.feed:
                            p = self.plants[i]
                            assert isinstance(p, FmuPlant)
                            p.check_finite(o[y], self._step(), feedthrough=True)
            else:
                i, p = part
                p.set_inputs(us[i])
                if p.has_feedthrough:
                    ys[i] = p.get_outputs()
        return ys

    def do_step(self, k: int) -> None:
        """Advance every plant from k*Ts to (k+1)*Ts."""
        for part in self._parts:
            if isinstance(part, _Run):
                self._native(self._lib.bipform_batch_do_step, part, k)
            else:
                part[1].do_step(k)
        self._k = k + 1

    def _step(self) -> int:
        """The step the plants are at: the batch's count, else the first FmuPlant's."""
        if self._k is not None:
            return self._k
        return self._batched[0]._k if self._batched else 0

    def _check_finite(self, run: _Run, o: np.ndarray) -> None:
        k = self._step()
        for n, (y, x) in enumerate(run.yx):
            p = self._batched[run.lo + n]
            p.check_finite(np.concatenate([o[y], o[x]]), k)

    def _native(self, phase: Any, run: _Run, *step: int) -> None:
        """One phase of the batched stepper on ``run``: the first failing FMU raises its error."""
        entries, failure = self._args
        # one comparison per plant in C (an FMU instance equals only itself); the loop below
        # only names the plant
        if list(map(_SLAVE, run.plants)) != run.slaves:
            self._refuse_freed(run)
        if phase(entries, run.lo, run.hi, *step, failure):
            f = self._failure
            plant = self._batched[int(f.index)]
            plant._fail(_BATCH_CALLS[f.call], f.status, step[0] if step else self._k)

    def _refuse_freed(self, run: _Run) -> None:
        """Raise for the first plant of ``run`` whose FMU instance is not the batch's."""
        slaves = self._slaves
        for n in range(run.lo, run.hi):
            p = self._batched[n]
            if p._slave is None or p._slave is not slaves[n]:
                raise ParticipantError(
                    f"{p.name}: the batch stepper holds FMU handles that were freed "
                    "(the plant was terminated or set up again after the PlantBatch was made)",
                    participant=p.name,
                )
