"""Third-party FMUs as followers: identification (ERA), inspection, mapping errors, a mixed run.

The third-party FMUs are built here, at test time, by pythonfmu (a PyPI tool) from the model
sources in tests/thirdparty/ (``tests/thirdparty/build_fmus.py``): a planar mass-spring-damper
(continuous time, exact ZOH inside doStep), a planar damped spring with a cubic term (RK4),
and ``oddball`` (wrongly typed inputs, a constant and an input-independent output, a doStep
that can fail). The ERA tests at the top need no FMU.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
from bipform.agents.control.identify import (
    IdentificationError,
    estimate_initial_state,
    fit_error,
    identify_from_pulses,
    markov_parameters,
    simulate_lti,
)
from bipform.agents.control.model import FmuRef, Follower, frozen_array
from bipform.orchestrator.transport import LocalTransport
from scipy.linalg import expm

from bipform.errors import BipformError, ParticipantError

ROOT = Path(__file__).resolve().parent.parent
THIRDPARTY = Path(__file__).resolve().parent / "thirdparty"
SPEC = ROOT / "specs" / "thirdparty_formation.toml"
TS = 0.1
HAS_CC = bool(os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc"))


# --------------------------------------------------------------------------------------------
# ERA on exact Markov parameters (no FMU)
# --------------------------------------------------------------------------------------------


def _random_system(seed: int, n: int, m: int, p: int, feedthrough: bool):
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(n, n))
    A *= 0.9 / max(abs(np.linalg.eigvals(A)))
    B = rng.normal(size=(n, m))
    C = rng.normal(size=(p, n))
    D = rng.normal(size=(p, m)) if feedthrough else np.zeros((p, m))
    return A, B, C, D


@pytest.mark.parametrize(
    "seed, n, m, p, ft", [(0, 3, 1, 1, False), (1, 5, 2, 3, True), (2, 6, 3, 2, False)]
)
def test_era_recovers_order_and_markov_parameters(seed, n, m, p, ft):
    A, B, C, D = _random_system(seed, n, m, p, ft)
    h = markov_parameters(A, B, C, D, 120)
    Ai, Bi, Ci, Di, info = identify_from_pulses(h)
    assert info.order == n
    assert info.markov_error < 1e-10
    np.testing.assert_allclose(
        np.sort_complex(np.linalg.eigvals(Ai)), np.sort_complex(np.linalg.eigvals(A)), atol=1e-9
    )
    if not ft:
        assert np.all(Di == 0.0)  # exactly: no feedthrough
    hi = markov_parameters(Ai, Bi, Ci, Di, 300)  # beyond the data window too
    href = markov_parameters(A, B, C, D, 300)
    assert np.max(np.abs(hi - href)) / np.max(np.abs(href)) < 1e-9


def test_era_given_order_and_errors():
    A, B, C, D = _random_system(3, 4, 1, 1, False)
    h = markov_parameters(A, B, C, D, 60)
    *_, info = identify_from_pulses(h, order=2)
    assert info.order == 2 and info.order_rule == "given"
    assert info.markov_error > 1e-3  # an order-2 model cannot reproduce an order-4 plant
    with pytest.raises(IdentificationError, match="rank 4, so order 6 is not realizable"):
        identify_from_pulses(h, order=6)
    with pytest.raises(IdentificationError, match="do not depend on the inputs"):
        identify_from_pulses(np.zeros((50, 1, 1)))
    with pytest.raises(IdentificationError, match=r"expected an array \(K\+1, p, m\)"):
        identify_from_pulses(np.zeros((50, 2)))


def test_fit_error_and_initial_state():
    A, B, C, D = _random_system(4, 4, 2, 2, True)
    rng = np.random.default_rng(0)
    u = rng.normal(size=(150, 2))
    x0 = np.array([1.0, -0.5, 0.2, 0.0])
    y = simulate_lti(A, B, C, D, u, x0)
    assert fit_error(A, B, C, D, u, y, x0) < 1e-13
    assert fit_error(A, B, C, D, u, y) > 1e-3  # the free response is missing
    xe = estimate_initial_state(A, B, C, D, u, y)
    assert fit_error(A, B, C, D, u, y, xe) < 1e-12
    noisy = y + 0.01 * np.std(y, axis=0) * rng.normal(size=y.shape)
    assert 0.005 < fit_error(A, B, C, D, u, noisy, x0) < 0.02


# --------------------------------------------------------------------------------------------
# FMUs built by pythonfmu at test time
# --------------------------------------------------------------------------------------------


def _load_build_script():
    spec = importlib.util.spec_from_file_location(
        "bipform_tp_build_fmus", THIRDPARTY / "build_fmus.py"
    )
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def tp(tmp_path_factory):
    """Folder with the spec copy and its third-party FMUs (+ oddball and variants)."""
    pytest.importorskip("pythonfmu")
    builder = _load_build_script()
    root = tmp_path_factory.mktemp("thirdparty")
    fmus = builder.build_all(root / "thirdparty", extra=True)
    fresh = builder.build("msd2d", root / "nostate", state=False)
    shutil.copy(SPEC, root / SPEC.name)
    return {"root": root, "spec": root / SPEC.name, "nostate": fresh, **fmus}


def _follower(path, inputs=("Fx", "Fy"), outputs=("px", "py"), name="tp", **kw) -> Follower:
    z = frozen_array(np.zeros((0, 0)))
    return Follower(
        name=name,
        A=z,
        B=z,
        C=z,
        D=z,
        x0=frozen_array([]),
        delta=frozen_array(np.zeros(len(outputs))),
        fmu=FmuRef(path=str(path), inputs=tuple(inputs), outputs=tuple(outputs), **kw),
    )


def _msd_zoh(mass=1.0, stiffness=2.0, damping=0.8, Ts=TS):
    """The exact ZOH discretisation of the planar mass-spring-damper (x = [px, vx, py, vy])."""
    M = np.zeros((3, 3))
    M[:2, :2] = [[0.0, 1.0], [-stiffness / mass, -damping / mass]]
    M[1, 2] = 1.0 / mass
    E = expm(M * Ts)
    A1, B1, C1 = E[:2, :2], E[:2, 2:], np.array([[1.0, 0.0]])
    return np.kron(np.eye(2), A1), np.kron(np.eye(2), B1), np.kron(np.eye(2), C1), np.zeros((2, 2))


def _rezip(src: Path, dst: Path, *, drop: str | None = None, md=None) -> Path:
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w") as zout:
        for item in zin.infolist():
            if drop and item.filename.startswith(drop):
                continue
            data = zin.read(item.filename)
            if md is not None and item.filename == "modelDescription.xml":
                data = md(data.decode("utf-8")).encode("utf-8")
            zout.writestr(item, data)
    return dst


@pytest.mark.fmu
def test_identified_msd_matches_exact_zoh(tp):
    """The identified model's pulse response is the exact ZOH discretisation's (1e-6 rel.)."""
    from bipform.orchestrator.plants.thirdparty import identify_follower
    from scipy.signal import cont2discrete

    params = (("mass", 1.3), ("stiffness", 2.5), ("damping", 0.6))
    f = identify_follower(_follower(tp["msd2d"], parameters=params), TS)
    Ac = np.array([[0.0, 1.0], [-2.5 / 1.3, -0.6 / 1.3]])
    Bc = np.array([[0.0], [1.0 / 1.3]])
    A1, B1, C1, D1, _ = cont2discrete((Ac, Bc, np.array([[1.0, 0.0]]), np.zeros((1, 1))), TS, "zoh")
    A, B, C, D = (np.kron(np.eye(2), X) for X in (A1, B1, C1, D1))
    href = markov_parameters(A, B, C, D, 400)
    hid = markov_parameters(f.A, f.B, f.C, f.D, 400)
    rel = np.max(np.abs(hid - href)) / np.max(np.abs(href))
    assert rel < 1e-6, rel
    assert rel < 1e-12  # measured ~5e-15: ERA is exact on an exact ZOH plant
    assert f.n == 4 and f.fit["order"] == 4 and not f.needs_model
    assert np.all(f.D == 0) and np.all(f.x0 == 0)
    assert f.fit["fit_error"] < 1e-12
    assert f.fit["restart"].startswith("FMU state restore")
    assert f.fit["hankel_sv"][4] < 1e-12 * f.fit["hankel_sv"][0]
    json.dumps(f.fit)  # the report is plain JSON (for the log)


@pytest.mark.fmu
def test_identify_with_fresh_instances_when_state_unsupported(tp):
    from bipform.orchestrator.plants.thirdparty import identify_follower

    f = identify_follower(_follower(tp["nostate"]), TS)
    assert f.fit["restart"].startswith("a fresh instance per experiment")
    A, B, C, D = _msd_zoh()
    href = markov_parameters(A, B, C, D, 200)
    assert np.max(np.abs(markov_parameters(f.A, f.B, f.C, f.D, 200) - href)) < 1e-12 * np.max(
        abs(href)
    )


@pytest.mark.fmu
def test_identify_detects_unreliable_state_restore(tp):
    """oddball's 'hidden' lag lives outside pythonfmu's saved state: restore is not trusted."""
    from bipform.orchestrator.plants.thirdparty import identify_follower

    f = identify_follower(_follower(tp["oddball"], inputs=("F",), outputs=("hidden",)), TS)
    assert "restoring the saved FMU state did not reproduce the free run" in f.fit["restart"]
    np.testing.assert_allclose(f.A, [[0.9]], atol=1e-12)
    assert abs((f.C @ f.B)[0, 0] - 0.1) < 1e-12 and f.fit["fit_error"] < 1e-12


@pytest.mark.fmu
def test_identified_nonlinear_plant_and_fit_refusal(tp):
    from bipform.orchestrator.plants.thirdparty import identify_follower

    f = identify_follower(_follower(tp["duffing2d"]), TS)
    assert f.n == 4
    assert 1e-4 < f.fit["fit_error"] < 0.05  # the cubic term is visible, but mild (~1.4 %)
    assert f.fit["y_op"] == [0.0, 0.0]
    with pytest.raises(IdentificationError) as exc:
        identify_follower(_follower(tp["duffing2d"], max_fit_error=1e-3, name="cubic"), TS)
    msg = str(exc.value)
    assert "follower cubic: FMU duffing2d.fmu" in msg
    assert "fits the validation run with a normalised RMS error of 0.014" in msg  # measured
    assert "> fmu.max_fit_error = 0.001" in msg


@pytest.mark.fmu
def test_given_model_checked_against_fmu(tp):
    from bipform.orchestrator.plants.thirdparty import check_given_model

    A, B, C, D = _msd_zoh()
    ref = FmuRef(path=str(tp["msd2d"]), inputs=("Fx", "Fy"), outputs=("px", "py"), model="given")
    good = Follower(
        name="msd",
        A=frozen_array(A),
        B=frozen_array(B),
        C=frozen_array(C),
        D=frozen_array(D),
        x0=frozen_array(np.zeros(4)),
        delta=frozen_array([0.0, 0.0]),
        fmu=ref,
    )
    checked = check_given_model(good, TS)
    assert checked.fit["model"] == "given" and checked.fit["fit_error"] < 1e-12
    np.testing.assert_array_equal(checked.A, A)  # kept, not replaced
    wrong = dataclasses.replace(
        good, fmu=dataclasses.replace(ref, parameters=(("stiffness", 3.0),))
    )
    with pytest.raises(
        IdentificationError,
        match=r"follower msd: FMU msd2d\.fmu: the given model "
        r"does not match the FMU: normalised RMS error",
    ):
        check_given_model(wrong, TS)


# ----------------------------------------------------------------------------- error cases


@pytest.mark.fmu
def test_model_exchange_fmu_without_its_functions_is_refused(tp, tmp_path):
    """A Model Exchange FMU is integrated by fmpy's CVode; one whose binary lacks the ME
    functions (this CS binary relabelled ME) is refused with what is missing."""
    from bipform.orchestrator.plants.thirdparty import check_follower_fmu, inspect_main

    def to_me(xml: str) -> str:
        start = xml.index("<CoSimulation")
        end = xml.index("/>", start) + 2
        return xml[:start] + '<ModelExchange modelIdentifier="msd2d"/>' + xml[end:]

    me = _rezip(tp["msd2d"], tmp_path / "msd2d_me.fmu", md=to_me)
    with pytest.raises(
        BipformError,
        match=r"follower tp: FMU msd2d_me\.fmu cannot be used: the \S+ binary of "
        r"msd2d_me\.fmu does not load here: msd2d\.so exports no fmi2GetDerivatives",
    ):
        check_follower_fmu(_follower(me))
    assert inspect_main([str(me)]) == 1


@pytest.mark.fmu
def test_fmu_without_binary_for_this_platform_is_refused(tp, tmp_path):
    import fmpy
    from bipform.orchestrator.plants.thirdparty import check_follower_fmu, inspect_fmu

    nob = _rezip(tp["msd2d"], tmp_path / "msd2d_nobin.fmu", drop="binaries/")
    with pytest.raises(BipformError) as exc:
        check_follower_fmu(_follower(nob))
    assert (
        f"msd2d_nobin.fmu has no binary for this platform ({fmpy.platform}; binaries/ holds: "
        "no binaries at all)"
    ) in str(exc.value)
    ins = inspect_fmu(nob)
    assert not ins.usable and not ins.binary_here and ins.platforms == ()
    win = _rezip(tp["msd2d"], tmp_path / "msd2d_win.fmu", drop=f"binaries/{fmpy.platform}/")
    with pytest.raises(BipformError, match=r"binaries/ holds: win64"):
        check_follower_fmu(_follower(win))


@pytest.mark.fmu
def test_unmapped_and_wrongly_typed_variables_are_refused(tp):
    from bipform.orchestrator.plants.thirdparty import ThirdPartyFmuError, check_follower_fmu

    with pytest.raises(
        ThirdPartyFmuError,
        match=r"fmu\.inputs: msd2d\.fmu has no variable 'Fz' "
        r"\(its input variables: Fx, Fy\)",
    ):
        check_follower_fmu(_follower(tp["msd2d"], inputs=("Fx", "Fz")))
    with pytest.raises(ThirdPartyFmuError, match=r"fmu\.outputs: msd2d\.fmu has no variable 'qx'"):
        check_follower_fmu(_follower(tp["msd2d"], outputs=("px", "qx")))
    with pytest.raises(
        ThirdPartyFmuError,
        match=r"fmu\.inputs: variable 'px' of msd2d\.fmu has causality output, "
        r"expected input",
    ):
        check_follower_fmu(_follower(tp["msd2d"], inputs=("px",), outputs=("py",)))
    odd = tp["oddball"]
    with pytest.raises(ThirdPartyFmuError) as exc:
        check_follower_fmu(_follower(odd, inputs=("gear", "enable"), outputs=("y",)))
    msg = str(exc.value)
    assert "follower tp: FMU oddball.fmu cannot be used" in msg
    assert "variable 'gear' of oddball.fmu is Integer, expected Real" in msg
    assert "variable 'enable' of oddball.fmu is Boolean, expected Real" in msg
    with pytest.raises(ThirdPartyFmuError, match=r"'level' of oddball\.fmu is constant"):
        check_follower_fmu(_follower(odd, inputs=("F",), outputs=("level",)))
    with pytest.raises(
        ThirdPartyFmuError,
        match=r"fmu\.parameters: variable 'substeps' of duffing2d\.fmu is Integer",
    ):
        check_follower_fmu(_follower(tp["duffing2d"], parameters=(("substeps", 5.0),)))
    with pytest.raises(
        ThirdPartyFmuError,
        match=r"fmu\.parameters: duffing2d\.fmu has no "
        r"variable 'spring'",
    ):
        check_follower_fmu(_follower(tp["duffing2d"], parameters=(("spring", 5.0),)))


@pytest.mark.fmu
def test_output_independent_of_input_is_refused(tp):
    from bipform.orchestrator.plants.thirdparty import identify_follower

    with pytest.raises(IdentificationError) as exc:
        identify_follower(_follower(tp["oddball"], inputs=("F",), outputs=("y", "stuck")), TS)
    msg = str(exc.value)
    assert "follower tp: FMU oddball.fmu: output 'stuck' does not depend on the inputs ['F']" in msg
    assert "not controllable at Ts = 0.1 s" in msg
    f = identify_follower(_follower(tp["oddball"], inputs=("F",), outputs=("y",)), TS)
    np.testing.assert_allclose(f.A, [[0.8]], atol=1e-12)  # y(k+1) = 0.8 y + 0.2 F, order 1
    assert abs((f.C @ f.B)[0, 0] - 0.2) < 1e-12


@pytest.mark.fmu
def test_identify_refuses_state_mapping(tp):
    from bipform.orchestrator.plants.thirdparty import identify_follower

    with pytest.raises(IdentificationError, match="fmu.states cannot be used with model = "):
        identify_follower(_follower(tp["msd2d"], states=("px", "vx", "py", "vy")), TS)


ODD_SPEC = """\
format = 1
name = "oddball_run"
[run]
steps = 20
Ts = 0.1
law = "output"
[leader]
S = [[1.0]]
C = [[1.0]]
r0 = [1.0]
[graph]
links = [[0, 1, 1.0]]
[[followers]]
name = "odd"
A = [[0.8]]
B = [[0.2]]
C = [[1.0]]
D = 0
x0 = [0.0]
delta = [0.0]
fmu = { path = "thirdparty/oddball.fmu", inputs = ["F"], outputs = ["y"], model = "given"PARAMS }
"""


@pytest.mark.fmu
def test_dostep_failure_names_fmu_step_and_log(tp):
    from bipform.orchestrator.master import run
    from bipform.orchestrator.plants.thirdparty import identify_follower, resolve_scenario
    from bipform.orchestrator.spec import load_scenario

    spec = tp["root"] / "odd_ok.toml"
    spec.write_text(ODD_SPEC.replace("PARAMS", ""))
    ok = resolve_scenario(load_scenario(spec))
    assert ok.followers[0].fit["fit_error"] < 1e-12  # the given model is exact
    spec = tp["root"] / "odd_fail.toml"
    spec.write_text(ODD_SPEC.replace("PARAMS", ", parameters = { fail_at = 0.5 }"))
    sc = load_scenario(spec)
    # during identification
    with pytest.raises(ParticipantError) as exc:
        identify_follower(
            _follower(
                tp["oddball"],
                inputs=("F",),
                outputs=("y",),
                parameters=(("fail_at", 0.5),),
                name="odd",
            ),
            TS,
        )
    msg = str(exc.value)
    assert (
        "follower odd: FMU oddball.fmu: identification experiment 'free run at u_op' failed" in msg
    )
    assert "doStep failed at step 5" in msg and "integrator diverged at t = 0.50 s" in msg
    assert exc.value.step == 5 and exc.value.participant == "odd"
    # during the run (the given model is not re-checked here)
    res = run(sc, fmu_dir=tp["root"] / "fmus_odd", transport=LocalTransport())
    assert res.status == "error" and res.completed == 5
    assert "odd: doStep failed at step 5" in res.error
    assert "integrator diverged at t = 0.50 s" in res.error


# ----------------------------------------------------------------------------- inspect


@pytest.mark.fmu
def test_inspect_pythonfmu_fmu(tp, capsys):
    import fmpy
    from bipform.orchestrator.plants.thirdparty import inspect_fmu, inspect_main

    assert inspect_main([str(tp["msd2d"])]) == 0
    out = capsys.readouterr().out
    for text in (
        "FMI 2.0, generated by PythonFMU",
        "Co-Simulation (modelIdentifier msd2d)",
        "[CS: yes, ME: no]",
        f"this platform {fmpy.platform}: binary present, loads here",
        "only inside a Python host process",
        "canHandleVariableCommunicationStepSize: yes",
        "fixed internal step: not declared",
        "canGetAndSetFMUstate: yes",
        "follower     usable: yes",
        "real inputs (u): Fx, Fy",
        "real outputs (y): px, py, vx, vy",
    ):
        assert text in out, text
    rows = {line.split()[0]: line.split() for line in out.splitlines() if line.startswith("  ")}
    assert rows["Fx"][1:4] == ["input", "continuous", "Real"]
    assert rows["px"][1:4] == ["output", "continuous", "Real"]
    assert rows["stiffness"][1:5] == ["parameter", "fixed", "Real", "2"]
    assert inspect_main([str(tp["nostate"]), "--json"]) == 0
    js = json.loads(capsys.readouterr().out)
    assert js["can_get_set_state"] is False and js["usable"] is True and js["python_host"] is True
    ins = inspect_fmu(tp["oddball"])
    assert {v.name: v.type for v in ins.by_causality("input")} == {
        "F": "Real",
        "gear": "Integer",
        "enable": "Boolean",
    }
    assert inspect_main([str(tp["root"] / "missing.fmu")]) == 1
    assert "error: FMU file not found" in capsys.readouterr().err


@pytest.mark.fmu
@pytest.mark.skipif(not HAS_CC, reason="needs a C compiler")
def test_inspect_own_plant_fmu(tmp_path, capsys):
    from bipform.fmus.builder import build_plant_fmu
    from bipform.orchestrator.plants.thirdparty import check_follower_fmu, inspect_main

    A = np.array([[0.9, 0.1], [0.0, 0.8]])
    path = build_plant_fmu(
        tmp_path / "own.fmu",
        A,
        np.array([[0.0], [0.1]]),
        np.array([[1.0, 0.0]]),
        None,
        [0.0, 0.0],
        TS,
        model_name="own",
        cache_dir=tmp_path / "cache",
    )
    assert inspect_main([str(path)]) == 0
    out = capsys.readouterr().out
    for text in (
        "FMI 2.0, generated by bipform",
        "Co-Simulation (modelIdentifier own)",
        "(+ C sources)",
        "binary present, loads here",
        "canHandleVariableCommunicationStepSize: yes",
        "default experiment step: 0.1 s",
        "canGetAndSetFMUstate: yes",
        "usable: yes",
        "real inputs (u): u[1]",
    ):
        assert text in out, text
    assert "Python host" not in out
    rows = {line.split()[0]: line.split() for line in out.splitlines() if line.startswith("  ")}
    assert rows["u[1]"][1:4] == ["input", "discrete", "Real"]
    assert rows["A[1,2]"][1:5] == ["parameter", "fixed", "Real", "0.1"]
    # bipform's own plant as a "third-party" follower: identified exactly
    from bipform.orchestrator.plants.thirdparty import identify_follower

    f = _follower(path, inputs=("u[1]",), outputs=("y[1]",))
    check_follower_fmu(f, TS)
    g = identify_follower(f, TS)
    href = markov_parameters(A, [[0.0], [0.1]], [[1.0, 0.0]], [[0.0]], 100)
    assert g.n == 2
    assert np.max(np.abs(markov_parameters(g.A, g.B, g.C, g.D, 100) - href)) < 1e-12


# ----------------------------------------------------------------------------- the mixed run


class _Errors:
    def start(self, info):
        self.e = []

    def step_complete(self, k, rec):
        self.e.append([float(np.max(np.abs(e))) for e in rec.e])

    def finish(self, result):
        self.result = result


@pytest.mark.fmu
@pytest.mark.skipif(not HAS_CC, reason="needs a C compiler")
def test_mixed_formation_with_third_party_plants(tp):
    """specs/thirdparty_formation.toml: 2 pythonfmu plants (identified) + 4 own LTI plants."""
    from bipform.agents.control.design import DesignError, design
    from bipform.orchestrator.master import run
    from bipform.orchestrator.plants.thirdparty import (
        resolve_scenario,
    )
    from bipform.orchestrator.spec import load_scenario

    sc = load_scenario(tp["spec"])
    with pytest.raises(DesignError, match="not identified yet"):
        design(sc, "output")
    rs = resolve_scenario(sc)
    names = [f.name for f in rs.followers]
    assert sorted({f.n for f in rs.followers}) == [2, 4, 6]
    fits = {f.name: f.fit for f in rs.followers if f.fit}
    assert set(fits) == {"msd", "cubic"}
    assert fits["msd"]["fit_error"] < 1e-12 and fits["cubic"]["fit_error"] < 0.05
    assert rs.text == sc.text and rs.source == sc.source
    dsg = design(rs, "output")
    assert dsg.ok

    from bipform.orchestrator.log.mcaplog import McapLogger, read_log
    from bipform.orchestrator.log.verify import verify_log

    obs = [_Errors()]
    log = tp["root"] / "thirdparty_formation.mcap"
    obs.append(McapLogger(log))
    res = run(
        rs,
        law="output",
        observers=obs,
        fmu_dir=tp["root"] / "fmus",
        design=dsg,
        transport=LocalTransport(),
    )
    assert res.status == "ok", res.error
    E = np.array(obs[0].e)
    assert E.shape == (rs.run.steps, 6)
    lin = [i for i, nm in enumerate(names) if nm != "cubic"]
    cubic = names.index("cubic")
    # tolerances: the linear (and the exactly identified) plants converge; the cubic plant keeps
    # a bounded residual (measured max ~0.08 over the last 100 steps, 10 % of the radius 0.8)
    assert np.max(E[-1, lin]) < 1e-6, E[-1]
    assert np.max(E[-100:, cubic]) < 0.1, np.max(E[-100:, cubic])
    assert E[-1, names.index("msd")] < 1e-9

    # the identified models travel in the log, so verify needs nothing but the log
    assert set(read_log(log).metadata["bipform.identified"]) == {"msd", "cubic"}
    rep = verify_log(log)  # own plants: tol 1e-6; third-party agents: --tol-thirdparty 0.1
    assert rep.ok, rep.table()
    assert "third-party agents [1, 2]" in rep["formation"].detail
    # a tighter third-party tolerance than the cubic plant's residual must fail
    assert not verify_log(log, tol_thirdparty=1e-4)["formation"].passed


GUARDED_SCRIPT = """\
import sys
import numpy as np
from bipform.orchestrator.plants.fmu import FmuPlant
from bipform.orchestrator.plants.thirdparty import pythonfmu_exit_guard
pythonfmu_exit_guard()
path = sys.argv[1]
p = FmuPlant(path, "a", inputs=["Fx", "Fy"], outputs=["px", "py"], Ts=0.1,
             start_values={"stiffness": 3.0})
p.setup()
st = p._slave.getFMUstate()
for _ in range(2):
    p._slave.setFMUstate(st)
    for k in range(200):
        p.set_inputs(np.array([1.0, 0.5] if k == 0 else [0.0, 0.0]))
        p.get_outputs()
        p.do_step(k)
p._slave.freeFMUstate(st)
p.terminate()
q = FmuPlant(path, "b", inputs=["Fx", "Fy"], outputs=["px", "py"], Ts=0.1)
q.setup(); q.do_step(0); q.terminate()
print("done", flush=True)
"""


@pytest.mark.fmu
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the guard is Linux-only")
def test_pythonfmu_exit_guard(tp):
    """A process that stepped pythonfmu FMUs exits cleanly (pythonfmu 0.7 double-frees at exit).

    Without the guard, this very script aborted with "corrupted double-linked list" (SIGABRT)
    at exit in 30 of 30 runs here (valgrind: finalizePythonInterpreter reads a block freed by
    the static destructors); how often depends on the heap layout, so only the guarded
    process is asserted.
    """
    from bipform.orchestrator.plants import thirdparty

    out = subprocess.run(
        [sys.executable, "-c", GUARDED_SCRIPT, str(tp["msd2d"])],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 0, (out.returncode, out.stderr[-2000:])
    assert out.stdout.strip() == "done"
    assert thirdparty._GUARD["installed"]  # set by inspecting a pythonfmu FMU in this process
    thirdparty._release_pythonfmu_libraries()  # harmless while the process goes on
    f = thirdparty.identify_follower(_follower(tp["msd2d"]), TS)
    assert f.fit["fit_error"] < 1e-12
