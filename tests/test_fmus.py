"""Tests for bipform.fmus: the discrete-time LTI plant FMUs (FMI 2.0 / 3.0 CS) and the builder.

Everything here builds and runs real FMUs (a C compiler is needed). Built FMUs are shared
through module-scoped fixtures; the builder cache is a per-module / per-test temporary dir.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import zipfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import fmpy
import numpy as np
import pytest
from bipform.fmus import builder
from bipform.fmus.builder import (
    FmuBuildError,
    build_plant_fmu,
    compile_count,
    fmu_sha256,
    plant_layout,
)
from fmpy import read_model_description
from fmpy.fmi1 import FMICallException
from fmpy.fmi2 import FMU2Slave
from fmpy.fmi3 import FMU3Slave
from fmpy.validation import validate_fmu

pytestmark = [
    pytest.mark.fmu,
    pytest.mark.skipif(
        not (os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")),
        reason="needs a C compiler",
    ),
]

TOL = 1e-12
TS = 0.01  # exactly 10 ms: libcosim counts time in integer nanoseconds


# --------------------------------------------------------------------------------------------
# plants and the numpy reference
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Plant:
    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    x0: np.ndarray
    Ts: float = TS

    @property
    def n(self) -> int:
        return self.A.shape[0]

    @property
    def m(self) -> int:
        return self.B.shape[1]

    @property
    def p(self) -> int:
        return self.C.shape[0]


def make_plant(n: int, m: int, p: int, *, feedthrough: bool, seed: int) -> Plant:
    """Random plant with spectral radius 0.97 and (optionally) a sparse nonzero D."""
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(n, n))
    A *= 0.97 / max(abs(np.linalg.eigvals(A)))
    B = rng.normal(size=(n, m))
    C = rng.normal(size=(p, n))
    D = np.zeros((p, m))
    if feedthrough and m > 0:
        D = rng.normal(size=(p, m))
        D[rng.random(size=(p, m)) < 0.4] = 0.0
        D[0, 0] = 1.5  # at least one nonzero
    x0 = rng.normal(size=n)
    return Plant(A, B, C, D, x0)


def reference(plant: Plant, U: np.ndarray, samples_per_step: int) -> tuple[np.ndarray, np.ndarray]:
    """numpy recursion: per communication step i, y_i = C x + D u_i, then hold u_i for
    samples_per_step samples. Returns (Y, X) with X[i] the state at the start of step i."""
    x = plant.x0.copy()
    Y, X = [], []
    for u in U:
        X.append(x.copy())
        Y.append(plant.C @ x + plant.D @ u)
        for _ in range(samples_per_step):
            x = plant.A @ x + plant.B @ u
    return np.array(Y), np.array(X)


def rel_err(got: np.ndarray, ref: np.ndarray) -> float:
    return float(
        np.max(np.abs(got - ref), initial=0.0) / max(1.0, np.max(np.abs(ref), initial=0.0))
    )


# --------------------------------------------------------------------------------------------
# building the FMUs (module scope)
# --------------------------------------------------------------------------------------------

CASES: dict[str, tuple[int, int, int, bool]] = {
    "n1m1p1_D": (1, 1, 1, True),
    "n4m2p3": (4, 2, 3, False),
    "n4m2p3_D": (4, 2, 3, True),
    "n12m3p2_D": (12, 3, 2, True),
    "n12m1p4": (12, 1, 4, False),
    "leader_n4m0p2": (4, 0, 2, False),
}
VERSIONS = (2, 3)


@dataclass
class Built:
    name: str
    plant: Plant
    version: int
    path: Path
    unzipdir: Path

    @property
    def md(self) -> Any:
        return read_model_description(str(self.path))


@pytest.fixture(scope="module")
def fmu_cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("fmu-cache")


@pytest.fixture(scope="module")
def built(
    tmp_path_factory: pytest.TempPathFactory, fmu_cache: Path
) -> dict[tuple[str, int], Built]:
    out = tmp_path_factory.mktemp("fmus")
    result = {}
    for seed, (case, (n, m, p, feedthrough)) in enumerate(CASES.items()):
        plant = make_plant(n, m, p, feedthrough=feedthrough, seed=seed)
        for version in VERSIONS:
            name = "leader" if m == 0 else f"follower_{seed}"
            path = build_plant_fmu(
                out / f"{case}_fmi{version}.fmu",
                plant.A,
                plant.B,
                plant.C,
                plant.D,
                plant.x0,
                plant.Ts,
                model_name=name,
                fmi_version=version,
                description=f"test plant {case}",
                cache_dir=fmu_cache,
            )
            unzipdir = out / f"{case}_fmi{version}"
            fmpy.extract(str(path), str(unzipdir))
            result[(case, version)] = Built(case, plant, version, path, unzipdir)
    return result


ALL = [(c, v) for c in CASES for v in VERSIONS]
ALL_IDS = [f"{c}-fmi{v}" for c, v in ALL]


# --------------------------------------------------------------------------------------------
# a thin driver over fmpy's FMU2Slave / FMU3Slave
# --------------------------------------------------------------------------------------------


class Sim:
    """Drive one FMU instance through fmpy with the lock-step call order of a master."""

    def __init__(
        self,
        b: Built,
        name: str = "plant",
        log: list[str] | None = None,
        unzipdir: Path | None = None,
        guid: str | None = None,
    ) -> None:
        self.b = b
        self.plant = b.plant
        self.v = b.version
        self.lay = plant_layout(b.plant.n, b.plant.m, b.plant.p, b.version)
        md = b.md
        self.log = log if log is not None else []
        kwargs = dict(
            guid=guid if guid is not None else md.guid,
            unzipDirectory=str(unzipdir or b.unzipdir),
            modelIdentifier=md.coSimulation.modelIdentifier,
            instanceName=name,
        )
        if self.v == 2:
            from fmpy import calloc, free
            from fmpy.fmi2 import (
                fmi2CallbackAllocateMemoryTYPE,
                fmi2CallbackFreeMemoryTYPE,
                fmi2CallbackFunctions,
                fmi2CallbackLoggerTYPE,
            )

            self.fmu = FMU2Slave(**kwargs)
            cb = fmi2CallbackFunctions()
            cb.logger = fmi2CallbackLoggerTYPE(self._log2)
            cb.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
            cb.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
            self._callbacks = cb  # keep alive
            self.fmu.instantiate(callbacks=cb)
            self.fmu.setupExperiment(startTime=0.0)
            self.fmu.enterInitializationMode()
        else:
            self.fmu = FMU3Slave(**kwargs)
            self.fmu.instantiate(logMessage=self._log3)
            self.fmu.enterInitializationMode(startTime=0.0)

    def _log2(self, env: Any, name: bytes, status: int, category: bytes, message: bytes) -> None:
        self.log.append(f"[{name.decode()}|{status}|{category.decode()}] {message.decode()}")

    def _log3(self, env: Any, status: int, category: bytes, message: bytes) -> None:
        self.log.append(f"[{status}|{category.decode()}] {message.decode()}")

    # -- values
    def set(self, vrs: tuple[int, ...], values: np.ndarray) -> None:
        values = [float(v) for v in np.ravel(values)]
        if self.v == 2:
            self.fmu.setReal(list(vrs), values)
        else:
            self.fmu.setFloat64(list(vrs), values)

    def get(self, vrs: tuple[int, ...], size: int) -> np.ndarray:
        if self.v == 2:
            return np.array(self.fmu.getReal(list(vrs)))
        return np.array(self.fmu.getFloat64(list(vrs), nValues=size))

    def set_u(self, u: np.ndarray) -> None:
        if self.plant.m:
            self.set(self.lay.u, u)

    def y(self) -> np.ndarray:
        return self.get(self.lay.y, self.plant.p)

    def x(self) -> np.ndarray:
        return self.get(self.lay.x, self.plant.n)

    # -- modes
    def init_done(self) -> Sim:
        self.fmu.exitInitializationMode()
        return self

    def step(self, t: float, h: float) -> None:
        self.fmu.doStep(currentCommunicationPoint=t, communicationStepSize=h)

    def run(
        self, U: np.ndarray, samples_per_step: int, i0: int = 0
    ) -> tuple[np.ndarray, np.ndarray]:
        """Per step: set u -> get y, x -> doStep. Returns (Y, X)."""
        h = samples_per_step * self.plant.Ts
        Y, X = [], []
        for i, u in enumerate(U, start=i0):
            self.set_u(u)
            Y.append(self.y())
            X.append(self.x())
            self.step(i * h, h)
        return np.array(Y), np.array(X)

    # -- FMU state
    def get_state(self) -> Any:
        return self.fmu.getFMUstate() if self.v == 2 else self.fmu.getFMUState()

    def set_state(self, s: Any) -> None:
        if self.v == 2:
            self.fmu.setFMUstate(s)
        else:
            self.fmu.setFMUState(s)

    def free_state(self, s: Any) -> None:
        if self.v == 2:
            self.fmu.freeFMUstate(s)
        else:
            self.fmu.freeFMUState(s)

    def serialize(self, s: Any) -> bytes:
        return self.fmu.serializeFMUstate(s) if self.v == 2 else self.fmu.serializeFMUState(s)

    def deserialize(self, data: bytes) -> Any:
        if self.v == 2:
            return self.fmu.deSerializeFMUstate(data)
        return self.fmu.deserializeFMUState(data)

    def close(self) -> None:
        try:
            self.fmu.terminate()
        finally:
            self.fmu.freeInstance()


@pytest.fixture
def open_sim() -> Any:
    sims: list[Sim] = []

    def factory(*args: Any, **kwargs: Any) -> Sim:
        sim = Sim(*args, **kwargs)
        sims.append(sim)
        return sim

    yield factory
    for sim in sims:
        try:
            sim.close()
        except FMICallException:
            sim.fmu.freeInstance()


def random_inputs(plant: Plant, steps: int, seed: int) -> np.ndarray:
    return np.random.default_rng(1000 + seed).normal(size=(steps, plant.m))


# --------------------------------------------------------------------------------------------
# model description
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("case,version", ALL, ids=ALL_IDS)
def test_validate_fmu_clean(built: dict, case: str, version: int) -> None:
    b = built[(case, version)]
    assert validate_fmu(str(b.path)) == []
    assert validate_fmu(str(b.unzipdir)) == []


@pytest.mark.parametrize("case,version", ALL, ids=ALL_IDS)
def test_layout_and_model_structure(built: dict, case: str, version: int) -> None:
    """Names/value references follow plant_layout; outputs depend on u exactly where D != 0."""
    b = built[(case, version)]
    P, md = b.plant, b.md
    lay = plant_layout(P.n, P.m, P.p, version)
    by_name = {v.name: v for v in md.modelVariables}
    assert md.coSimulation.canGetAndSetFMUstate and md.coSimulation.canSerializeFMUstate
    assert float(md.defaultExperiment.stepSize) == P.Ts

    if version == 2:
        assert md.guid.startswith("{") and len(md.guid) == 38
        for label, vrs in (("u", lay.u), ("y", lay.y), ("x", lay.x), ("x0", lay.x0)):
            assert [by_name[f"{label}[{i + 1}]"].valueReference for i in range(len(vrs))] == list(
                vrs
            )
        for label, mat, vrs in (
            ("A", P.A, lay.A),
            ("B", P.B, lay.B),
            ("C", P.C, lay.C),
            ("D", P.D, lay.D),
        ):
            for i in range(mat.shape[0]):
                for j in range(mat.shape[1]):
                    var = by_name[f"{label}[{i + 1},{j + 1}]"]
                    assert var.valueReference == vrs[i * mat.shape[1] + j]
                    assert var.causality == "parameter" and var.variability == "fixed"
                    assert float(var.start) == mat[i, j]  # exact round trip
        assert by_name["Ts"].valueReference == 0 and float(by_name["Ts"].start) == P.Ts
        for l_ in range(P.m):
            assert by_name[f"u[{l_ + 1}]"].causality == "input"
        deps = {o.variable.name: sorted(d.name for d in o.dependencies) for o in md.outputs}
        for j in range(P.p):
            assert deps[f"y[{j + 1}]"] == sorted(
                f"u[{l_ + 1}]" for l_ in range(P.m) if P.D[j, l_] != 0
            )
        for i in range(P.n):
            assert deps[f"x[{i + 1}]"] == []
    else:
        for label, vrs in (("u", lay.u), ("B", lay.B), ("D", lay.D)):
            assert (label in by_name) == bool(P.m)
            if P.m:
                assert by_name[label].valueReference == vrs[0]
        for label, shape in (
            ("A", (P.n, P.n)),
            ("C", (P.p, P.n)),
            ("x0", (P.n,)),
            ("y", (P.p,)),
            ("x", (P.n,)),
        ):
            var = by_name[label]
            assert var.valueReference == getattr(lay, label)[0]
            assert tuple(int(d.start) for d in var.dimensions) == shape
        assert by_name["time"].causality == "independent"
        np.testing.assert_array_equal(
            np.array(by_name["A"].start.split(), float).reshape(P.n, P.n), P.A
        )
        deps = {o.variable.name: [d.name for d in o.dependencies] for o in md.outputs}
        assert deps["y"] == (["u"] if np.any(P.D != 0) else [])
        assert deps["x"] == []


def test_guids_differ_between_plants(built: dict) -> None:
    guids = {b.md.guid for b in built.values()}
    assert len(guids) == len(built)


# --------------------------------------------------------------------------------------------
# open-loop stepping through fmpy
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("samples_per_step", [1, 3])
@pytest.mark.parametrize("case,version", ALL, ids=ALL_IDS)
def test_open_loop_matches_numpy(
    built: dict, open_sim: Callable, case: str, version: int, samples_per_step: int
) -> None:
    b = built[(case, version)]
    U = random_inputs(b.plant, 40, seed=samples_per_step)
    sim = open_sim(b).init_done()
    Y, X = sim.run(U, samples_per_step)
    Yref, Xref = reference(b.plant, U, samples_per_step)
    assert Y.shape == Yref.shape and X.shape == Xref.shape
    assert rel_err(X, Xref) <= TOL
    assert rel_err(Y, Yref) <= TOL
    # the run really moved (guards against a test that compares zeros with zeros)
    assert np.max(np.abs(Xref[-1] - Xref[0])) > 1e-3


@pytest.mark.parametrize("version", VERSIONS)
def test_y_reflects_current_input(built: dict, open_sim: Callable, version: int) -> None:
    """Direct feedthrough: y changes with u before any doStep, x does not."""
    b = built[("n4m2p3_D", version)]
    P = b.plant
    sim = open_sim(b).init_done()
    sim.step(0.0, P.Ts)
    x = sim.x()
    np.testing.assert_allclose(x, P.A @ P.x0, rtol=0, atol=1e-14)
    for u in (np.array([1.0, -2.0]), np.array([0.25, 4.0]), np.zeros(2)):
        sim.set_u(u)
        np.testing.assert_array_equal(sim.x(), x)
        assert rel_err(sim.y(), P.C @ x + P.D @ u) <= TOL
    sim.set_u(np.array([3.0, 0.0]))
    y1 = sim.y()
    sim.set_u(np.array([-3.0, 0.0]))
    assert abs(sim.y()[0] - y1[0]) == pytest.approx(6.0 * abs(P.D[0, 0]))


@pytest.mark.parametrize("version", VERSIONS)
def test_leader_without_inputs(built: dict, open_sim: Callable, version: int) -> None:
    b = built[("leader_n4m0p2", version)]
    P = b.plant
    assert P.m == 0
    md = b.md
    assert not [v for v in md.modelVariables if v.causality == "input"]
    sim = open_sim(b).init_done()
    Y, X = sim.run(np.zeros((25, 0)), 2)
    Yref, Xref = reference(P, np.zeros((25, 0)), 2)
    assert rel_err(X, Xref) <= TOL and rel_err(Y, Yref) <= TOL


@pytest.mark.parametrize("version", VERSIONS)
def test_doStep_rejects_wrong_time_and_non_multiple_step(
    built: dict, open_sim: Callable, version: int
) -> None:
    b = built[("n4m2p3_D", version)]
    P = b.plant
    log: list[str] = []
    sim = open_sim(b, name="victim_7", log=log).init_done()
    u = np.array([0.5, -1.0])
    sim.set_u(u)
    bad_calls = [
        (0.5 * P.Ts, P.Ts, "internal time"),  # wrong time
        (P.Ts, P.Ts, "internal time"),  # one sample ahead
        (0.0, 1.5 * P.Ts, "multiple"),  # not a multiple
        (0.0, P.Ts * (1 + 1e-6), "multiple"),  # outside the 1e-9 tolerance
        (0.0, 0.0, "multiple"),
        (0.0, -P.Ts, "multiple"),
    ]
    for t, h, needle in bad_calls:
        log.clear()
        with pytest.raises(FMICallException):
            sim.step(t, h)
        text = "\n".join(log)
        assert "victim_7" in text and needle in text, text
    log.clear()
    # within tolerance is fine; the rejected calls left the state alone
    sim.step(0.0, 2 * P.Ts * (1 + 1e-12))
    np.testing.assert_allclose(sim.x(), P.A @ (P.A @ P.x0 + P.B @ u) + P.B @ u, rtol=0, atol=1e-13)
    sim.step(2 * P.Ts, P.Ts)
    with pytest.raises(FMICallException):
        sim.step(2 * P.Ts, P.Ts)  # time did advance to 3*Ts
    assert "currentCommunicationPoint=0.02" in log[-1] and "+ 3*Ts" in log[-1], log[-1]


@pytest.mark.parametrize("version", VERSIONS)
def test_parameters_settable_only_before_initialisation(
    built: dict, open_sim: Callable, version: int
) -> None:
    b = built[("n4m2p3_D", version)]
    P = b.plant
    lay = plant_layout(P.n, P.m, P.p, version)
    A2, x02, D2 = 0.5 * P.A, P.x0 + 1.0, P.D * 0.0 + 2.0
    log: list[str] = []
    sim = open_sim(b, log=log)
    sim.set(lay.A, A2)
    sim.set(lay.x0, x02)
    sim.set(lay.D, D2)
    np.testing.assert_array_equal(sim.x(), x02)  # before initialisation the state is x0
    sim.init_done()
    U = random_inputs(P, 20, seed=5)
    Y, X = sim.run(U, 1)
    Yref, Xref = reference(Plant(A2, P.B, P.C, D2, x02), U, 1)
    assert rel_err(X, Xref) <= TOL and rel_err(Y, Yref) <= TOL
    for vrs, value in ((lay.A, A2), (lay.x0, x02), (lay.Ts, [0.5])):
        log.clear()
        with pytest.raises(FMICallException):
            sim.set(vrs, value)
        assert "fixed" in "\n".join(log)
    with pytest.raises(FMICallException):
        sim.set(lay.y, np.zeros(P.p))  # outputs are never settable


@pytest.mark.parametrize("version", VERSIONS)
def test_wrong_guid_is_rejected_at_instantiate(built: dict, version: int) -> None:
    b = built[("n4m2p3", version)]
    log: list[str] = []
    with pytest.raises(Exception, match="(?i)instantiate"):
        Sim(b, name="wrong_guid", log=log, guid="{00000000-0000-0000-0000-000000000000}")
    text = "\n".join(log)
    assert "wrong_guid" in text and b.md.guid in text and "{00000000-0000" in text, text


# --------------------------------------------------------------------------------------------
# FMU state
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("case", ["n4m2p3_D", "n12m3p2_D", "leader_n4m0p2"])
@pytest.mark.parametrize("version", VERSIONS)
def test_fmu_state_get_set_restores_trajectory(
    built: dict, open_sim: Callable, case: str, version: int
) -> None:
    b = built[(case, version)]
    U = random_inputs(b.plant, 30, seed=7)
    sim = open_sim(b).init_done()
    sim.run(U[:10], 2)
    state = sim.get_state()
    Y1, X1 = sim.run(U[10:], 2, i0=10)
    sim.set_state(state)
    Y2, X2 = sim.run(U[10:], 2, i0=10)
    assert Y1.tobytes() == Y2.tobytes() and X1.tobytes() == X2.tobytes()  # bitwise
    Yref, Xref = reference(b.plant, U, 2)
    assert rel_err(X1, Xref[10:]) <= TOL and rel_err(Y1, Yref[10:]) <= TOL
    sim.free_state(state)


@pytest.mark.parametrize("version", VERSIONS)
def test_fmu_state_serialize_roundtrip(built: dict, open_sim: Callable, version: int) -> None:
    b = built[("n12m3p2_D", version)]
    U = random_inputs(b.plant, 30, seed=8)
    sim = open_sim(b, name="first").init_done()
    sim.run(U[:12], 1)
    state = sim.get_state()
    blob = sim.serialize(state)
    sim.free_state(state)
    assert isinstance(blob, bytes) and len(blob) > 8 * b.plant.n * b.plant.n
    Y1, X1 = sim.run(U[12:], 1, i0=12)

    restored = sim.deserialize(blob)
    sim.set_state(restored)
    Y2, X2 = sim.run(U[12:], 1, i0=12)
    assert Y1.tobytes() == Y2.tobytes() and X1.tobytes() == X2.tobytes()

    # a fresh instance (second instance of the same FMU) continues from the serialized state
    other = open_sim(b, name="second")
    s2 = other.deserialize(blob)
    other.set_state(s2)
    Y3, X3 = other.run(U[12:], 1, i0=12)
    assert Y1.tobytes() == Y3.tobytes() and X1.tobytes() == X3.tobytes()

    # a corrupted blob is rejected
    log: list[str] = []
    third = open_sim(b, name="third", log=log)
    with pytest.raises(FMICallException):
        third.deserialize(b"x" * len(blob))
    assert "does not belong" in "\n".join(log)


# --------------------------------------------------------------------------------------------
# libcosimpy (Open Simulation Platform), FMI 2 only
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("case", ["n4m2p3_D", "leader_n4m0p2", "n12m1p4"])
def test_libcosimpy_matches_numpy(built: dict, case: str) -> None:
    cosim = pytest.importorskip("libcosimpy.CosimExecution")
    from libcosimpy.CosimLogging import CosimLogLevel, log_output_level
    from libcosimpy.CosimManipulator import CosimManipulator
    from libcosimpy.CosimObserver import CosimObserver
    from libcosimpy.CosimSlave import CosimLocalSlave

    log_output_level(CosimLogLevel.ERROR)
    b = built[(case, 2)]
    P = b.plant
    lay = plant_layout(P.n, P.m, P.p, 2)
    execution = cosim.CosimExecution.from_step_size(round(P.Ts * 1e9))
    idx = execution.add_local_slave(CosimLocalSlave(fmu_path=str(b.path), instance_name="plant"))
    observer = CosimObserver.create_last_value()
    execution.add_observer(observer)
    manipulator = CosimManipulator.create_override()
    execution.add_manipulator(manipulator)

    names = {v.name.decode(): v.reference for v in execution.slave_variables(idx)}
    assert [names[f"u[{i + 1}]"] for i in range(P.m)] == list(lay.u)
    assert [names[f"x[{i + 1}]"] for i in range(P.n)] == list(lay.x)

    U = random_inputs(P, 30, seed=9)
    X, Y = [], []
    for u in U:
        if P.m:
            assert manipulator.slave_real_values(idx, list(lay.u), [float(v) for v in u])
        assert execution.step(1)
        values = observer.last_real_values(idx, list(lay.y) + list(lay.x))
        Y.append(values[: P.p])
        X.append(values[P.p :])
    # after step k the observer sees x(k+1) and y = C x(k+1) + D u_k (u_k still applied)
    _, Xref = reference(P, np.vstack([U, np.zeros((1, P.m))]), 1)
    Xref = Xref[1:]
    Yref = Xref @ P.C.T + U @ P.D.T
    assert rel_err(np.array(X), Xref) <= TOL
    assert rel_err(np.array(Y), Yref) <= TOL
    assert execution.status().current_time == round(30 * P.Ts * 1e9)


# --------------------------------------------------------------------------------------------
# rebuilding from the shipped sources (fmpy compile)
# --------------------------------------------------------------------------------------------


@pytest.mark.skipif(shutil.which("cmake") is None, reason="fmpy.build needs cmake")
@pytest.mark.parametrize("version", VERSIONS)
def test_rebuild_from_sources(
    built: dict, open_sim: Callable, tmp_path: Path, version: int
) -> None:
    from fmpy.build import build_platform_binary

    b = built[("n4m2p3_D", version)]
    unzipdir = tmp_path / "rebuilt"
    fmpy.extract(str(b.path), str(unzipdir))
    shutil.rmtree(unzipdir / "binaries")
    (tmp_path / "build").mkdir()
    build_platform_binary(str(unzipdir), build_dir=str(tmp_path / "build"))
    folder = fmpy.platform if version == 2 else fmpy.platform_tuple
    lib = (
        unzipdir
        / "binaries"
        / folder
        / f"{b.md.coSimulation.modelIdentifier}{fmpy.sharedLibraryExtension}"
    )
    assert lib.is_file()
    assert validate_fmu(str(unzipdir)) == []

    U = random_inputs(b.plant, 30, seed=10)
    Y1, X1 = open_sim(b, name="original").init_done().run(U, 3)
    Y2, X2 = open_sim(b, name="rebuilt", unzipdir=unzipdir).init_done().run(U, 3)
    assert rel_err(Y2, Y1) <= TOL and rel_err(X2, X1) <= TOL


# --------------------------------------------------------------------------------------------
# builder: cache, validation, compiler errors
# --------------------------------------------------------------------------------------------


SMALL = make_plant(2, 1, 1, feedthrough=True, seed=42)


def build_small(out: Path, cache: Path, plant: Plant = SMALL, **kwargs: Any) -> Path:
    return build_plant_fmu(
        out, plant.A, plant.B, plant.C, plant.D, plant.x0, plant.Ts, cache_dir=cache, **kwargs
    )


@pytest.mark.parametrize("version", VERSIONS)
def test_cache_hit_skips_compilation(tmp_path: Path, version: int) -> None:
    cache = tmp_path / "cache"
    before = compile_count()
    a = build_small(tmp_path / "a.fmu", cache, fmi_version=version)
    assert compile_count() == before + 1
    b = build_small(tmp_path / "b.fmu", cache, fmi_version=version)
    assert compile_count() == before + 1  # cache hit
    assert fmu_sha256(a) == fmu_sha256(b)
    A2 = SMALL.A.copy()
    A2[0, 0] += 1e-9
    c = build_small(
        tmp_path / "c.fmu",
        cache,
        Plant(A2, SMALL.B, SMALL.C, SMALL.D, SMALL.x0),
        fmi_version=version,
    )
    assert compile_count() == before + 2  # a different matrix compiles
    assert read_model_description(str(c)).guid != read_model_description(str(a)).guid
    build_small(tmp_path / "d.fmu", cache, fmi_version=version, model_name="other")
    assert compile_count() == before + 3  # a different name compiles too
    other_version = 5 - version
    build_small(tmp_path / "e.fmu", cache, fmi_version=other_version)
    assert compile_count() == before + 4


def test_build_is_reproducible(tmp_path: Path) -> None:
    a = build_small(tmp_path / "a.fmu", tmp_path / "cache1")
    b = build_small(tmp_path / "b.fmu", tmp_path / "cache2")
    assert fmu_sha256(a) == fmu_sha256(b) == hashlib.sha256(a.read_bytes()).hexdigest()


def test_cache_dir_from_environment(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    cache = tmp_path / "envcache"
    monkeypatch.setenv("BIPFORM_FMU_CACHE", str(cache))
    assert builder.default_cache_dir() == cache
    out = build_plant_fmu(
        tmp_path / "x.fmu", SMALL.A, SMALL.B, SMALL.C, SMALL.D, SMALL.x0, SMALL.Ts
    )
    cached = list(cache.glob("*.fmu"))
    assert len(cached) == 1 and fmu_sha256(cached[0]) == fmu_sha256(out)
    # a corrupted cache entry is rebuilt, not copied
    cached[0].write_bytes(b"not a zip")
    before = compile_count()
    out2 = build_plant_fmu(
        tmp_path / "y.fmu", SMALL.A, SMALL.B, SMALL.C, SMALL.D, SMALL.x0, SMALL.Ts
    )
    assert compile_count() == before + 1 and zipfile.is_zipfile(out2)


def test_fmu_contents(tmp_path: Path) -> None:
    f2 = build_small(tmp_path / "p2.fmu", tmp_path / "c", model_name="follower_3")
    f3 = build_small(tmp_path / "p3.fmu", tmp_path / "c", model_name="follower_3", fmi_version=3)
    n2 = set(zipfile.ZipFile(f2).namelist())
    n3 = set(zipfile.ZipFile(f3).namelist())
    so = fmpy.sharedLibraryExtension
    assert f"binaries/{fmpy.platform}/follower_3{so}" in n2
    assert f"binaries/{fmpy.platform_tuple}/follower_3{so}" in n3
    common = {
        "modelDescription.xml",
        "sources/plant_model.c",
        "sources/plant_model.h",
        "sources/plant_common.c",
        "sources/plant_common.h",
        "sources/plant_config.h",
    }
    assert common | {"sources/fmi2_functions.c"} <= n2
    assert common | {"sources/fmi3_functions.c", "sources/buildDescription.xml"} <= n3
    md2 = read_model_description(str(f2))
    assert md2.buildConfigurations[0].sourceFileSets[0].sourceFiles == [
        "plant_model.c",
        "plant_common.c",
        "fmi2_functions.c",
    ]
    md3 = read_model_description(str(f3))
    assert md3.buildConfigurations[0].sourceFileSets[0].sourceFiles == [
        "plant_model.c",
        "plant_common.c",
        "fmi3_functions.c",
    ]
    # out_path may be a directory
    d = tmp_path / "dir"
    d.mkdir()
    assert build_small(d, tmp_path / "c", model_name="leader") == d / "leader.fmu"


@pytest.mark.parametrize(
    "change,needle",
    [
        (dict(A=np.ones((2, 3))), "A"),
        (dict(A=np.ones(2)), "A"),
        (dict(B=np.ones((3, 1))), "B"),
        (dict(C=np.ones((1, 3))), "C"),
        (dict(D=np.ones((2, 1))), "D"),
        (dict(D=np.ones((1, 2))), "D"),
        (dict(x0=np.ones(3)), "x0"),
        (dict(Ts=0.0), "Ts"),
        (dict(Ts=-0.1), "Ts"),
        (dict(Ts=float("nan")), "Ts"),
        (dict(A=np.array([[np.nan, 0], [0, 1]])), "A"),
        (dict(B=[["a"], ["b"]]), "B"),
    ],
)
def test_bad_arguments_raise_value_error(tmp_path: Path, change: dict, needle: str) -> None:
    args = dict(A=SMALL.A, B=SMALL.B, C=SMALL.C, D=SMALL.D, x0=SMALL.x0, Ts=SMALL.Ts)
    args.update(change)
    before = compile_count()
    with pytest.raises(ValueError, match=rf"\b{needle}\b") as info:
        build_plant_fmu(tmp_path / "bad.fmu", cache_dir=tmp_path / "c", **args)
    if "must have shape" in str(info.value):
        assert "got shape" in str(info.value)
    assert compile_count() == before
    assert not (tmp_path / "bad.fmu").exists()


@pytest.mark.parametrize("name", ["", "1abc", "has space", "a-b", "../evil", "x" * 65])
def test_bad_model_name(tmp_path: Path, name: str) -> None:
    with pytest.raises(ValueError, match="model_name"):
        build_small(tmp_path / "bad.fmu", tmp_path / "c", model_name=name)


def test_bad_fmi_version(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="fmi_version"):
        build_small(tmp_path / "bad.fmu", tmp_path / "c", fmi_version=1)


def test_no_inputs_via_none(tmp_path: Path) -> None:
    f = build_plant_fmu(
        tmp_path / "l.fmu",
        SMALL.A,
        None,
        SMALL.C,
        None,
        SMALL.x0,
        SMALL.Ts,
        cache_dir=tmp_path / "c",
        model_name="leader",
    )
    assert validate_fmu(str(f)) == []
    assert not [v for v in read_model_description(str(f)).modelVariables if v.causality == "input"]


@pytest.mark.parametrize(
    "cc,needle",
    [
        ("/bin/false", "exit status 1"),
        ("/nonexistent/bin/cc", "not found"),
        ("sh -c 'echo compiler-says-boom >&2; exit 3'", "compiler-says-boom"),
    ],
)
def test_broken_compiler_raises_fmu_build_error(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, cc: str, needle: str
) -> None:
    monkeypatch.setenv("CC", cc)
    with pytest.raises(FmuBuildError, match=needle):
        build_small(tmp_path / "x.fmu", tmp_path / "fresh-cache")
    assert not (tmp_path / "x.fmu").exists()
    assert not list((tmp_path / "fresh-cache").glob("*.fmu"))


def test_no_compiler_on_path(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("CC", raising=False)
    monkeypatch.setenv("PATH", str(tmp_path / "empty"))
    with pytest.raises(FmuBuildError, match="no C compiler"):
        build_small(tmp_path / "x.fmu", tmp_path / "fresh-cache")


# --------------------------------------------------------------------------------------------
# the batched stepper's library (PlantBatch: tests/test_cosim.py)
# --------------------------------------------------------------------------------------------


def test_batch_library_is_compiled_once_into_the_cache(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    cache = tmp_path / "cache"
    before = compile_count()
    lib = builder.build_batch_library(cache)
    assert compile_count() == before + 1 and lib.parent == cache and lib.is_file()
    assert builder.build_batch_library(cache) == lib
    assert compile_count() == before + 1  # cache hit
    # the cached library needs no compiler; an empty cache does
    monkeypatch.setenv("CC", "/nonexistent/bin/cc")
    assert builder.build_batch_library(cache) == lib
    with pytest.raises(FmuBuildError, match="not found"):
        builder.build_batch_library(tmp_path / "fresh-cache")
    monkeypatch.setenv("CC", "/bin/false")
    with pytest.raises(FmuBuildError, match="compiling the batched stepper failed"):
        builder.build_batch_library(tmp_path / "fresh-cache")
    monkeypatch.delenv("CC")
    monkeypatch.setenv("BIPFORM_FMU_CACHE", str(cache))
    assert builder.build_batch_library() == lib


def test_batch_library_needs_a_writable_cache(tmp_path: Path) -> None:
    not_a_dir = tmp_path / "file"
    not_a_dir.write_text("")
    with pytest.raises(FmuBuildError, match="cannot write the batched stepper to the cache"):
        builder.build_batch_library(not_a_dir)
