"""The FMU co-simulation (real FMUs through fmpy) against the numpy reference simulation."""

from __future__ import annotations

import os

import bipform.orchestrator.master as master
import numpy as np
import pytest
from bipform.agents.control.design import design
from bipform.agents.control.generate import generate_scenario
from bipform.agents.control.refsim import simulate
from bipform.orchestrator.master import CertificateError, build_plants, run
from bipform.orchestrator.plants.fmu import FmuPlant, PlantBatch
from bipform.orchestrator.transport import LocalTransport

from bipform.errors import BipformError, ParticipantError

pytestmark = pytest.mark.fmu


class Recorder:
    """An observer that keeps every step record."""

    def __init__(self):
        self.records = []
        self.result = None
        self.started = False

    def start(self, info):
        self.started = True
        self.info = info

    def step_complete(self, k, rec):
        assert k == len(self.records)
        self.records.append(rec)

    def finish(self, result):
        assert self.result is None, "finish called twice"
        self.result = result


def stacked(records, key):
    return np.array([np.concatenate(getattr(r, key)) for r in records])


def assert_matches_reference(sc, law, records, steps, rtol=1e-9):
    tr = simulate(sc, design(sc, law), steps)
    for key, ref in (
        ("x", tr.x),
        ("u", tr.u),
        ("y", tr.y.reshape(steps, -1)),
        ("e", tr.e.reshape(steps, -1)),
        ("eta", tr.eta.reshape(steps, -1)),
    ):
        got = stacked(records, key)
        scale = max(1.0, float(np.max(np.abs(ref))))
        err = float(np.max(np.abs(got - ref))) / scale
        assert err < rtol, f"{key}: relative error {err:.3g}"
    r = np.array([rec.r for rec in records])
    np.testing.assert_allclose(r, tr.r, rtol=1e-12, atol=1e-12)
    if law == "output":
        got = stacked(records, "xhat")
        assert (
            float(np.max(np.abs(got - tr.xhat))) / max(1.0, float(np.max(np.abs(tr.xhat)))) < rtol
        )


@pytest.mark.parametrize("law", ["state", "output"])
@pytest.mark.parametrize("fmi", [2, 3])
def test_paper_example_cosim_equals_reference(paper, law, fmi, tmp_path):
    rec = Recorder()
    res = run(
        paper,
        law=law,
        steps=120,
        observers=[rec],
        fmu_dir=tmp_path,
        fmi_version=fmi,
        transport=LocalTransport(),
    )
    assert res.status == "ok", res.error
    assert res.completed == 120 and len(rec.records) == 120
    assert_matches_reference(paper, law, rec.records, 120)
    assert res.converged and res.max_error_final < 1e-9


@pytest.mark.parametrize("law", ["state", "output"])
def test_generated_24_agents_with_cycles_and_feedthrough(law, tmp_path):
    sc = generate_scenario(24, seed=3, feedthrough=3, law=law)
    assert any(np.any(f.D != 0) for f in sc.followers)
    rec = Recorder()
    res = run(sc, steps=150, observers=[rec], fmu_dir=tmp_path, transport=LocalTransport())
    assert res.status == "ok", res.error
    assert_matches_reference(sc, law, rec.records, 150)
    # the master's e_i(k) (computed for all agents at once) is the per-agent formula's floats,
    # bit for bit, and every step's e is its own (kept records do not change)
    d = design(sc, law).graph.d
    for r in rec.records:
        yr = sc.leader.C @ r.r
        for i, f in enumerate(sc.followers):
            assert np.array_equal(r.e[i], r.y[i] - d[i] * yr - f.delta), (r.k, i)
    # the feedthrough agents' logged y(k) includes D u(k): y = C x + D u exactly
    for i, f in enumerate(sc.followers):
        if np.any(f.D != 0):
            for rec_k in rec.records[:5]:
                np.testing.assert_allclose(
                    rec_k.y[i], f.C @ rec_k.x[i] + f.D @ rec_k.u[i], rtol=1e-12, atol=1e-12
                )


class MisSteppingPlant(FmuPlant):
    """A real FMU asked to step at the wrong time at step ``bad`` (its own error path)."""

    bad = 40

    def do_step(self, k):
        if k == self.bad:
            self._k = k
            st = self._do(self._c, k * self.Ts + 0.5 * self.Ts, self.Ts, 1)
            if st > 1:
                self._fail("doStep", st, k)
        super().do_step(k)


def test_fmu_error_at_step_40_names_participant_and_step(paper, tmp_path):
    parts = build_plants(paper, tmp_path)
    p = parts.followers[2]
    bad = MisSteppingPlant(
        p.path,
        p.name,
        inputs=["u[1]", "u[2]"],
        outputs=["y[1]", "y[2]"],
        states=[f"x[{j}]" for j in range(1, 5)],
        Ts=p.Ts,
        has_feedthrough=False,
    )
    parts.followers[2] = bad
    rec = Recorder()
    res = run(paper, steps=100, observers=[rec], participants=parts, transport=LocalTransport())
    assert res.status == "error"
    assert res.completed == 40 and len(rec.records) == 40
    assert "vehicle3" in res.error and "step 40" in res.error and "doStep" in res.error
    assert "FMU log" in res.error  # the FMU's own message travels with the error
    assert rec.result is res


def test_failing_certificate_refuses_to_start_unless_forced(specs_dir, tmp_path):
    from bipform.orchestrator.spec import load_scenario

    sc = load_scenario(specs_dir / "paper_printed_gains_literal.toml")
    rec = Recorder()
    with pytest.raises(CertificateError, match=r"agent 2: rho\(A \+ B K1\) = 1.58"):
        run(sc, steps=10, observers=[rec], fmu_dir=tmp_path, transport=LocalTransport())
    assert not rec.started
    res = run(
        sc, steps=30, observers=[rec], fmu_dir=tmp_path, force=True, transport=LocalTransport()
    )
    assert res.status == "ok" and rec.info.forced
    assert not res.converged


def test_participant_error_type_is_raised_by_plant(paper, tmp_path):
    parts = build_plants(paper, tmp_path)
    p = parts.followers[0]
    p.setup()
    try:
        with pytest.raises(ParticipantError, match="vehicle1: doStep failed at step 3"):
            p.do_step(3)  # the FMU is at step 0: a call at the wrong time is an error
    finally:
        p.terminate()


def test_fmu_error_at_step_40_leaves_a_readable_log_of_steps_0_to_39(paper, tmp_path):
    from bipform.orchestrator.log.mcaplog import McapLogger, read_log
    from bipform.orchestrator.log.verify import verify_log

    parts = build_plants(paper, tmp_path)
    p = parts.followers[4]
    parts.followers[4] = MisSteppingPlant(
        p.path,
        p.name,
        inputs=["u[1]", "u[2]"],
        outputs=["y[1]", "y[2]"],
        states=[f"x[{j}]" for j in range(1, 5)],
        Ts=p.Ts,
        has_feedthrough=False,
    )
    path = tmp_path / "fail.mcap"
    res = run(
        paper,
        steps=100,
        observers=[McapLogger(path)],
        participants=parts,
        transport=LocalTransport(),
    )
    assert res.status == "error" and "vehicle5" in res.error and "step 40" in res.error
    log = read_log(path)
    assert not log.truncated and log.complete_steps() == 40
    for ch in log.channels.values():
        assert ch.steps.tolist() == list(range(40))
    assert "vehicle5" in log.result["error"] and "step 40" in log.result["error"]
    rep = verify_log(path)
    assert rep.complete_up_to == 39
    assert not rep["run_status"].passed


# -- the batched stepper (PlantBatch) against per-plant calls ---------------------------------


def both_ways(monkeypatch, go):
    """``go()`` (one run) with the batched stepper, then with per-plant calls."""
    natives = []

    class Spy(PlantBatch):
        def __init__(self, plants, **kwargs):
            super().__init__(plants, **kwargs)
            natives.append(self.native)

    monkeypatch.setattr(master, "PlantBatch", Spy)
    out = []
    for env in ("1", "0"):
        monkeypatch.setenv("BIPFORM_NATIVE_BATCH", env)
        out.append(go())
    assert natives == [True, False]
    return out


def bits(v):
    v = np.asarray(v)
    return v.dtype.str, v.shape, v.tobytes()


def assert_same_records(a, b):
    assert len(a) == len(b)
    for ra, rb in zip(a, b):
        assert ra.k == rb.k and bits(ra.r) == bits(rb.r)
        for key in ("x", "y", "u", "eta", "e", "xhat"):
            va, vb = getattr(ra, key), getattr(rb, key)
            assert (va is None) == (vb is None), key
            if va is not None:
                assert [bits(v) for v in va] == [bits(v) for v in vb], (ra.k, key)


@pytest.mark.parametrize("fmi", [2, 3])
@pytest.mark.parametrize("case", ["paper-state", "paper-output", "N24-state", "N24-output"])
def test_batched_run_equals_per_plant_run_bit_for_bit(paper, case, fmi, tmp_path, monkeypatch):
    name, law = case.split("-")
    if name == "paper":
        sc = paper
    else:
        sc = generate_scenario(24, seed=3, feedthrough=3, law=law)
        assert any(np.any(f.D != 0) for f in sc.followers)

    def go():
        rec = Recorder()
        res = run(
            sc,
            law=law,
            steps=100,
            observers=[rec],
            fmu_dir=tmp_path,
            fmi_version=fmi,
            transport=LocalTransport(),
        )
        assert res.status == "ok", res.error
        return res, rec

    (ra, a), (rb, b) = both_ways(monkeypatch, go)
    assert_same_records(a.records, b.records)
    assert ra.max_error_final == rb.max_error_final and ra.converged == rb.converged


class AtStep:
    """An observer that does ``action()`` once step ``k`` is complete (fault injection)."""

    def __init__(self, k, action):
        self.k, self.action = k, action

    def start(self, info):
        pass

    def step_complete(self, k, rec):
        if k == self.k:
            self.action()

    def finish(self, result):
        pass


@pytest.mark.parametrize("fmi", [2, 3])
def test_fmu_failing_doStep_in_the_batch_raises_the_per_plant_error(
    paper, fmi, tmp_path, monkeypatch
):
    from bipform.orchestrator.log.mcaplog import McapLogger, read_log

    def go():
        parts = build_plants(paper, tmp_path / "fmus", fmi_version=fmi)
        p = parts.followers[2]
        saved = []
        # rewound after step 39 to its state after step 9: doStep(40 Ts) is at the wrong time
        keep = AtStep(9, lambda: saved.append(p.save_state()))
        rewind = AtStep(39, lambda: p.restore_state(saved[0], 10))
        rec = Recorder()
        log = tmp_path / f"run-{len(list(tmp_path.glob('*.mcap')))}.mcap"
        res = run(
            paper,
            steps=100,
            observers=[keep, rewind, rec, McapLogger(log)],
            participants=parts,
            transport=LocalTransport(),
        )
        return res, rec, read_log(log)

    (ra, a, la), (rb, b, lb) = both_ways(monkeypatch, go)
    assert ra.status == rb.status == "error"
    assert ra.error == rb.error
    assert ra.error.startswith("vehicle3: doStep failed at step 40 (status ERROR); FMU log: ")
    assert ra.completed == rb.completed == 40
    assert_same_records(a.records, b.records)
    assert len(a.records) == 40
    for log in (la, lb):
        assert log.complete_steps() == 40 and "vehicle3" in log.result["error"]


def test_fmu_failing_set_inputs_in_the_batch_names_the_step(paper, tmp_path, monkeypatch):
    def go():
        parts = build_plants(paper, tmp_path)
        p = parts.followers[1]
        # a terminated FMU refuses new inputs: the set phase of step 40 fails
        rec = Recorder()
        res = run(
            paper,
            steps=100,
            observers=[AtStep(39, lambda: p._slave.terminate()), rec],
            participants=parts,
            transport=LocalTransport(),
        )
        return res, rec

    (ra, a), (rb, b) = both_ways(monkeypatch, go)
    assert ra.error == rb.error
    assert ra.error.startswith("vehicle2: set inputs failed at step 40 (status ERROR); FMU log: ")
    assert ra.completed == 40 and len(a.records) == 40
    assert_same_records(a.records, b.records)


_NEEDS_NATIVE_BATCH = pytest.mark.skipif(
    os.environ.get("BIPFORM_NATIVE_BATCH") == "0",
    reason="compares with the compiled batched stepper, turned off by BIPFORM_NATIVE_BATCH=0",
)


@_NEEDS_NATIVE_BATCH
def test_without_a_compiler_the_plants_are_stepped_one_by_one(paper, tmp_path, monkeypatch):
    import warnings

    native, fallback = Recorder(), Recorder()
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no warning while the stepper can be built
        res = run(paper, steps=80, observers=[native], fmu_dir=tmp_path, transport=LocalTransport())
    assert res.status == "ok", res.error
    parts = build_plants(paper, tmp_path)  # the FMUs are built while there is a compiler
    monkeypatch.setenv("CC", "/nonexistent/bin/cc")
    monkeypatch.setenv("BIPFORM_FMU_CACHE", str(tmp_path / "empty-cache"))
    with pytest.warns(RuntimeWarning, match="no batched stepper.*not found.*one by one"):
        res = run(
            paper, steps=80, observers=[fallback], participants=parts, transport=LocalTransport()
        )
    assert res.status == "ok", res.error
    assert_same_records(native.records, fallback.records)
    plants = [parts.leader, *parts.followers]
    with pytest.warns(RuntimeWarning, match="no batched stepper"):
        assert not PlantBatch(plants).native
    assert not PlantBatch(plants, native=False).native  # forced off: no compiler needed


class NumpyPlant:
    """A follower without an FMU (its matrices in numpy) that logs the calls it gets."""

    def __init__(self, f):
        self.name = f.name
        self.A, self.B, self.C, self.D = f.A, f.B, f.C, f.D
        self.x = np.array(f.x0, dtype=float)
        self.u = np.zeros(f.m)
        self.has_feedthrough = bool(np.any(f.D != 0))
        self.calls = []

    def setup(self):
        pass

    def set_inputs(self, u):
        self.calls.append("set_inputs")
        self.u = np.asarray(u, dtype=float)

    def get(self):
        self.calls.append("get")
        return self.C @ self.x + self.D @ self.u, self.x.copy()

    def get_outputs(self):
        self.calls.append("get_outputs")
        return self.C @ self.x + self.D @ self.u

    def do_step(self, k):
        self.calls.append(f"do_step {k}")
        self.x = self.A @ self.x + self.B @ self.u

    def terminate(self):
        pass


@pytest.mark.parametrize("law", ["state", "output"])
def test_mixed_batch_with_a_plant_without_fmu(law, tmp_path, monkeypatch):
    sc = generate_scenario(6, seed=3, feedthrough=2, law=law)
    odd = next(i for i, f in enumerate(sc.followers) if np.any(f.D != 0))
    assert 0 < odd < len(sc.followers) - 1  # the batch is: FMUs, this plant, FMUs
    numpy_plants = []

    def go():
        parts = build_plants(sc, tmp_path)
        numpy_plants.append(NumpyPlant(sc.followers[odd]))
        parts.followers[odd] = numpy_plants[-1]
        rec = Recorder()
        res = run(sc, steps=60, observers=[rec], participants=parts, transport=LocalTransport())
        assert res.status == "ok", res.error
        return rec

    a, b = both_ways(monkeypatch, go)
    assert_same_records(a.records, b.records)
    for p in numpy_plants:  # its own calls, once each per step, in the master's order
        assert p.calls == [
            c for k in range(60) for c in ["get", "set_inputs", "get_outputs", f"do_step {k}"]
        ]


@_NEEDS_NATIVE_BATCH
def test_a_failing_plant_stops_the_batch_in_plant_order(paper, tmp_path):
    class Failing(NumpyPlant):
        def do_step(self, k):
            if k == 3:
                raise ParticipantError(f"{self.name}: doStep failed at step {k}")
            super().do_step(k)

    parts = build_plants(paper, tmp_path)
    fol = parts.followers
    plants = [parts.leader, fol[0], Failing(paper.followers[1]), *fol[2:]]
    for p in plants:
        p.setup()
    try:
        batch = PlantBatch(plants)
        assert batch.native
        us = [np.zeros(0), *(np.zeros(f.m) for f in paper.followers)]
        for k in range(4):
            batch.get()
            batch.set_inputs(us)
            if k < 3:
                batch.do_step(k)
        with pytest.raises(ParticipantError, match="vehicle2: doStep failed at step 3"):
            batch.do_step(3)
        # the FMUs before it took step 3, those after it did not
        with pytest.raises(ParticipantError, match="vehicle1: doStep failed at step 3"):
            fol[0].do_step(3)
        fol[2].do_step(3)
    finally:
        for p in plants:
            p.terminate()


class _FailingTransport(LocalTransport):
    """LocalTransport whose exchange of step ``at`` raises after (or before) ``meanwhile``."""

    def __init__(self, at, *, after_meanwhile):
        super().__init__()
        self.at, self.after = at, after_meanwhile

    def exchange(self, k, r, meas, meanwhile=None):
        if k == self.at:
            if self.after and meanwhile is not None:
                meanwhile()
            raise BipformError(f"controllers lost at step {k}")
        return super().exchange(k, r, meas, meanwhile)


@pytest.mark.parametrize("after_meanwhile", [True, False])
def test_observers_get_every_complete_step_when_the_exchange_fails(
    paper, tmp_path, after_meanwhile
):
    """Step k-1 reaches the observers while step k is exchanged (master docstring): a failing
    exchange of step k, before or after that hand-over, still leaves steps 0..k-1, in order."""
    rec = Recorder()
    tr = _FailingTransport(25, after_meanwhile=after_meanwhile)
    res = run(paper, steps=60, observers=[rec], transport=tr, fmu_dir=tmp_path)
    assert res.status == "error" and res.error == "controllers lost at step 25"
    assert res.completed == 25
    assert [r.k for r in rec.records] == list(range(25))
    assert rec.result is res


def test_an_observer_failing_inside_the_exchange_ends_the_run_with_its_error(paper, tmp_path):
    rec = Recorder()

    class Broken:
        def start(self, info):
            pass

        def step_complete(self, k, r):
            if k == 7:
                raise BipformError(f"disk full at step {k}")

        def finish(self, result):
            pass

    res = run(
        paper, steps=30, observers=[rec, Broken()], fmu_dir=tmp_path, transport=LocalTransport()
    )
    assert res.status == "error" and "disk full at step 7" in res.error
    assert [r.k for r in rec.records] == list(range(8))  # the recorder came first
    assert rec.result is res
