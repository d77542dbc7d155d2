"""Sealed logs (orchestrator/log/seal.py, specs/log.md "Sealed logs"): the ``authentic`` check
of ``bipform verify --key`` fails on every edit of a log's content and passes on the log the
run sealed, complete or cut.

The logs here are written by :class:`McapLogger` from the reference simulation of the
paper's example (fast); tests/test_faults.py does the same attacks on the log of a real
co-simulation (FMUs, Zenoh peers) and a truncated log of a SIGKILLed orchestrator.
"""

from __future__ import annotations

import io
import json
import random
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from bipform.orchestrator.log.mcaplog import read_log, scan_records
from bipform.orchestrator.log.mcapwrite import McapWriter
from bipform.orchestrator.log.seal import SEAL_TOPIC, check_seals, log_key, write_key_file
from bipform.orchestrator.log.testing import assert_log_ok, rewrite_log, write_refsim_log
from bipform.orchestrator.log.verify import verify_log, verify_main
from logtamper import (
    Chunk,
    channel_ids,
    content_positions,
    explode,
    implode,
    message_data,
    one_ulp,
)

SECRET = bytes(range(1, 33))
RUN_ID = "seal-test-run"
KEY = log_key(SECRET, RUN_ID)
STEPS = 60


def _log(tmp: Path, sc, name: str, **opts) -> Path:
    opts = {"seal_secret": SECRET, "run_id": RUN_ID, "chunk_size": 16 * 1024, **opts}
    return write_refsim_log(tmp / f"{name}.mcap", sc, steps=STEPS, **opts)


@pytest.fixture(scope="module")
def logs(tmp_path_factory, paper):
    tmp = tmp_path_factory.mktemp("seal")
    return {
        "zstd": _log(tmp, paper, "zstd"),
        "none": _log(tmp, paper, "none", compression="none"),
        "tmp": tmp,
    }


def _authentic(data: bytes) -> bool:
    return check_seals(data, KEY).ok


def _seal_positions(items) -> list[tuple[int, int, int]]:
    """(item index, record index, steps) of every seal message."""
    seal = channel_ids(items)[SEAL_TOPIC]
    out = []
    for i, it in enumerate(items):
        if isinstance(it, Chunk):
            for j, r in enumerate(it.records):
                if r[0] == 0x05 and message_data(r)[0] == seal:
                    out.append((i, j, json.loads(r[31:])["steps"]))
    return out


# -- the sealed log -------------------------------------------------------------------------
def test_a_sealed_log_is_authentic_and_passes_every_check(logs):
    for name in ("zstd", "none"):
        rep = assert_log_ok(logs[name], secret=SECRET)
        chk = rep["authentic"]
        assert chk.passed and not chk.skipped
        assert chk.figure == f"authentic up to step {STEPS - 1}, final seal", chk
    seals = check_seals(logs["zstd"].read_bytes(), KEY)
    assert seals.ok and seals.final and seals.steps == STEPS
    # one seal per chunk (chunks end at step boundaries) and the final one after the result
    log = read_log(logs["zstd"])
    assert log.seals == seals.seals >= 4
    assert SEAL_TOPIC not in log.channels  # not a signal: every other check is unchanged
    assert log.run["seal"] == "hmac-sha256-chain/1"


def test_without_a_key_authenticity_is_unchecked(logs):
    chk = verify_log(logs["zstd"])["authentic"]
    assert chk.skipped and chk.passed and chk.figure == "unchecked (no key)"
    assert "authenticity unchecked" in chk.detail and "seals" in chk.detail


def test_recompressing_keeps_the_seal(logs):
    """The seal covers the records, not the chunks' compression: a log written again with
    other chunk framing still verifies (so the failures below are the edits' doing)."""
    items = explode(logs["zstd"].read_bytes())
    assert _authentic(implode(items))
    for it in items:
        if isinstance(it, Chunk):
            it.compression = "lz4" if it.compression == "zstd" else "zstd"
    again = logs["tmp"] / "recompressed.mcap"
    again.write_bytes(implode(items))
    rep = assert_log_ok(again, secret=SECRET)
    assert rep["authentic"].passed


# -- every byte of the content ----------------------------------------------------------------
def test_every_single_byte_change_of_the_content_is_caught(logs):
    data = logs["none"].read_bytes()
    regions = content_positions(data)
    rng = random.Random(18)
    figures = {}
    for name, positions in regions.items():
        sample = positions if len(positions) <= 250 else rng.sample(positions, 250)
        accepted = []
        for pos in sample:
            for flip in (0x01, 0x80):
                edited = bytearray(data)
                edited[pos] ^= flip
                if _authentic(bytes(edited)):
                    accepted.append((pos, flip))
        figures[name] = (len(positions), 2 * len(sample), len(accepted))
        assert not accepted, f"{name}: edits accepted at {accepted[:5]}"
    print("single-byte edits (bytes in region, edits tried, accepted):", figures)
    assert all(tried >= 200 for _, tried, _ in figures.values()), figures


def test_one_ulp_in_a_recorded_u_or_y_passes_every_other_check_but_not_authentic(logs, tmp_path):
    items = explode(logs["zstd"].read_bytes())
    for topic, k, entry in (("/agent/3/u", 25, 0), ("/agent/5/y", 31, 1)):
        edited = one_ulp(items, topic, k, entry)
        path = tmp_path / f"ulp_{topic.replace('/', '_')}.mcap"
        path.write_bytes(implode(edited))
        orig, got = read_log(logs["zstd"]).series(topic), read_log(path).series(topic)
        diff = np.flatnonzero((orig != got).ravel())
        assert diff.size == 1  # one value, one ulp
        a, b = orig.ravel()[diff[0]], got.ravel()[diff[0]]
        assert b == np.nextafter(a, np.inf)
        assert_log_ok(path)  # without the key every check passes: consistency cannot see it
        rep = verify_log(path, secret=SECRET)
        assert rep.failed == ["authentic"], rep.table()
        assert "does not verify" in rep["authentic"].detail


def _edited(items, fn) -> bytes:
    items = [
        Chunk(it.compression, list(it.records)) if isinstance(it, Chunk) else it for it in items
    ]
    fn(items)
    return implode(items)


def _chunks(items) -> list[int]:
    return [i for i, it in enumerate(items) if isinstance(it, Chunk)]


def test_reordered_removed_and_added_records_are_caught(logs):
    items = explode(logs["zstd"].read_bytes())
    chunks = _chunks(items)
    seals = _seal_positions(items)
    mid = chunks[len(chunks) // 2]

    def swap_messages(it):
        recs = it[mid].records
        recs[3], recs[4] = recs[4], recs[3]

    def drop_message(it):
        del it[mid].records[5]

    def duplicate_message(it):
        it[mid].records.insert(6, it[mid].records[5])

    def swap_chunks(it):
        a, b = chunks[1], chunks[2]
        it[a], it[b] = it[b], it[a]

    def drop_chunk(it):
        del it[chunks[2]]

    def repeat_chunk(it):
        it.insert(chunks[2] + 1, it[chunks[2]])

    def drop_seal(it):
        i, j, _ = seals[1]
        del it[i].records[j]

    def move_step_across_a_seal(it):
        # the first message of the chunk after seal 2 moved before that seal
        i, j, _ = seals[1]
        nxt = it[_chunks(it)[_chunks(it).index(i) + 1]]
        it[i].records.insert(j, nxt.records.pop(0))

    def drop_result(it):
        del it[max(k for k, x in enumerate(it) if isinstance(x, bytes) and x[0] == 0x0C)]

    edits = [
        swap_messages,
        drop_message,
        duplicate_message,
        swap_chunks,
        drop_chunk,
        repeat_chunk,
        drop_seal,
        move_step_across_a_seal,
        drop_result,
    ]
    for fn in edits:
        rep = check_seals(_edited(items, fn), KEY)
        assert not rep.ok, fn.__name__
        assert rep.problem is not None, (fn.__name__, rep)
        assert "does not verify" in rep.problem or "is due" in rep.problem, (fn.__name__, rep)


def test_metadata_and_attachment_edits_are_caught(logs):
    items = explode(logs["zstd"].read_bytes())
    top = [i for i, it in enumerate(items) if isinstance(it, bytes)]

    def edit_at(op: int, old: bytes, new: bytes, which: int = 0):
        def fn(it):
            idx = [i for i in top if it[i][0] == op][which]
            assert old in it[idx]
            it[idx] = it[idx].replace(old, new, 1)

        return fn

    cases = {
        "result status": edit_at(0x0C, b"\x02\x00\x00\x00ok", b"\x02\x00\x00\x00OK", -1),
        "run id": edit_at(0x0C, RUN_ID.encode(), RUN_ID.upper().encode()),
        "spec attachment": edit_at(0x09, b"Ts", b"TS"),
        "library in the header": edit_at(0x01, b"bipform/", b"bipfork/"),
    }
    for name, fn in cases.items():
        data = _edited(items, fn)
        assert not _authentic(data), name


# -- logs written by anything else ----------------------------------------------------------
def test_logs_written_by_the_mcap_package_or_with_another_key_fail(logs, tmp_path, paper):
    # the mcap package's Writer copying the sealed log record by record (testing.rewrite_log)
    copy = rewrite_log(logs["zstd"], tmp_path / "mcap_writer_copy.mcap")
    assert read_log(copy).seals == read_log(logs["zstd"]).seals
    assert verify_log(copy, secret=SECRET).failed == ["authentic"]
    # an unsealed log (written without the run secret), and its mcap-package copy
    plain = _log(tmp_path, paper, "plain", seal_secret=None)
    for path in (plain, rewrite_log(plain, tmp_path / "plain_copy.mcap")):
        chk = verify_log(path, secret=SECRET)["authentic"]
        assert not chk.passed and chk.figure == "no seal", chk
    # the same run sealed with another secret (the key file of another run)
    other = _log(tmp_path, paper, "other_secret", seal_secret=bytes(32))
    chk = verify_log(other, secret=SECRET)["authentic"]
    assert not chk.passed and "seal 1 " in chk.detail, chk


def test_a_log_re_simulated_from_other_initial_conditions_fails(logs, tmp_path, specs_dir):
    """What an attacker without the key can make: a complete, self-consistent log of the
    same run id (every other check passes) from other initial states, sealed by another key."""
    from bipform.orchestrator.spec import load_scenario

    text = (specs_dir / "paper_example.toml").read_text(encoding="utf-8")
    assert text.count("x0 = [-1.0, 3.0, 0.0, 0.0]") == 1  # vehicle 2
    spec = tmp_path / "paper_example.toml"
    spec.write_text(text.replace("x0 = [-1.0, 3.0, 0.0, 0.0]", "x0 = [-0.5, 3.5, 0.0, 0.0]"))
    fake = _log(tmp_path, load_scenario(spec), "resimulated", seal_secret=b"\x07" * 32)
    before = read_log(logs["zstd"]).agent(2, "x")
    assert not np.array_equal(read_log(fake).agent(2, "x"), before)
    rep = verify_log(fake, secret=SECRET)
    assert rep.failed == ["authentic"], rep.table()


# -- truncation ---------------------------------------------------------------------------------
def test_a_cut_log_is_authentic_up_to_its_last_sealed_step(logs, tmp_path):
    data = logs["zstd"].read_bytes()
    top = scan_records(data)[0]
    chunk_ends = [end for op, _, end in top if op == 0x06]
    items = explode(data)
    steps_of = [s for _, _, s in _seal_positions(items)]
    assert len(steps_of) == len(chunk_ends)
    rng = random.Random(7)
    cuts = sorted(
        {*chunk_ends[:-1], *(e + 3 for e in chunk_ends[:-1])}
        | {rng.randrange(chunk_ends[0], chunk_ends[-2]) for _ in range(40)}
    )
    for cut in cuts:
        rep = check_seals(data[:cut], KEY)
        whole = [s for s, e in zip(steps_of, chunk_ends) if e <= cut]
        assert rep.ok, (cut, rep)
        assert not rep.complete and not rep.final
        assert rep.steps == whole[-1], (cut, rep.steps, whole[-1])
    # through verify: the figure names the step, equal to what completeness finds
    path = tmp_path / "cut.mcap"
    path.write_bytes(data[: chunk_ends[3] + 100])
    rep = verify_log(path, secret=SECRET)
    chk = rep["authentic"]
    assert chk.passed, rep.table()
    assert chk.figure == f"authentic up to step {rep.complete_up_to} (truncated)"


def test_a_cut_log_whose_result_is_not_sealed_fails(logs):
    """Cut after the result, before the final seal: the result (which an attacker who cut
    the log could have changed) is not authenticated, so the check fails."""
    items = explode(logs["zstd"].read_bytes())
    final = _chunks(items)[-1]
    assert isinstance(items[final - 1], bytes) and b"bipform.result" in items[final - 1]
    data = implode(items[:final])[:-50]  # without Data End (13), footer (29), magic (8)
    rep = check_seals(data, KEY)
    assert not rep.ok and rep.unsealed_count == 1 and "metadata" in rep.unsealed[0], rep
    assert rep.verdict()[0].endswith("1 records after it unsealed")


# -- the writer and the CLI -----------------------------------------------------------------
def test_the_tap_sees_every_record_outside_chunks_and_changes_no_byte():
    def write(tap):
        out = io.BytesIO()
        w = McapWriter(out, tap=tap)
        w.start("", "lib")
        w.add_metadata("a", {"x": "1"})
        sid = w.register_schema("s", "jsonschema", b"{}")
        cid = w.register_channel("/t", "json", sid)
        w.add_messages([cid, cid], [b"{}", b"[]"], 5, 5, 1)
        w.add_attachment("f", "text/plain", b"abc")
        w.close_chunk()
        w.add_metadata("b", {})
        w.finish()
        return out.getvalue()

    seen: list[bytes] = []
    data = write(seen.append)
    assert data == write(None)
    outside = [data[s:e] for op, s, e in scan_records(data)[0] if op in (0x01, 0x09, 0x0C)]
    assert seen == outside and len(seen) == 4


def test_verify_cli_with_a_key_file(logs, tmp_path, capsys):
    key = tmp_path / "run.key"
    write_key_file(key, SECRET)
    assert key.stat().st_mode & 0o777 == 0o600
    assert verify_main([str(logs["zstd"]), "--key", str(key)]) == 0
    assert "authentic        pass    authentic up to step 59, final seal" in capsys.readouterr().out
    other = tmp_path / "other.key"
    write_key_file(other, bytes(32))
    assert verify_main([str(logs["zstd"]), "--key", str(other), "--json"]) == 1
    obj = json.loads(capsys.readouterr().out)
    assert obj["failed"] == ["authentic"]
    bad = tmp_path / "bad.key"
    bad.write_text("not hex\n")
    assert verify_main([str(logs["zstd"]), "--key", str(bad)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: --key {bad}: ") and err.count("\n") == 1
    assert verify_main([str(logs["zstd"]), "--key", str(tmp_path / "missing.key")]) == 2
    assert "No such file" in capsys.readouterr().err


@pytest.mark.fmu
def test_bipform_run_seals_its_log_and_writes_the_key_file(tmp_path, specs_dir):
    """A real run (FMUs, in-process controllers): the log verifies with the key file it
    printed, and fails with another run's key file."""
    out = tmp_path / "run.mcap"
    cmd = [sys.executable, "-m", "bipform.orchestrator.cli"]
    r = subprocess.run(
        [*cmd, "run", str(specs_dir / "paper_example.toml"), "-o", str(out), "--steps", "60"]
        + ["--transport", "local", "--no-progress", "--fmu-dir", str(tmp_path / "fmus")],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr
    key = out.with_suffix(".key")
    assert f"key: {key} (bipform verify --key {key} {out}" in r.stdout
    assert key.stat().st_mode & 0o777 == 0o600
    v = subprocess.run(
        [*cmd, "verify", str(out), "--key", str(key)], capture_output=True, text=True
    )
    assert v.returncode == 0, v.stdout + v.stderr
    assert "authentic up to step 59, final seal" in v.stdout
    other = tmp_path / "other.key"
    write_key_file(other, bytes(range(32)))
    v = subprocess.run(
        [*cmd, "verify", str(out), "--key", str(other)], capture_output=True, text=True
    )
    assert v.returncode == 1 and "verdict: FAIL (authentic)" in v.stdout
