"""Physical third-party FMUs as followers: operating points, failing plants, several FMUs per
follower, static plants (issue 19).

The FMUs are built here by pythonfmu from tests/thirdparty/: ``axis`` (a mass-spring-damper
axis with Modelica-like names, a rest position away from zero and explicit-Euler internals),
``actuator`` (a first-order lag) and ``gain`` (y = D u + offset, no state). Every expected
model is derived independently from the FMU's documented equations (Euler is exactly linear).
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest
from bipform.agents.control.identify import IdentificationError, markov_parameters
from bipform.agents.control.model import FmuRef, Follower, frozen_array

THIRDPARTY = Path(__file__).resolve().parent / "thirdparty"
TS = 0.1


def _build(model: str, outdir: Path, *, state: bool = True) -> Path:
    from pythonfmu import FmuBuilder

    outdir.mkdir(parents=True, exist_ok=True)
    options = {"canGetAndSetFMUstate": True} if state else {}
    return Path(FmuBuilder.build_FMU(THIRDPARTY / f"{model}.py", dest=outdir, **options))


@pytest.fixture(scope="module")
def fmus(tmp_path_factory):
    pytest.importorskip("pythonfmu")
    root = tmp_path_factory.mktemp("physical")
    return {m: _build(m, root) for m in ("axis", "actuator", "gain")}


def _follower(name="veh", p=1, **ref) -> Follower:
    z = frozen_array(np.zeros((0, 0)))
    return Follower(
        name=name,
        A=z,
        B=z,
        C=z,
        D=z,
        x0=frozen_array([]),
        delta=frozen_array(np.zeros(p)),
        fmu=FmuRef(**ref),
    )


def _axis_euler(m=1.0, c=2.0, d=0.8, substeps=20, Ts=TS):
    """The exact discrete model of the axis FMU at Ts (deviation state [s - s0, v])."""
    h = Ts / substeps
    E = np.array([[1.0, h], [-h * c / m, 1.0 - h * d / m]])
    F = np.array([[0.0], [h / m]])
    A = np.linalg.matrix_power(E, substeps)
    B = sum(np.linalg.matrix_power(E, j) for j in range(substeps)) @ F
    return A, B, np.array([[1.0, 0.0]]), np.zeros((1, 1))


# ------------------------------------------------------------------------------- (1) operating points


def test_offset_plant_identified_with_its_operating_point(fmus):
    from bipform.orchestrator.plants.thirdparty import identify_follower

    f = _follower(
        path=str(fmus["axis"]),
        inputs=("force.f",),
        outputs=("mass.s",),
        parameters=(("spring.s_rel0", 1.5),),
    )
    got = identify_follower(f, TS)
    assert got.y_op is not None and got.u_op is None
    np.testing.assert_allclose(got.y_op, [1.5], atol=1e-12)
    assert np.all(got.x0 == 0)  # it rests at its equilibrium
    A, B, C, D = _axis_euler()
    h_ref = markov_parameters(A, B, C, D, 60)
    h_got = markov_parameters(got.A, got.B, got.C, got.D, 60)
    assert np.max(np.abs(h_got - h_ref)) / np.max(np.abs(h_ref)) < 1e-6
    assert got.fit["fit_error"] < 1e-6
    assert got.fit["y_op"] == pytest.approx([1.5])
    assert got.fit["y_op_source"] == "identified"


def test_operating_point_given_u_op_shifts_the_equilibrium(fmus):
    from bipform.orchestrator.plants.thirdparty import identify_follower

    # at u_op = 2 N the spring (c = 2) settles 1 m further out: y_op = s0 + u_op / c,
    # but the free run starts at s0, so the model needs x0 (a transient) and y_op together
    f = _follower(
        path=str(fmus["axis"]),
        inputs=("force.f",),
        outputs=("mass.s",),
        parameters=(("spring.s_rel0", 1.5),),
        u_op=(2.0,),
        identify_steps=400,
    )
    got = identify_follower(f, TS)
    np.testing.assert_allclose(got.u_op, [2.0])
    np.testing.assert_allclose(got.y_op, [2.5], rtol=1e-6)
    assert got.fit["fit_error"] < 1e-6


def test_given_y_op_that_is_wrong_is_refused_with_what_was_found(fmus):
    from bipform.orchestrator.plants.thirdparty import identify_follower

    f = _follower(
        path=str(fmus["axis"]),
        inputs=("force.f",),
        outputs=("mass.s",),
        parameters=(("spring.s_rel0", 1.5),),
        y_op=(0.0,),
    )
    with pytest.raises(IdentificationError) as ei:
        identify_follower(f, TS)
    msg = str(ei.value)
    assert "follower veh: FMU axis.fmu" in msg
    assert "y_op = [0] (given)" in msg and "starts at [1.5]" in msg
    assert "too nonlinear" not in msg


# ------------------------------------------------------------------------------- (2) failing plants


def test_diverging_identification_names_follower_fmu_and_what_to_change(fmus):
    from bipform.orchestrator.plants.thirdparty import identify_follower

    f = _follower(
        path=str(fmus["axis"]),
        inputs=("force.f",),
        outputs=("mass.s",),
        parameters=(("spring.c", 1e4), ("substeps", 1.0), ("damper.d", 0.0)),
    )
    with pytest.raises(IdentificationError) as ei:
        identify_follower(f, TS)
    msg = str(ei.value)
    assert msg.startswith("follower veh: FMU axis.fmu: identification diverged")
    assert "smaller Ts" in msg and "fmu.u_op" in msg and "fmu.parameters" in msg
    assert "SVD did not converge" not in msg or "diverged" in msg


def test_non_finite_output_is_a_named_error_at_its_step(fmus):
    from bipform.orchestrator.plants.fmu import FmuPlant, PlantBatch, PlantValueError

    for native in (True, False):
        p = FmuPlant(
            fmus["axis"],
            "veh",
            inputs=["force.f"],
            outputs=["mass.s"],
            states=["mass.v"],
            Ts=TS,
            start_values={"fault.nan_step": 7.0},
        )
        p.setup()
        try:
            batch = PlantBatch([p], native=native)
            with pytest.raises(PlantValueError) as ei:
                for k in range(20):
                    batch.get()
                    batch.set_inputs([np.array([0.1])])
                    batch.do_step(k)
            e = ei.value
            assert (e.participant, e.step, e.variable) == ("veh", 7, "mass.s")
            assert k == 7  # steps 0..6 completed
            assert str(e).startswith("veh: FMU axis.fmu: output 'mass.s' = nan at step 7")
        finally:
            p.terminate()


# --------------------------------------------------------------------------- (4) several FMUs


def test_system_refuses_loops_and_double_sources():
    from bipform.orchestrator.plants.system import (
        AlgebraicLoopError,
        Component,
        Connection,
        PlantSystem,
        PlantSystemError,
        Port,
    )

    comps = (Component("a", "a.fmu"), Component("b", "b.fmu"), Component("c", "c.fmu"))
    P = Port.parse
    ok = PlantSystem(
        comps,
        (Connection(P("b.y"), P("c.u")), Connection(P("a.y"), P("b.u"))),
        inputs=(P("a.u"),),
        outputs=(P("c.y"),),
    )
    assert ok.order == ("a", "b", "c")
    assert P("mass.body.s") == Port("mass", "body.s")  # Modelica names keep their dots
    with pytest.raises(AlgebraicLoopError) as ei:
        PlantSystem(
            comps,
            (
                Connection(P("a.y"), P("b.u")),
                Connection(P("b.y"), P("c.u")),
                Connection(P("c.y"), P("b.w")),
            ),
            inputs=(P("a.u"),),
            outputs=(P("c.y"),),
        )
    assert ei.value.loop == ("b", "c")
    assert "b -> c -> b" in str(ei.value)
    with pytest.raises(PlantSystemError, match="already set by u"):
        PlantSystem(comps, (Connection(P("a.y"), P("b.u")),), inputs=(P("b.u"),))
    with pytest.raises(PlantSystemError, match="no component 'd'"):
        PlantSystem(comps, inputs=(P("d.u"),))
    with pytest.raises(PlantSystemError, match="no '.'"):
        Component("a.b", "x.fmu")


def _two_axes(fmus, **kw):
    from bipform.orchestrator.plants.system import Component, PlantSystem, Port

    sysm = PlantSystem(
        (
            Component("x", str(fmus["axis"]), (("spring.s_rel0", 1.0),)),
            Component("y", str(fmus["axis"]), (("spring.s_rel0", -2.0), ("mass.m", 2.0))),
        ),
        inputs=(Port("x", "force.f"), Port("y", "force.f")),
        outputs=(Port("x", "mass.s"), Port("y", "mass.s")),
    )
    return _follower(
        p=2,
        path="",
        inputs=("x.force.f", "y.force.f"),
        outputs=("x.mass.s", "y.mass.s"),
        system=sysm,
        **kw,
    )


def test_two_siso_fmus_make_one_2d_follower(fmus):
    from bipform.orchestrator.plants.thirdparty import identify_follower

    got = identify_follower(_two_axes(fmus), TS)
    assert got.n == 4 and got.m == 2 and got.p == 2
    np.testing.assert_allclose(got.y_op, [1.0, -2.0], atol=1e-12)
    Ax, Bx, Cx, Dx = _axis_euler()
    Ay, By, Cy, Dy = _axis_euler(m=2.0)
    h = markov_parameters(got.A, got.B, got.C, got.D, 60)
    hx = markov_parameters(Ax, Bx, Cx, Dx, 60)[:, 0, 0]
    hy = markov_parameters(Ay, By, Cy, Dy, 60)[:, 0, 0]
    assert np.max(np.abs(h[:, 0, 0] - hx)) < 1e-6 * np.max(np.abs(hx))
    assert np.max(np.abs(h[:, 1, 1] - hy)) < 1e-6 * np.max(np.abs(hy))
    assert np.max(np.abs(h[:, 0, 1])) < 1e-9 and np.max(np.abs(h[:, 1, 0])) < 1e-9
    assert set(got.fit["components"]) == {"x", "y"}


def test_actuator_fmu_drives_a_vehicle_fmu(fmus):
    from bipform.orchestrator.plants.system import Component, Connection, PlantSystem, Port
    from bipform.orchestrator.plants.thirdparty import identify_follower

    sysm = PlantSystem(
        (
            Component("veh", str(fmus["axis"]), (("spring.s_rel0", 0.0),)),
            Component("act", str(fmus["actuator"]), (("lag.T", 0.2),)),
        ),
        (Connection(Port("act", "y"), Port("veh", "force.f"), factor=3.0, offset=0.0),),
        inputs=(Port("act", "u"),),
        outputs=(Port("veh", "mass.s"),),
    )
    assert sysm.order == ("act", "veh")
    f = _follower(path="", inputs=("act.u",), outputs=("veh.mass.s",), system=sysm)
    got = identify_follower(f, TS)
    # the chain: actuator lag (Euler, 10 substeps), times 3, into the axis (Euler, 20 substeps)
    ha = 0.01
    a_act = (1 - ha / 0.2) ** 10
    b_act = sum((1 - ha / 0.2) ** j for j in range(10)) * ha / 0.2
    A, B, C, _ = _axis_euler()
    Ac = np.block([[np.array([[a_act]]), np.zeros((1, 2))], [3.0 * B, A]])
    Bc = np.array([[b_act], [0.0], [0.0]])
    Cc = np.hstack([np.zeros((1, 1)), C])
    href = markov_parameters(Ac, Bc, Cc, np.zeros((1, 1)), 60)
    hgot = markov_parameters(got.A, got.B, got.C, got.D, 60)
    assert got.n == 3
    assert np.max(np.abs(hgot - href)) < 1e-6 * np.max(np.abs(href))


# ------------------------------------------------------------------------------ (6) static plants


def test_static_plant_is_identified_with_its_offset(fmus):
    from bipform.orchestrator.plants.thirdparty import identify_follower

    f = _follower(p=2, path=str(fmus["gain"]), inputs=("u1", "u2"), outputs=("y1", "y2"))
    got = identify_follower(f, TS)
    assert got.n == 0
    np.testing.assert_allclose(got.D, [[2.0, -1.0], [0.0, 1.0]], atol=1e-9)
    np.testing.assert_allclose(got.y_op, [0.3, -0.1], atol=1e-12)


# ------------------------------------------------------------------------------- (3) FMI 3 arrays


@pytest.fixture(scope="module")
def fmi3(tmp_path_factory):
    pytest.importorskip("pythonfmu3")
    from pythonfmu3 import FmuBuilder

    root = tmp_path_factory.mktemp("fmi3")
    return Path(FmuBuilder.build_FMU(THIRDPARTY / "lag3.py", dest=root))


def _lag_model(T=0.5, Ts=TS, n=2):
    h = Ts / 10
    a = (1 - h / T) ** 10
    b = 1 - a  # unit DC gain: sum_j (1 - h/T)^j h / T
    return a * np.eye(n), b * np.eye(n), np.eye(n), np.zeros((n, n))


def test_fmi3_array_dimensions_from_a_structural_parameter(fmi3, capsys):
    from bipform.orchestrator.plants.thirdparty import inspect_fmu, inspect_main

    ins = inspect_fmu(fmi3)
    assert ins.variable("u").shape == (2,) and ins.variable("y0").shape == (2,)
    assert inspect_main([str(fmi3)]) == 0
    out = capsys.readouterr().out
    assert "Float64[2]" in out and "[-1]" not in out
    assert "real inputs (u): u[2]" in out


@pytest.mark.parametrize(
    "inputs, outputs", [(("u",), ("y",)), (("u[1]", "u[2]"), ("y[2]", "y[1]"))]
)
def test_fmi3_arrays_whole_or_by_element_are_identified(fmi3, inputs, outputs):
    from bipform.orchestrator.plants.thirdparty import identify_follower

    got = identify_follower(_follower(p=2, path=str(fmi3), inputs=inputs, outputs=outputs), TS)
    A, B, C, D = _lag_model()
    if outputs[0] == "y[2]":  # y reordered: swap the outputs of the reference
        C = C[::-1]
    y0 = np.array([0.5, -0.5]) if outputs[0] == "y" else np.array([-0.5, 0.5])
    np.testing.assert_allclose(got.y_op, y0, atol=1e-12)
    h = markov_parameters(got.A, got.B, got.C, got.D, 40)
    href = markov_parameters(A, B, C, D, 40)
    assert np.max(np.abs(h - href)) < 1e-9
    assert list(got.fit["fit_error_per_output"]) == (
        ["y[1]", "y[2]"] if outputs == ("y",) else ["y[2]", "y[1]"]
    )


def test_own_fmi3_plant_as_a_third_party_follower(tmp_path):
    from bipform.fmus.builder import build_plant_fmu
    from bipform.orchestrator.plants.thirdparty import identify_follower

    A = np.array([[0.9, 0.1], [0.0, 0.8]])
    B = np.array([[0.0], [0.5]])
    C = np.array([[1.0, 0.0], [0.0, 1.0]])
    path = build_plant_fmu(
        tmp_path / "own3.fmu", A, B, C, np.zeros((2, 1)), np.zeros(2), TS, fmi_version=3
    )
    got = identify_follower(_follower(p=2, path=str(path), inputs=("u",), outputs=("y",)), TS)
    h = markov_parameters(got.A, got.B, got.C, got.D, 40)
    assert np.max(np.abs(h - markov_parameters(A, B, C, np.zeros((2, 1)), 40))) < 1e-12
    assert got.n == 2 and got.y_op is None


def test_array_count_must_match_the_formation(fmi3):
    from bipform.orchestrator.plants.thirdparty import ThirdPartyFmuError, check_follower_fmu

    with pytest.raises(ThirdPartyFmuError, match=r"fmu.outputs maps 2 values \(y\[1\], y\[2\]\)"):
        check_follower_fmu(_follower(p=1, path=str(fmi3), inputs=("u",), outputs=("y",)), TS)
    with pytest.raises(ThirdPartyFmuError, match=r"has no variable 'u\[3\]'"):
        check_follower_fmu(_follower(p=2, path=str(fmi3), inputs=("u[3]",), outputs=("y",)), TS)


# ---------------------------------------------------------------------------- (5) Model Exchange


@pytest.fixture(scope="module")
def me_fmu(tmp_path_factory):
    pytest.importorskip("pythonfmu3")
    from pythonfmu3 import FmuBuilder

    root = tmp_path_factory.mktemp("me")
    return Path(FmuBuilder.build_FMU(THIRDPARTY / "osc_me.py", dest=root))


def _osc_zoh(k=1.5, c=0.9, m=1.0, Ts=TS):
    """The exact ZOH model of osc_me (the analytic solution with the input held over Ts)."""
    from scipy.linalg import expm

    M = np.zeros((3, 3))
    M[:2, :2] = [[0.0, 1.0], [-k / m, -c / m]]
    M[1, 2] = 1.0 / m
    E = expm(M * Ts)
    a, b = E[:2, :2], E[:2, 2:]
    return np.kron(a, np.eye(2)), np.kron(b, np.eye(2)), np.kron([[1.0, 0.0]], np.eye(2))


def test_model_exchange_fmu_integrated_matches_the_analytic_solution(me_fmu):
    from bipform.orchestrator.plants.me import ME_RTOL, MePlant

    A, B, C = _osc_zoh()
    p = MePlant(me_fmu, "me", inputs=["F1", "F2"], outputs=["p1", "p2"], Ts=TS)
    p.setup()
    try:
        assert p.integrator["relative_tolerance"] == ME_RTOL
        rng = np.random.default_rng(3)
        x = np.zeros(4)
        worst = 0.0
        for k in range(60):
            u = rng.uniform(-1, 1, size=2)
            y, _ = p.get()
            worst = max(worst, float(np.max(np.abs(y - C @ x))))
            p.set_inputs(u)
            p.do_step(k)
            x = A @ x + B @ u
        assert worst < 1e-7, worst  # CVode at rtol 1e-10 against the matrix exponential
        assert worst > 0.0  # an integrator, not the exact formula
    finally:
        p.terminate()


def test_model_exchange_follower_identified_and_solver_recorded(me_fmu):
    from bipform.orchestrator.plants.me import ME_RTOL
    from bipform.orchestrator.plants.thirdparty import identify_follower, inspect_fmu

    assert inspect_fmu(me_fmu).usable
    got = identify_follower(
        _follower(p=2, path=str(me_fmu), inputs=("F1", "F2"), outputs=("p1", "p2")), TS
    )
    A, B, C = _osc_zoh()
    assert got.n == 4 and got.fit["order_rule"] == "sigma_k > 0.001 * sigma_1"
    h = markov_parameters(got.A, got.B, got.C, got.D, 40)
    href = markov_parameters(A, B, C, np.zeros((2, 2)), 40)
    # the CVode integration (rtol 1e-10) against the matrix exponential, seen through 1e-3 pulses
    assert np.max(np.abs(h - href)) < 1e-3 * np.max(np.abs(href))
    assert got.fit["fit_error"] < 1e-3
    assert "CVode" in got.fit["integrator"]["solver"]
    assert got.fit["integrator"]["relative_tolerance"] == ME_RTOL


def test_scheduled_execution_only_is_reported_as_such(fmi3, tmp_path):
    import zipfile

    from bipform.orchestrator.plants.thirdparty import inspect_fmu

    out = tmp_path / "se.fmu"
    with zipfile.ZipFile(fmi3) as zin, zipfile.ZipFile(out, "w") as zout:
        for item in zin.infolist():
            data = zin.read(item.filename)
            if item.filename == "modelDescription.xml":
                xml = data.decode()
                start = xml.index("<CoSimulation")
                end = xml.index("/>", start) + 2
                xml = xml[:start] + '<ScheduledExecution modelIdentifier="lag3"/>' + xml[end:]
                data = xml.encode()
            zout.writestr(item, data)
    ins = inspect_fmu(out)
    assert ins.scheduled_execution and ins.binary_here
    text = ins.report()
    assert "Scheduled Execution" in text and "NO binary" not in text
    assert "no FMI interface" not in text
    assert any("Scheduled Execution only" in r for r in ins.reasons)


# ------------------------------------------------------------- (2) failing plants in whole runs

NAN_SPEC = """\
format = 1
name = "nan_run"
[run]
steps = 60
Ts = 0.1
law = "output"
[leader]
S = [[1.0]]
C = [[1.0]]
r0 = [0.5]
[graph]
links = [[0, 1, 1.0], [1, 2, -1.0]]
[[followers]]
name = "good"
delta = [0.2]
fmu = { path = "AXIS", inputs = ["force.f"], outputs = ["mass.s"], model = "identify" }
[[followers]]
name = "failing"
delta = [0.0]
fmu = { path = "AXIS", inputs = ["force.f"], outputs = ["mass.s"], parameters = { "fault.nan_step" = NAN }, model = "identify" }
"""


def _cli(*args: str, cwd: Path):
    import subprocess
    import sys

    return subprocess.run(
        [sys.executable, "-m", "bipform.orchestrator.cli", *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=600,
    )


@pytest.mark.fmu
@pytest.mark.parametrize("transport", ["local", "zenoh"])
def test_non_finite_plant_output_ends_the_run_naming_it(fmus, tmp_path, transport):
    """The FMU's output turns NaN at step 30: identification (200 steps) names it; with the
    model given (validated over 20 steps) the run ends at step 30 naming the participant, the
    FMU, the variable and the step, with the log complete up to step 29."""
    from bipform.orchestrator.log.mcaplog import read_log

    spec = tmp_path / "nan.toml"
    spec.write_text(NAN_SPEC.replace("AXIS", str(fmus["axis"])).replace("NAN", "30.0"))
    log = tmp_path / "nan.mcap"
    # identification sees the NaN too (it steps the same FMU): the error names it there
    r = _cli("run", str(spec), "--transport", transport, "-o", str(log), cwd=tmp_path)
    assert r.returncode != 0
    assert "follower failing: FMU axis.fmu: identification diverged" in r.stderr
    assert "'mass.s' = nan at step 30" in r.stderr

    # given model: the run itself meets the NaN
    A, B, C, D = _axis_euler()
    given = NAN_SPEC.replace("AXIS", str(fmus["axis"])).replace("NAN", "30.0")
    model = f"A = {A.tolist()}\nB = {B.tolist()}\nC = {C.tolist()}\nD = 0\nx0 = [0.0, 0.0]\n"
    parts = given.split("[[followers]]")
    given = parts[0] + "".join(
        "[[followers]]"
        + p.replace('model = "identify"', 'model = "given", y_op = [0.5], identify_steps = 20')
        + model
        for p in parts[1:]
    )
    spec.write_text(given)
    r = _cli("run", str(spec), "--transport", transport, "-o", str(log), cwd=tmp_path)
    assert r.returncode != 0, r.stdout
    assert (
        "failing: FMU axis.fmu: output 'mass.s' = nan at step 30 (t = 3 s, after doStep of "
        "step 29)" in r.stderr
    ), r.stderr
    assert "malformed" not in r.stderr and "timeout" not in r.stderr.lower()
    data = read_log(log)
    assert data.result["status"] == "error"
    assert data.channels["/agent/2/y"].series(30).shape == (30, 1)
    assert sorted(set(data.channels["/agent/2/y"].steps.tolist())) == list(range(30))


# ------------------------------------------------------------------ the shipped scenario (Shown)


@pytest.mark.fmu
@pytest.mark.zenoh
@pytest.mark.slow
def test_physical_formation_runs_over_zenoh_verifies_and_plots(tmp_path):
    """specs/physical_formation.toml: six third-party followers of six kinds design, run over
    Zenoh, verify PASS (the run summary agrees) and plot."""
    pytest.importorskip("pythonfmu")
    pytest.importorskip("pythonfmu3")
    import json
    import shutil

    spec_src = Path(__file__).resolve().parent.parent / "specs" / "physical_formation.toml"
    shutil.copy(spec_src, tmp_path / spec_src.name)
    spec_mod = importlib.util.spec_from_file_location(
        "bipform_tp_build", THIRDPARTY / "build_fmus.py"
    )
    builder = importlib.util.module_from_spec(spec_mod)
    spec_mod.loader.exec_module(builder)
    builder.build_all(tmp_path / "thirdparty", physical=True)

    log = tmp_path / "physical.mcap"
    r = _cli("run", spec_src.name, "-o", str(log), cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "status: ok" in r.stdout and "formation converged" in r.stdout
    for text in (
        "anchored: FMU anchor2d.fmu model identify, order 4",
        "twoaxis: system x=axis.fmu + y=axis.fmu model identify, order 4",
        "actuated: system act_x=actuator.fmu + act_y=actuator.fmu + msd=msd2d.fmu",
        "static: FMU gain.fmu model identify, order 0",
        "array: FMU lag3.fmu model identify, order 2",
        "me: FMU osc_me.fmu model identify, order 4",
    ):
        assert text in r.stderr, r.stderr

    v = _cli("verify", str(log), "--json", cwd=tmp_path)
    assert v.returncode == 0, v.stdout + v.stderr
    rep = json.loads(v.stdout)
    checks = {c["name"]: c for c in rep["checks"]}
    assert checks["consistency"]["passed"] and checks["replay"]["passed"]
    tp = checks["formation"]["extra"]["third_party"]
    assert sorted(tp) == ["1", "2", "3", "4", "5", "6"]
    assert max(tp.values()) < 0.1 and tp["1"] < 1e-6  # the exactly linear ones converge

    from bipform.orchestrator.log.mcaplog import read_log

    ident = read_log(log).metadata["bipform.identified"]
    assert json.loads(ident["anchored"])["y_op"] == pytest.approx([2.0, -1.0], abs=1e-9)
    assert "CVode" in json.loads(ident["me"])["fit"]["integrator"]["solver"]

    p = _cli("plot", str(log), "-o", str(tmp_path / "plots"), cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    assert len(list((tmp_path / "plots").glob("*.png"))) == 3


@pytest.mark.fmu
def test_given_model_with_mapped_states_is_checked_by_plant_model_and_replay(fmus, tmp_path):
    """Law (16) on two third-party FMUs whose model is given and whose states are mapped:
    verify checks their plant model and replays them (within --tol-thirdparty), and the
    exactly modelled (explicit Euler) plants agree to round-off."""
    import json

    A, B, C, D = _axis_euler()
    model = f"A = {A.tolist()}\nB = {B.tolist()}\nC = {C.tolist()}\nD = 0\nx0 = [0.0, 0.0]\n"
    text = NAN_SPEC.replace("AXIS", str(fmus["axis"])).replace('law = "output"', 'law = "state"')
    text = text.replace('"fault.nan_step" = NAN', '"spring.s_rel0" = 0.0')
    text = text.replace(
        'parameters = { "spring.s_rel0"',
        'states = ["mass.s", "mass.v"], parameters = { "spring.s_rel0"',
    )
    text = text.replace(
        'outputs = ["mass.s"], model = "identify" }',
        'outputs = ["mass.s"], states = ["mass.s", "mass.v"], parameters = { "spring.s_rel0" = 0.0 }, model = "identify" }',
    )
    text = text.replace('model = "identify"', 'model = "given"')
    parts = text.split("[[followers]]")
    text = parts[0] + "".join("[[followers]]" + p + model for p in parts[1:])
    spec = tmp_path / "given.toml"
    spec.write_text(text)
    log = tmp_path / "given.mcap"
    r = _cli("run", str(spec), "--transport", "local", "-o", str(log), cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    v = _cli("verify", str(log), "--json", cwd=tmp_path)
    assert v.returncode == 0, v.stdout
    checks = {c["name"]: c for c in json.loads(v.stdout)["checks"]}
    assert "against their given model" in checks["plant_model"]["detail"]
    assert checks["plant_model"]["passed"]
    tp = checks["replay"]["extra"]["third_party"]
    assert sorted(tp) == ["1", "2"] and max(tp.values()) < 1e-9


def test_third_party_follower_names_are_checked_like_the_others(tmp_path):
    from bipform.orchestrator.spec import SpecError, loads_scenario

    bad = NAN_SPEC.replace('name = "good"', 'name = "a/b"').replace("AXIS", "x.fmu")
    bad = bad.replace('"fault.nan_step" = NAN', '"substeps" = 1')
    with pytest.raises(SpecError, match=r"followers\[0\]\.name: expected a name of letters"):
        loads_scenario(bad, "bad.toml")
    dup = bad.replace('name = "a/b"', 'name = "failing"')
    with pytest.raises(SpecError, match="duplicate follower name 'failing'"):
        loads_scenario(dup, "dup.toml")
    loop = bad.replace('name = "a/b"', 'name = "ok"').replace(
        'fmu = { path = "x.fmu", inputs = ["force.f"], outputs = ["mass.s"], model = "identify" }',
        'fmu = { inputs = ["a.u"], outputs = ["b.y"], model = "identify", components = '
        '[{ name = "a", path = "a.fmu" }, { name = "b", path = "b.fmu" }], connections = '
        '[{ from = "a.y", to = "b.u" }, { from = "b.y", to = "a.w" }] }',
        1,
    )
    with pytest.raises(
        SpecError, match=r"followers\[0\]\.fmu: connections: the components form a loop a -> b -> a"
    ):
        loads_scenario(loop, "loop.toml")


@pytest.mark.zenoh
@pytest.mark.fmu
def test_non_finite_output_on_a_plant_host_is_named_alike(fmus, tmp_path):
    """The same plant-boundary check runs on a plant host (it steps an FmuPlant there)."""
    from bipform.agents.control.design import design
    from bipform.agents.control.laws import agent_configs
    from bipform.orchestrator.spec import load_scenario
    from bipform.orchestrator.transport import RunSetup
    from bipform.orchestrator.transports.zenoh import ZenohTransport
    from test_hosts import _launcher, _reap, _text  # the plant-host helpers of test_hosts

    from bipform.errors import ParticipantError

    sc = load_scenario(Path(__file__).resolve().parent.parent / "specs" / "paper_example.toml")
    procs: list = []
    tr = ZenohTransport(
        plants={"vehicle3": "lab-host"},
        on_command=_launcher(procs, tmp_path / "logs"),
        timeout=5,
        join_timeout=30,
    )
    rp = tr.plant_factory(
        fmus["axis"],
        "vehicle3",  # a participant of the run (the host serves this FMU in its place)
        inputs=["force.f"],
        outputs=["mass.s"],
        Ts=TS,
        start_values={"fault.nan_step": 3.0},
    )
    setup = RunSetup("remote-nan", agent_configs(sc, design(sc)), secret=bytes(range(32)))
    done = []
    try:
        tr.prepare(setup)
        rp.setup()
        with pytest.raises(ParticipantError) as info:
            for k in range(10):
                rp.get()
                rp.set_inputs(np.zeros(1))
                rp.do_step(k)
                done.append(k)
    finally:
        tr.close()
        _reap(procs)
    msg = str(info.value)
    assert "vehicle3: FMU axis.fmu: output 'mass.s' = nan at step 3" in msg, msg + _text(procs)
    assert "plant host lab-host" in msg
    # the host answers doStep(2) with y(3): that call raises, naming step 3
    assert info.value.participant == "vehicle3" and done == [0, 1]
