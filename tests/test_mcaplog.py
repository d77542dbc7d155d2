"""The MCAP recorder and reader: layout, exact floats, crash safety, truncated files; the
MCAP writer against the ``mcap`` package (same bytes, indexes and CRCs its readers accept)."""

from __future__ import annotations

import io
import json
import math
import os
import signal
import struct
import subprocess
import sys
import textwrap
import time
import zlib

import jsonschema
import numpy as np
import pytest
from bipform.agents.control.design import design
from bipform.agents.control.refsim import simulate
from bipform.orchestrator.log.mcaplog import (
    LogError,
    McapLogger,
    decode_values,
    encode_values,
    expected_topics,
    read_log,
)
from bipform.orchestrator.log.mcapwrite import McapWriter
from bipform.orchestrator.log.testing import (
    records_from_trajectory,
    refsim_run_info,
    truncate_log,
    write_refsim_log,
)
from bipform.orchestrator.observers import FmuInfo, RunResult, StepRecord
from mcap.reader import NonSeekingReader, SeekingReader, make_reader
from mcap.records import Chunk, DataEnd, Footer, Message, MessageIndex, SummaryOffset
from mcap.stream_reader import StreamReader, get_chunk_data_stream
from mcap.writer import CompressionType, IndexType, Writer

STEPS = 60


@pytest.fixture(scope="module")
def state_log(tmp_path_factory, paper):
    path = tmp_path_factory.mktemp("logs") / "state.mcap"
    return write_refsim_log(path, paper, steps=STEPS)


@pytest.fixture(scope="module")
def output_log(tmp_path_factory, paper_output):
    path = tmp_path_factory.mktemp("logs") / "output.mcap"
    # the signal channels alone (the Foxglove view channels: test_foxglove.py)
    return write_refsim_log(path, paper_output, steps=STEPS, views=False)


def test_every_step_of_every_channel_is_read_back(state_log, output_log):
    for path, law, n_topics in ((state_log, "state", 33), (output_log, "output", 39)):
        log = read_log(path)
        assert not log.truncated and log.problems == []
        assert log.law == law and log.N == 6
        topics = expected_topics(6, law)
        assert len(topics) == n_topics
        assert sorted(log.channels) == sorted(topics)
        for t in topics:
            assert log.channels[t].steps.tolist() == list(range(STEPS)), t
        assert log.complete_steps() == STEPS
        assert log.message_count == STEPS * n_topics
        assert ("/agent/1/xhat" in log.channels) == (law == "output")


def test_time_and_sequence_follow_the_step(state_log):
    log = read_log(state_log)
    Ts_ns = log.Ts_ns
    assert Ts_ns == 100_000_000
    for ch in log.channels.values():
        k = np.arange(STEPS)
        assert np.array_equal(ch.sequences, k)
        assert np.array_equal(ch.log_times, k * Ts_ns)
        assert np.array_equal(ch.publish_times, ch.log_times)
    assert log.log_time_order_ok


def test_floats_round_trip_bit_for_bit(output_log, paper_output):
    log = read_log(output_log)
    tr = simulate(paper_output, design(paper_output), STEPS)
    for i in range(1, 7):
        assert np.array_equal(log.agent(i, "x"), tr.agent_x(i))
        assert np.array_equal(log.agent(i, "u"), tr.agent_u(i))
        assert np.array_equal(log.agent(i, "xhat"), tr.agent_xhat(i))
        assert np.array_equal(log.agent(i, "y"), tr.y[:, i - 1])
        assert np.array_equal(log.agent(i, "eta"), tr.eta[:, i - 1])
        assert np.array_equal(log.agent(i, "e"), tr.e[:, i - 1])
    assert np.array_equal(log.leader("r"), tr.r)
    assert np.array_equal(log.leader("y_r"), tr.r @ paper_output.leader.C.T)
    assert np.array_equal(log.series("/formation/max_error")[:, 0], tr.max_error())


def test_special_floats_are_encoded_and_restored():
    vals = np.array([0.1, -0.0, 5e-324, 1.7976931348623157e308, np.nan, np.inf, -np.inf, 1 / 3])
    enc, bad = encode_values(vals)
    text = json.dumps({"value": enc, "nonfinite": bad}, allow_nan=False)  # valid JSON
    obj = json.loads(text)
    assert obj["value"][4:7] == [None, None, None]
    assert bad == {"4": "nan", "5": "inf", "6": "-inf"}
    back = decode_values(obj["value"], obj["nonfinite"])
    assert np.array_equal(back, vals, equal_nan=True)
    assert math.copysign(1.0, back[1]) == -1.0


def test_nonfinite_values_in_a_log(tmp_path, paper):
    d = design(paper)
    tr = simulate(paper, d, 3)
    recs = records_from_trajectory(paper, d, tr)
    bad = recs[2]
    x = [v.copy() for v in bad.x]
    x[0][:] = [np.nan, np.inf, -np.inf, 1e-300]
    e = [v.copy() for v in bad.e]
    e[1][0] = np.nan
    recs[2] = StepRecord(bad.k, bad.r, x, bad.y, bad.u, bad.eta, bad.xhat, e)
    path = tmp_path / "nan.mcap"
    with McapLogger(path) as lg:
        lg.start(refsim_run_info(paper, d, steps=3))
        for r in recs:
            lg.step_complete(r.k, r)
        lg.finish(RunResult("ok", 3))
    log = read_log(path)
    assert np.array_equal(log.agent(1, "x")[2], x[0], equal_nan=True)
    assert math.isnan(log.series("/formation/max_error")[2, 0])
    assert math.isnan(log.agent(2, "e")[2, 0])
    # every message is strict JSON and valid against its channel's JSON schema
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        for schema, channel, message in reader.iter_messages():
            assert schema.encoding == "jsonschema" and channel.message_encoding == "json"
            obj = json.loads(message.data)
            jsonschema.validate(obj, json.loads(schema.data))
            # strict, compact JSON: the writer's fast path writes exactly what json.dumps does
            assert message.data == json.dumps(obj, separators=(",", ":"), allow_nan=False).encode()


def test_metadata_and_attachments(state_log, paper):
    log = read_log(state_log)
    for name in (
        "bipform.run",
        "bipform.scenario",
        "bipform.design",
        "bipform.versions",
        "bipform.result",
    ):
        assert name in log.metadata
        assert all(isinstance(v, str) for v in log.metadata[name].values())
    run = log.run
    assert run["law"] == "state" and run["steps"] == STEPS and run["Ts"] == 0.1
    assert run["log_format"] == "1" and run["forced"] is False and run["transport"] == "refsim"
    assert log.design == json.loads(json.dumps(design(paper).to_json()))
    assert log.spec_name == "paper_example.toml"
    assert log.attachments["paper_example.toml"].media_type == "application/toml"
    assert log.spec_text == paper.text
    sc = log.scenario()
    assert sc.name == paper.name and np.array_equal(sc.followers[3].A, paper.followers[3].A)
    assert log.versions["numpy"] == np.__version__
    from bipform.agents.peer import wire
    from bipform.orchestrator.log import mcaplog

    native = [n for n, on in (("wire", wire.NATIVE), ("log", mcaplog._FILL is not None)) if on]
    assert log.versions["bipform_native"] == (",".join(native) or "none")
    assert log.channels["/agent/2/x"].schema_name == "bipform.State"
    assert log.channels["/agent/2/x"].schema_encoding == "jsonschema"
    assert log.channels["/agent/2/x"].metadata == {
        "signal": "x",
        "agent": "2",
        "name": "vehicle2",
        "d": "1.0",
        "size": "4",
    }
    res = log.result
    assert res["status"] == "ok" and res["completed"] == STEPS and res["error"] is None
    assert res["stats"]["transport"] == "refsim"


def test_fmu_model_descriptions_and_hashes_are_attached(tmp_path, paper):
    fmu = tmp_path / "vehicle1.fmu"
    fmu.write_bytes(b"not really a zip")
    info = FmuInfo("vehicle1", str(fmu), "ab" * 32, "<fmiModelDescription/>")
    path = write_refsim_log(tmp_path / "f.mcap", paper, steps=2, fmus=[info])
    log = read_log(path)
    att = log.attachments["fmu/vehicle1/modelDescription.xml"]
    assert att.text == "<fmiModelDescription/>" and att.media_type == "application/xml"
    assert log.fmus["vehicle1"]["sha256"] == "ab" * 32
    assert log.fmus["vehicle1"]["file"] == "vehicle1.fmu"
    assert log.fmus["vehicle1"]["model_description_sha256"] == att.sha256


def test_complete_file_reads_with_the_indexed_mcap_reader(output_log):
    with open(output_log, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        assert summary is not None
        assert summary.statistics.message_count == STEPS * 39
        assert len(summary.chunk_indexes) >= 2  # chunked: about 30 steps per chunk
        assert all(ci.compression == "zstd" for ci in summary.chunk_indexes)
        topics = {c.topic for c in summary.channels.values()}
        assert "/agent/6/xhat" in topics
        n = sum(1 for _ in reader.iter_messages(topics=["/agent/3/u"]))
        assert n == STEPS


@pytest.mark.parametrize("compression", ["lz4", "none"])
def test_other_compressions(tmp_path, paper, compression):
    path = write_refsim_log(tmp_path / "c.mcap", paper, steps=5, compression=compression)
    assert read_log(path).complete_steps() == 5


def test_bad_options_are_refused(tmp_path):
    with pytest.raises(LogError, match="compression"):
        McapLogger(tmp_path / "x.mcap", compression="gzip")


def test_run_failing_at_step_40_leaves_a_readable_log(tmp_path, paper):
    path = write_refsim_log(tmp_path / "fail.mcap", paper, steps=80, fail_at=40)
    log = read_log(path)
    assert not log.truncated
    assert log.complete_steps() == 40 and log.steps_seen == 40
    for ch in log.channels.values():
        assert ch.steps.tolist() == list(range(40))
    res = log.result
    assert res["status"] == "error" and res["completed"] == 40
    assert "step 40" in res["error"]
    assert log.run["steps"] == 80


def test_context_manager_finishes_on_an_exception(tmp_path, paper):
    d = design(paper)
    recs = records_from_trajectory(paper, d, simulate(paper, d, 10))
    path = tmp_path / "ctx.mcap"
    with pytest.raises(RuntimeError):
        with McapLogger(path) as lg:
            lg.start(refsim_run_info(paper, d, steps=10))
            for r in recs[:7]:
                lg.step_complete(r.k, r)
            raise RuntimeError("plant exploded")
    assert lg.finished
    log = read_log(path)
    assert not log.truncated and log.complete_steps() == 7
    assert log.result["status"] == "error"
    assert "plant exploded" in log.result["error"]


def test_steps_must_come_in_order(tmp_path, paper):
    d = design(paper)
    recs = records_from_trajectory(paper, d, simulate(paper, d, 3))
    with McapLogger(tmp_path / "o.mcap") as lg:
        lg.start(refsim_run_info(paper, d, steps=3))
        lg.step_complete(0, recs[0])
        with pytest.raises(LogError, match="expected 1"):
            lg.step_complete(2, recs[2])
        lg.finish(RunResult("ok", 1))
        lg.finish(RunResult("ok", 1))  # idempotent


def test_truncated_files_are_read_up_to_the_last_complete_chunk(tmp_path, state_log):
    data = state_log.read_bytes()
    seen = []
    for cut in sorted({0, 3, 8, 20, 200, *range(300, len(data), len(data) // 23), len(data) - 1}):
        p = truncate_log(state_log, tmp_path / f"cut{cut}.mcap", keep=cut)
        log = read_log(p)  # must not raise
        assert log.truncated, cut
        assert log.problems
        k = log.complete_steps()
        assert 0 <= k <= STEPS
        for t, ch in log.channels.items():  # whole steps only, in order
            assert ch.steps.tolist() == list(range(ch.steps.size)), (cut, t)
        seen.append(k)
    assert seen == sorted(seen)  # more bytes, never fewer steps
    assert any(0 < k < STEPS for k in seen)  # some cuts keep part of the run
    assert seen[-1] == STEPS  # cut inside the summary: every step is there


def test_not_an_mcap_file(tmp_path):
    p = tmp_path / "x.mcap"
    p.write_text("hello, world")
    with pytest.raises(LogError, match="not an MCAP"):
        read_log(p)
    with pytest.raises(LogError, match="cannot read"):
        read_log(tmp_path / "missing.mcap")


_CHILD = textwrap.dedent(
    """
    import sys, time
    from bipform.agents.control.design import design
    from bipform.agents.control.refsim import simulate
    from bipform.orchestrator.log.mcaplog import McapLogger
    from bipform.orchestrator.spec import load_scenario
    from bipform.orchestrator.log.testing import records_from_trajectory, refsim_run_info

    sc = load_scenario(sys.argv[1])
    d = design(sc)
    recs = records_from_trajectory(sc, d, simulate(sc, d, 100))
    lg = McapLogger(sys.argv[2], chunk_size=16 * 1024)
    lg.start(refsim_run_info(sc, d, steps=100))
    for r in recs[:70]:
        lg.step_complete(r.k, r)
    print("logged", lg.steps_logged, flush=True)
    sys.stdin.read()  # wait here, mid-run, until killed
    """
)


@pytest.mark.skipif(not hasattr(signal, "SIGKILL"), reason="needs SIGKILL")
def test_sigkilled_writer_leaves_a_readable_partial_log(tmp_path, specs_dir):
    path = tmp_path / "killed.mcap"
    proc = subprocess.Popen(
        [sys.executable, "-c", _CHILD, str(specs_dir / "paper_example.toml"), str(path)],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        line = proc.stdout.readline()
        assert line.strip() == "logged 70", line
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.stdin.close()
        proc.stdout.close()
    assert proc.returncode == -signal.SIGKILL
    log = read_log(path)
    assert log.truncated and log.result is None
    k = log.complete_steps()
    assert 30 <= k <= 70  # every chunk closed before the kill is there (16 KiB ~ 4 steps)
    assert log.design is not None and log.spec_text is not None
    for ch in log.channels.values():
        assert ch.steps.tolist() == list(range(k)), ch.topic


def test_threaded_writer_writes_the_same_messages(tmp_path, paper_output):
    a = write_refsim_log(tmp_path / "a.mcap", paper_output, steps=40, run_id="same")
    b = write_refsim_log(tmp_path / "b.mcap", paper_output, steps=40, run_id="same", threaded=True)
    la, lb = read_log(a), read_log(b)
    assert lb.complete_steps() == 40 and not lb.truncated
    assert set(la.channels) == set(lb.channels)
    for topic, ch in la.channels.items():
        other = lb.channels[topic]
        assert ch.steps.tolist() == other.steps.tolist()
        assert np.array_equal(ch.values, other.values), topic


def test_threaded_writer_failure_at_step_40(tmp_path, paper):
    path = write_refsim_log(tmp_path / "f.mcap", paper, steps=80, fail_at=40, threaded=True)
    log = read_log(path)
    assert log.complete_steps() == 40 and log.result["status"] == "error"


def test_a_log_of_another_format_is_refused(tmp_path, paper):
    from bipform.orchestrator.log.testing import rewrite_log

    src = write_refsim_log(tmp_path / "a.mcap", paper, steps=3)
    run = dict(read_log(src).metadata["bipform.run"])
    run["log_format"] = "2"
    dst = rewrite_log(
        src, tmp_path / "b.mcap", metadata=lambda name, m: run if name == "bipform.run" else m
    )
    with pytest.raises(LogError, match="log format '2'; this bipform reads log format 1"):
        read_log(dst)


# ------------------------------------------------------------------------- the MCAP writer


def _same_calls(w, ours: bool) -> None:
    """One sequence of writer calls, for McapWriter (ours) and the mcap package's Writer.

    Ours also seals some chunks and writes them only after the next step's messages went
    into the new chunk (what the logger's writer thread does).
    """
    close = w.close_chunk if ours else w.flush
    sealed = None
    w.start(profile="bipform-test", library="lib/1")
    w.add_metadata("first", {"a": "1", "unicode é": "ü"})
    if ours:
        w.add_attachment("spec.toml", "application/toml", b"x = 1\n", log_time=5, create_time=7)
    else:
        w.add_attachment(7, 5, "spec.toml", "application/toml", b"x = 1\n")
    s1 = w.register_schema("S1", "jsonschema", b"{}")
    s2 = w.register_schema("S2", "jsonschema", b'{"type":"object"}')
    c1 = w.register_channel("/a", "json", s1, {"k": "v"})
    c2 = w.register_channel("/b", "json", s2, {})
    c3 = w.register_channel("/c", "json", 0)
    close()  # no messages yet: nothing written, the schemas and channels wait
    for k in range(60):
        channels = (c2, c1, c3) if k % 7 else (c3, c1)  # changing sets and orders
        payloads = [b'{"k":%d,"c":%d}' % (k, c) for c in channels]
        if ours and k % 2:
            w.add_messages(channels, payloads, 1000 * k, 1000 * k + 3, k)
        else:
            for c, data in zip(channels, payloads):
                w.add_message(c, 1000 * k, data, 1000 * k + 3, k)
        if sealed is not None:
            w.write_chunk(sealed)
            sealed = None
        if k % 13 == 12:
            if ours and k % 2:
                sealed = w.seal_chunk()
            else:
                close()
        if k == 30:
            w.add_metadata("middle", {})  # outside the open chunk, which stays open
    w.finish()


@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
@pytest.mark.parametrize("message_index", [True, False])
@pytest.mark.parametrize("native", [True, False])
def test_writer_writes_the_bytes_of_the_mcap_package_writer(
    compression, message_index, native, monkeypatch
):
    """Byte for byte what the mcap package writes, with the compiled Message framing
    (orchestrator/log/_logfast.c ``frame``) and without it."""
    from bipform.orchestrator.log import mcapwrite

    if native and mcapwrite._FRAME is None:
        pytest.skip("orchestrator/log/_logfast.c is not built here (or BIPFORM_NATIVE_LOG=0)")
    if not native:
        monkeypatch.setattr(mcapwrite, "_FRAME", None)
    kinds = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
    index = IndexType.ALL if message_index else IndexType.ALL & ~IndexType.MESSAGE
    ref, ours = io.BytesIO(), io.BytesIO()
    _same_calls(
        Writer(
            ref,
            chunk_size=2**62,
            compression=kinds[compression],
            index_types=index,
            enable_data_crcs=True,
        ),
        ours=False,
    )
    w = McapWriter(ours, compression=compression, message_index=message_index)
    _same_calls(w, ours=True)
    assert w.finished and w.position == len(ours.getvalue())
    assert ours.getvalue() == ref.getvalue()


def test_writer_refuses_misuse():
    with pytest.raises(ValueError, match="compression"):
        McapWriter(io.BytesIO(), compression="gzip")
    w = McapWriter(io.BytesIO())
    with pytest.raises(ValueError, match="start"):
        w.register_schema("S", "jsonschema", b"{}")
    w.start()
    with pytest.raises(ValueError, match="twice"):
        w.start()
    with pytest.raises(ValueError, match="unknown schema id 3"):
        w.register_channel("/a", "json", 3)
    c = w.register_channel("/a", "json", 0)
    with pytest.raises(ValueError, match="2 channel ids for 1 messages"):
        w.add_messages([c, c], [b"{}"], 0, 0, 0)
    w.finish()
    with pytest.raises(ValueError, match="finished"):
        w.add_message(c, 0, b"{}", 0)


def _read_at(data: bytes, offset: int):
    """The record that starts at ``offset`` (parsed by the mcap package)."""
    return next(StreamReader(io.BytesIO(data[offset:]), skip_magic=True, emit_chunks=True).records)


class _Pipe(io.RawIOBase):
    """A non-seekable byte stream (what a pipe or socket gives a reader)."""

    def __init__(self, data: bytes) -> None:
        self._src = io.BytesIO(data)

    def readable(self) -> bool:
        return True

    def seekable(self) -> bool:
        return False

    def readinto(self, b) -> int:
        chunk = self._src.read(len(b))
        b[: len(chunk)] = chunk
        return len(chunk)


@pytest.mark.parametrize(
    "options",
    [
        {},
        {"compression": "lz4", "chunk_size": 8192},
        {"compression": "none", "message_index": False},
    ],
)
def test_a_log_reads_with_the_mcap_readers_via_summary_and_as_a_stream(
    tmp_path, paper_output, options
):
    path = write_refsim_log(tmp_path / "s.mcap", paper_output, steps=STEPS, views=False, **options)
    data = path.read_bytes()
    n_topics = len(expected_topics(6, "output"))
    with open(path, "rb") as fh:
        reader = make_reader(fh, validate_crcs=True)
        assert isinstance(reader, SeekingReader)
        summary = reader.get_summary()
        stats = summary.statistics
        assert stats.message_count == STEPS * n_topics
        assert (stats.schema_count, stats.channel_count) == (9, n_topics)
        assert (stats.metadata_count, stats.attachment_count) == (5, 1)
        assert stats.chunk_count == len(summary.chunk_indexes) >= 2
        assert dict(stats.channel_message_counts) == {c: STEPS for c in range(1, n_topics + 1)}
        assert (stats.message_start_time, stats.message_end_time) == (0, (STEPS - 1) * 10**8)
        assert [c.topic for c in summary.channels.values()] == expected_topics(6, "output")
        assert len(summary.schemas) == 9
        indexed = [
            (ch.topic, m.sequence, m.log_time, m.data) for _, ch, m in reader.iter_messages()
        ]
        assert [m.name for m in reader.iter_metadata()] == [
            "bipform.run",
            "bipform.scenario",
            "bipform.design",
            "bipform.versions",
            "bipform.result",
        ]
        assert [a.name for a in reader.iter_attachments()] == ["paper_example_output.toml"]
    assert len(indexed) == STEPS * n_topics
    assert [(t, k) for t, k, _, _ in indexed[:n_topics]] == [
        (t, 0) for t in expected_topics(6, "output")
    ]

    stream = make_reader(_Pipe(data), validate_crcs=True)
    assert isinstance(stream, NonSeekingReader)
    streamed = [(ch.topic, m.sequence, m.log_time, m.data) for _, ch, m in stream.iter_messages()]
    assert streamed == indexed

    # every CRC is there and right: chunks, Data End (file start to Data End), summary
    records = list(StreamReader(io.BytesIO(data), validate_crcs=True, emit_chunks=True).records)
    for rec in records:
        if isinstance(rec, Chunk):
            assert rec.uncompressed_crc != 0
    ends = [r for r in records if isinstance(r, DataEnd)]
    footer = records[-1]
    assert isinstance(footer, Footer) and len(ends) == 1
    data_end_at = summary.chunk_indexes[-1].chunk_start_offset  # then: indexes, result, Data End
    data_end_at = data.rindex(
        b"\x0f\x04\x00\x00\x00\x00\x00\x00\x00", data_end_at, footer.summary_start
    )
    assert data_end_at + 13 == footer.summary_start
    assert ends[0].data_section_crc == zlib.crc32(data[:data_end_at])
    footer_at = len(data) - 8 - 29
    assert footer.summary_crc == zlib.crc32(data[footer.summary_start : footer_at + 25])

    # the summary offsets cover the groups of the summary section, one per record kind
    offsets = []
    pos = footer.summary_offset_start
    while pos < footer_at:
        rec = _read_at(data, pos)
        assert isinstance(rec, SummaryOffset)
        offsets.append(rec)
        pos += 9 + 17
    assert [o.group_opcode for o in offsets] == [0x03, 0x04, 0x0B, 0x08, 0x0A, 0x0D]
    assert offsets[0].group_start == footer.summary_start
    for a, b in zip(offsets, offsets[1:]):
        assert a.group_start + a.group_length == b.group_start
    assert offsets[-1].group_start + offsets[-1].group_length == footer.summary_offset_start


@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
def test_message_indexes_point_at_their_messages(tmp_path, paper, compression):
    path = write_refsim_log(
        tmp_path / "i.mcap",
        paper,
        steps=STEPS,
        compression=compression,
        chunk_size=20_000,
        views=False,
    )
    data = path.read_bytes()
    with open(path, "rb") as fh:
        summary = make_reader(fh).get_summary()
    assert len(summary.chunk_indexes) >= 3
    n_topics = len(summary.channels)
    seen = 0
    for ci in summary.chunk_indexes:
        chunk = _read_at(data, ci.chunk_start_offset)
        assert isinstance(chunk, Chunk) and ci.compression == chunk.compression
        assert ci.chunk_length == 9 + int.from_bytes(
            data[ci.chunk_start_offset + 1 :][:8], "little"
        )
        stream, size = get_chunk_data_stream(chunk, validate_crc=True)
        raw = stream.read(size)
        assert (ci.uncompressed_size, ci.compressed_size) == (size, len(chunk.data))
        # the message indexes follow the chunk, one per channel, and fill message_index_length
        first = ci.chunk_start_offset + ci.chunk_length
        assert min(ci.message_index_offsets.values()) == first
        assert list(ci.message_index_offsets) == list(range(1, n_topics + 1))
        total = 0
        steps = None
        for cid, offset in ci.message_index_offsets.items():
            index = _read_at(data, offset)
            assert isinstance(index, MessageIndex) and index.channel_id == cid
            total += 9 + 2 + 4 + 16 * len(index.records)
            steps = steps or len(index.records)
            assert len(index.records) == steps  # whole steps: every channel, same count
            for log_time, at in index.records:
                msg = _read_at(raw, at)
                assert isinstance(msg, Message)
                assert (msg.channel_id, msg.log_time) == (cid, log_time)
                assert msg.sequence * 10**8 == log_time
                assert json.loads(msg.data)["k"] == msg.sequence
            assert ci.message_start_time <= index.records[0][0]
            assert index.records[-1][0] == ci.message_end_time
        assert total == ci.message_index_length
        seen += steps
    assert seen == STEPS


def test_a_cut_file_keeps_exactly_the_complete_chunks(tmp_path, paper):
    path = write_refsim_log(tmp_path / "c.mcap", paper, steps=STEPS, chunk_size=20_000, views=False)
    with open(path, "rb") as fh:
        chunks = make_reader(fh).get_summary().chunk_indexes
    Ts_ns = 10**8
    before = 0
    for ci in chunks:
        end = ci.chunk_start_offset + ci.chunk_length
        after = ci.message_end_time // Ts_ns + 1
        for cut, steps in ((end - 1, before), (end, after), (end + ci.message_index_length, after)):
            log = read_log(truncate_log(path, tmp_path / f"cut{cut}.mcap", keep=cut))
            assert log.truncated and log.complete_steps() == steps, (cut, steps)
        before = after
    assert before == STEPS


def _reference_payload(k: int, t: float, values, norm=None, *, scalar: bool = False) -> bytes:
    """specs/log.md section 3, directly: json.dumps of the message object."""
    vals = np.asarray(values, dtype=np.float64).reshape(-1)
    value = [float(v) if math.isfinite(v) else None for v in vals]
    bad = {
        str(j): "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf")
        for j, v in enumerate(vals.tolist())
        if not math.isfinite(v)
    }
    msg = {"k": k, "t": t, "value": value[0] if scalar else value}
    if norm is not None:
        msg["norm"] = norm if math.isfinite(norm) else None
    if bad:
        msg["nonfinite"] = bad
    return json.dumps(msg, separators=(",", ":"), allow_nan=False).encode()


@pytest.mark.skipif(
    os.environ.get("BIPFORM_NATIVE_LOG") == "0", reason="compiled step payloads turned off"
)
def test_native_step_payloads_are_built():
    """The install builds orchestrator/log/_logfast.c (setup.py): the runs and the tests use it."""
    from bipform.orchestrator.log import mcaplog, mcapwrite

    assert mcaplog._FILL is not None and mcapwrite._FRAME is not None


@pytest.mark.parametrize(
    "threaded, repr_cache, native",
    [(False, 4096, True), (True, 4096, True), (False, 4096, False), (False, 40, False)],
)
def test_every_payload_is_the_json_the_format_defines(
    tmp_path, paper_output, monkeypatch, threaded, repr_cache, native
):
    """Every payload, the compiled ``fill`` and the Python template path alike, is the JSON
    the format defines (json.dumps of the reference object), edge cases included."""
    from bipform.orchestrator.log import mcaplog

    if native and mcaplog._FILL is None:
        pytest.skip("orchestrator/log/_logfast.c is not built here (or BIPFORM_NATIVE_LOG=0)")
    if not native:
        monkeypatch.setattr(mcaplog, "_FILL", None)
    monkeypatch.setattr(mcaplog, "_REPR_CACHE", repr_cache)  # 40: cleared at every step
    d = design(paper_output)
    K = 12
    recs = records_from_trajectory(paper_output, d, simulate(paper_output, d, K))

    def edit(k, **fields):
        rec = recs[k]
        recs[k] = StepRecord(**{**rec.__dict__, **fields})

    x = [v.copy() for v in recs[3].x]
    x[0][:] = [np.nan, np.inf, -np.inf, 1e-300]
    edit(3, x=x)
    edit(4, e=[np.array([1.7e308, 1.7e308])] + recs[4].e[1:])  # finite entries, norm inf
    edit(8, e=recs[8].e[:1] + [np.array([1e308, 1e308])] + recs[8].e[2:])  # sum overflows
    edit(5, e=[np.array([-0.0, 0.0])] * 6, u=[v.astype(np.float32) for v in recs[5].u])
    edit(6, r=recs[6].r.reshape(-1, 1), x=[v.tolist() for v in recs[6].x])  # other shapes
    edit(7, eta=[v.astype(np.int64) for v in recs[7].eta])
    # texts repr must write: exponents, subnormals, integral values, the shortest round trip
    odd = [np.array([1e16, -2.5e-310]), np.array([123456789012345678.0, 0.1 + 0.2])]
    edit(9, y=odd + recs[9].y[2:], u=[np.array([-0.0, 5e-324])] + recs[9].u[1:])
    edit(10, x=[v[::-1] for v in recs[10].x])  # views with a negative stride
    path = tmp_path / "p.mcap"
    with McapLogger(path, threaded=threaded, views=False) as lg:
        lg.start(refsim_run_info(paper_output, d, steps=K))
        for rec in recs:
            lg.step_complete(rec.k, rec)
        lg.finish(RunResult("ok", K))
    got: dict[tuple[str, int], bytes] = {}
    with open(path, "rb") as fh:
        for _, ch, m in make_reader(fh, validate_crcs=True).iter_messages():
            got[ch.topic, m.sequence] = m.data
    assert len(got) == K * 39
    Cr = paper_output.leader.C
    for rec in recs:
        k, t = rec.k, rec.k * paper_output.run.Ts
        r = np.asarray(rec.r, dtype=float).reshape(-1)
        want = {"/leader/r": _reference_payload(k, t, r)}
        want["/leader/y_r"] = _reference_payload(k, t, Cr @ r)
        for i in range(1, 7):
            for s in ("x", "y", "u", "eta", "xhat"):
                want[f"/agent/{i}/{s}"] = _reference_payload(k, t, getattr(rec, s)[i - 1])
            e = np.asarray(rec.e[i - 1], dtype=float)
            want[f"/agent/{i}/e"] = _reference_payload(k, t, e, math.hypot(*e.tolist()))
        worst = np.max(np.abs(np.concatenate(rec.e)))
        want["/formation/max_error"] = _reference_payload(k, t, [worst], scalar=True)
        for topic, payload in want.items():
            assert got[topic, k] == payload, (topic, k)
    log = read_log(path)
    assert np.array_equal(log.agent(1, "x")[3], x[0], equal_nan=True)
    assert log.channels["/agent/1/e"].extra["norm"][4] is None
    assert math.copysign(1.0, log.agent(2, "e")[5, 0]) == -1.0


def test_a_failing_writer_thread_is_reported_at_the_next_step(tmp_path, paper, monkeypatch):
    d = design(paper)
    recs = records_from_trajectory(paper, d, simulate(paper, d, 30))
    failed = []

    def write_chunk(self, sealed):
        failed.append(sealed)
        raise OSError(28, "No space left on device")

    path = tmp_path / "t.mcap"
    lg = McapLogger(path, threaded=True, chunk_size=4096)
    lg.start(refsim_run_info(paper, d, steps=30))
    monkeypatch.setattr(McapWriter, "write_chunk", write_chunk)
    with pytest.raises(LogError, match=r"t\.mcap: cannot write step \d+: No space left"):
        for rec in recs:
            lg.step_complete(rec.k, rec)
            while failed and lg._thread_error is None:  # give the thread time to report
                time.sleep(0.001)
    assert failed and lg.steps_logged < 30
    monkeypatch.undo()
    # issue 22: after a failed write nothing more goes into the file (a torn record would
    # make every later byte unreadable); finish closes it without raising the same error
    # again: the file reads as a truncated log of the chunks written before the failure
    lg.finish(RunResult("error", lg.steps_logged, error="disk full"))
    log = read_log(path)
    assert log.truncated and log.result is None
    assert log.complete_steps() < lg.steps_logged


def test_native_framing_declines_what_the_python_path_judges():
    """frame() hands back None for what does not fit a Message record's fields; add_messages
    then takes the Python path, which raises as before."""
    from bipform.orchestrator.log import mcapwrite

    frame = mcapwrite._FRAME
    if frame is None:
        pytest.skip("orchestrator/log/_logfast.c is not built here (or BIPFORM_NATIVE_LOG=0)")
    records, starts = frame((1, 2), [b"ab", b""], 7, 10, 11, 100)
    assert starts == [100, 100 + 31 + 2]
    want = struct.pack("<BQHIQQ", 5, 22 + 2, 1, 7, 10, 11) + b"ab"
    want += struct.pack("<BQHIQQ", 5, 22, 2, 7, 10, 11)
    assert records == want
    assert frame((70000,), [b"x"], 0, 0, 0, 0) is None  # channel id beyond u16
    assert frame((1,), [b"x"], 2**32, 0, 0, 0) is None  # sequence beyond u32
    assert frame((1,), [b"x"], 0, -1, 0, 0) is None  # negative time
    assert frame((1,), [bytearray(b"x")], 0, 0, 0, 0) is None  # not bytes
    assert frame((1, 2), [b"x"], 0, 0, 0, 0) is None  # counts differ
    w = McapWriter(io.BytesIO())
    w.start()
    c = w.register_channel("/a", "json", 0)
    with pytest.raises(struct.error):
        w.add_messages((c,), [b"{}"], -1, 0, 0)
