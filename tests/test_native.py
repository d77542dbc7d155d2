"""The compiled parts check what they are given: the MCAP payload filler's sizes, FmuPlant's
value counts, PlantBatch's FMU handles. ``make asan`` runs these (and the wire and log
differential tests) against sanitizer builds of the C parts."""

from __future__ import annotations

import numpy as np
import pytest
from bipform.fmus.builder import build_plant_fmu
from bipform.orchestrator.log import mcaplog
from bipform.orchestrator.plants.fmu import FmuPlant, PlantBatch, fmu_variables
from hypothesis import given, settings
from hypothesis import strategies as st

from bipform.errors import ParticipantError

_i32 = np.int32


def _fill():
    if mcaplog._FILL is None:
        pytest.skip("orchestrator/log/_logfast.c is not built here (or BIPFORM_NATIVE_LOG=0)")
    return mcaplog._FILL


def test_fill_refuses_a_negative_size():
    fill = _fill()
    pieces = (b"[", b",", b"]")
    slots = np.array([0, 1], _i32).tobytes()
    # sizes [2, -2]: the value buffer would be sized for 0 values and get 2 copied into it
    sizes = np.array([2, -2], _i32).tobytes()
    with pytest.raises(ValueError, match="negative"):
        fill(pieces, slots, sizes, b"", [np.zeros(2), np.zeros(0)], [])
    with pytest.raises(ValueError, match="int32"):
        fill(pieces, slots[:-1], np.array([2], _i32).tobytes(), b"", [np.zeros(2)], [])


@settings(max_examples=200, deadline=None)
@given(
    sizes=st.lists(st.integers(-3, 4), min_size=1, max_size=4),
    lens=st.lists(st.integers(0, 4), min_size=1, max_size=4),
    n_slots=st.integers(0, 6),
    slot_values=st.lists(st.integers(-2, 12), min_size=6, max_size=6),
)
def test_fill_never_reads_or_writes_past_its_buffers(sizes, lens, n_slots, slot_values):
    """Random sizes, vector lengths and slots: a consistent call gives payloads, any other a
    ValueError or None (the Python path then writes them); never a crash (under ASan: never
    an out-of-bounds access)."""
    fill = _fill()
    vectors = [np.arange(float(n)) for n in lens[: len(sizes)]]
    vectors += [np.zeros(0)] * (len(sizes) - len(vectors))
    slots = np.array(slot_values[:n_slots], _i32).tobytes()
    pieces = tuple(b"p%d\x00" % i for i in range(n_slots + 1))
    try:
        out = fill(pieces, slots, np.array(sizes, _i32).tobytes(), b"H", vectors, [1.5])
    except ValueError:
        return
    if out is not None:
        assert all(isinstance(b, bytes) for b in out)


@pytest.fixture(scope="module")
def plant_fmu(tmp_path_factory):
    A = np.array([[0.9, 0.1], [0.0, 0.8]])
    return build_plant_fmu(
        tmp_path_factory.mktemp("native") / "p.fmu",
        A,
        np.eye(2)[:, :1],
        np.eye(2)[:1],
        np.zeros((1, 1)),
        np.zeros(2),
        0.1,
        model_name="p",
    )


def _plant(path, **kw):
    import fmpy

    md = fmpy.read_model_description(str(path), validate=False)
    return FmuPlant(
        path,
        "p",
        inputs=fmu_variables(md, "u", 1),
        outputs=fmu_variables(md, "y", 1),
        states=fmu_variables(md, "x", 2),
        Ts=0.1,
        **kw,
    )


def test_fmu_plant_sizes_must_match_the_variables(plant_fmu):
    assert _plant(plant_fmu, sizes=(1, 1, 2)).nx == 2
    for bad in [(1, 1, 3), (2, 1, 2), (1, 0, 2), (1, 1, -2)]:
        with pytest.raises(ParticipantError, match="sizes"):
            _plant(plant_fmu, sizes=bad)


def test_plant_batch_refuses_freed_fmu_handles(plant_fmu):
    a, b = _plant(plant_fmu), _plant(plant_fmu)
    a.setup()
    b.setup()
    batch = PlantBatch([a, b])
    try:
        if not batch.native:
            pytest.skip("the batched stepper is not built here")
        batch.get()
        batch.do_step(0)
        b.terminate()  # its instance is freed: the batch must not call it
        with pytest.raises(ParticipantError, match="freed"):
            batch.do_step(1)
        b.setup()  # a new instance: the batch's handles are still the old one's
        with pytest.raises(ParticipantError, match="freed"):
            batch.get()
    finally:
        a.terminate()
        b.terminate()
