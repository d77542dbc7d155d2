"""``bipform verify``: recorded logs pass; altered logs fail with the right check named.

The logs under tests/data are made by tests/data/make_logs.py; the tests work for any log
written by McapLogger for the same specs (reference simulation or real co-simulation).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from bipform.orchestrator.log.mcaplog import read_log
from bipform.orchestrator.log.testing import (
    assert_log_ok,
    edit_design,
    load_report,
    log_report_fixture,
    rewrite_log,
    truncate_log,
    write_refsim_log,
)
from bipform.orchestrator.log.verify import CHECK_NAMES, decay_rate, verify_log, verify_main
from bipform.orchestrator.observers import FmuInfo

DATA = Path(__file__).resolve().parent / "data"
STATE = DATA / "paper_example_state.mcap"
OUTPUT = DATA / "paper_example_output.mcap"
LITERAL = DATA / "printed_gains_literal_forced.mcap"
GOOD = [STATE, OUTPUT]

report = log_report_fixture(*GOOD)


def test_committed_logs_are_small():
    for p in (STATE, OUTPUT, LITERAL):
        assert p.stat().st_size < 300_000, p


def test_recorded_logs_pass(report):
    assert report.ok, report.table()
    assert [c.name for c in report.checks] == list(CHECK_NAMES)
    assert report.complete_up_to == report.steps_expected - 1
    assert not report.truncated


def test_assert_log_ok_helper():
    rep = assert_log_ok(STATE)
    assert rep["formation"].value < 1e-6
    assert rep["estimator"].skipped  # law (16)
    assert not assert_log_ok(OUTPUT)["estimator"].skipped
    with pytest.raises(AssertionError, match="formation"):
        assert_log_ok(LITERAL, allow=("certificate",))


def test_formation_figures(report):
    f = report["formation"]
    assert "decay rate" in f.detail and "slowest mode" in f.detail
    assert f.value < 1e-10
    slow = report["certificate"].value
    assert f.extra["slowest_mode"] == slow
    # the paper's acyclic graph: defective modes decay a little slower than rho over a window
    assert slow - 0.01 <= f.extra["rate"] <= f.extra["bound"]


def test_forced_run_with_the_printed_gains_fails_formation():
    rep = load_report(LITERAL)
    assert not rep.ok
    assert not rep["formation"].passed
    assert "not converged" in rep["formation"].detail
    assert not rep["certificate"].passed
    # the log itself is complete and self-consistent: the failure is the control, not the log
    for name in ("completeness", "consistency", "plant_model", "design", "replay"):
        assert rep[name].passed, rep.table()


# ---------------------------------------------------------------------- altered logs


def _agent_with(log, sign):
    d = log.design["graph"]["d"]
    return next(i + 1 for i, v in enumerate(d) if v == sign)


def test_one_changed_value_fails_consistency_and_replay(tmp_path):
    k0 = 50

    def bump(topic, msg):
        if topic == "/agent/3/u" and msg["k"] == k0:
            msg["value"][0] = msg["value"][0] * (1 + 1e-6) + 1e-9
        return msg

    bad = rewrite_log(STATE, tmp_path / "bumped.mcap", message=bump)
    rep = verify_log(bad)
    assert {"consistency", "replay"} <= set(rep.failed), rep.table()
    assert "agent 3" in rep["consistency"].detail and f"k={k0}" in rep["consistency"].detail
    assert rep["completeness"].passed and rep["bipartite_signs"].passed


def test_a_changed_observer_state_fails_consistency(tmp_path):
    def bump(topic, msg):
        if topic == "/agent/5/eta" and msg["k"] == 20:
            msg["value"][1] += 1e-7
        return msg

    rep = verify_log(rewrite_log(OUTPUT, tmp_path / "eta.mcap", message=bump))
    assert "consistency" in rep.failed
    assert "eta of agent 5" in rep["consistency"].detail


def test_rewrite_without_edits_still_passes(tmp_path):
    copy = rewrite_log(OUTPUT, tmp_path / "copy.mcap")
    assert verify_log(copy).ok
    a, b = read_log(OUTPUT), read_log(copy)
    for t in a.channels:
        assert np.array_equal(a.series(t), b.series(t), equal_nan=True)


def test_dropped_message_fails_completeness_only(tmp_path):
    def drop(topic, msg):
        return None if topic == "/agent/2/eta" and msg["k"] == 30 else msg

    rep = verify_log(rewrite_log(STATE, tmp_path / "dropped.mcap", message=drop))
    assert rep.failed == ["completeness"], rep.table()
    assert "/agent/2/eta: step 30 missing" in rep["completeness"].detail
    assert rep.complete_up_to == 29


def test_duplicated_message_fails_completeness(tmp_path):
    def dup(topic, msg):
        return [msg, dict(msg)] if topic == "/leader/r" and msg["k"] == 12 else msg

    rep = verify_log(rewrite_log(STATE, tmp_path / "dup.mcap", message=dup))
    assert "completeness" in rep.failed
    assert "step 12 twice" in rep["completeness"].detail


def test_wrong_log_time_fails_completeness(tmp_path):
    def late(topic, msg):
        if topic == "/agent/1/y" and msg["k"] == 7:
            msg["_log_time"] = 7 * 100_000_000 + 1
        return msg

    rep = verify_log(rewrite_log(STATE, tmp_path / "late.mcap", message=late))
    assert "completeness" in rep.failed
    assert "log time" in rep["completeness"].detail


def test_flipped_sign_fails_bipartite_signs(tmp_path):
    log = read_log(STATE)
    i = _agent_with(log, -1.0)  # agent 4 in the paper's example
    yr = log.leader("y_r")

    def flip(topic, msg):
        # y_i - delta_i -> +y_r instead of -y_r: add 2 y_r(k)
        if topic == f"/agent/{i}/y":
            msg["value"] = (np.array(msg["value"]) + 2.0 * yr[msg["k"]]).tolist()
        return msg

    rep = verify_log(rewrite_log(STATE, tmp_path / "flipped.mcap", message=flip))
    assert "bipartite_signs" in rep.failed, rep.table()
    assert f"agents [{i}]" in rep["bipartite_signs"].detail
    assert rep["formation"].passed  # the recorded e_i was left alone


def test_changed_gain_in_metadata_fails_consistency(tmp_path):
    def mutate(obj):
        obj["agents"][1]["K1"][0][0] *= 1.001

    bad = rewrite_log(OUTPUT, tmp_path / "gain.mcap", metadata=edit_design(mutate))
    rep = verify_log(bad)
    assert "consistency" in rep.failed
    assert "u of agent 2" in rep["consistency"].detail
    assert "design" in rep.failed and "agent 2 K1" in rep["design"].detail


def test_truncated_log_is_complete_up_to_a_step(tmp_path):
    cut = truncate_log(STATE, tmp_path / "cut.mcap", keep=0.6)
    rep = verify_log(cut)
    assert rep.truncated
    c = rep["completeness"]
    assert not c.passed
    assert c.figure.startswith(f"complete up to step {rep.complete_up_to}")
    assert 0 <= rep.complete_up_to < read_log(STATE).steps_expected - 1
    assert "truncated" in c.detail
    assert not rep["run_status"].passed
    # what was read is still checked
    assert rep["consistency"].passed and rep["replay"].passed


def test_a_log_cut_inside_the_header_does_not_crash(tmp_path):
    for keep in (0, 5, 40, 2000):
        rep = verify_log(truncate_log(STATE, tmp_path / f"c{keep}.mcap", keep=keep))
        assert not rep.ok and not rep["completeness"].passed
        assert rep.complete_up_to == -1


def test_fmu_hashes(tmp_path, paper):
    fmu = tmp_path / "leader.fmu"
    fmu.write_bytes(b"fmu bytes")
    import hashlib

    info = FmuInfo("leader", str(fmu), hashlib.sha256(b"fmu bytes").hexdigest(), "<xml/>")
    path = write_refsim_log(tmp_path / "h.mcap", paper, steps=70, fmus=[info])
    rep = verify_log(path)
    assert rep["hashes"].passed and rep["hashes"].figure == "1 FMUs, 1 re-hashed"
    fmu.write_bytes(b"changed")
    assert "has changed" in verify_log(path)["hashes"].detail

    def xml(name, media, data):
        return b"<other/>" if name.endswith("modelDescription.xml") else data

    bad = rewrite_log(path, tmp_path / "h2.mcap", attachment=xml)
    assert "does not match" in verify_log(bad)["hashes"].detail


def test_rejected_messages_used_fail_transport(tmp_path, paper):
    stats = {"rejected": {"bad_mac": 3, "stale": 1}, "late": 2, "used_rejected": 1}
    path = write_refsim_log(tmp_path / "t.mcap", paper, steps=70, stats=stats)
    t = verify_log(path)["transport"]
    assert not t.passed
    assert "rejected 4" in t.figure and "late 2" in t.figure
    stats.pop("used_rejected")
    path = write_refsim_log(tmp_path / "t2.mcap", paper, steps=70, stats=stats)
    assert verify_log(path)["transport"].passed


# ----------------------------------------------------------------------------- pieces


def test_decay_rate_of_a_geometric_sequence():
    k = np.arange(200)
    m = 3.0 * 0.8**k + 1e-15
    rate, window = decay_rate(m, 1e-15)
    assert rate == pytest.approx(0.8, rel=1e-2)
    assert window[0] > 0
    assert decay_rate(np.full(10, 1e-16), 1e-16) == (None, None)
    grow, _ = decay_rate(1.5 ** k[:30], 1e-16)
    assert grow == pytest.approx(1.5)


# ------------------------------------------------------------------------------- CLI


def test_cli_exit_codes_and_output(capsys, tmp_path):
    assert verify_main([str(STATE)]) == 0
    out = capsys.readouterr().out
    assert "verdict: PASS" in out and "completeness" in out
    assert verify_main([str(LITERAL), "--json"]) == 1
    obj = json.loads(capsys.readouterr().out)
    assert obj["ok"] is False and "formation" in obj["failed"]
    assert {c["name"] for c in obj["checks"]} == set(CHECK_NAMES)
    assert verify_main([]) == 2
    capsys.readouterr()
    junk = tmp_path / "junk.mcap"
    junk.write_text("junk")
    assert verify_main([str(junk)]) == 1
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "Traceback" not in err
    assert verify_main([str(tmp_path / "missing.mcap")]) == 1
    assert capsys.readouterr().err.startswith("error: ")


def test_tolerance_option(capsys):
    assert verify_main([str(STATE), "--tol", "1e-20"]) == 1
    assert "formation" in capsys.readouterr().out


def test_generated_scenario_with_cycles_and_feedthrough(tmp_path):
    from bipform.agents.control.generate import generate_scenario

    sc = generate_scenario(4, seed=1, feedthrough=1, law="output", leader="circle", steps=200)
    assert sc.text == ""  # built in memory: the logger embeds a TOML dump
    rep = assert_log_ok(write_refsim_log(tmp_path / "gen.mcap", sc))
    slow = rep["certificate"].value
    # graph with cycles: no defective modes, the measured rate is the slowest mode
    assert rep["formation"].extra["rate"] == pytest.approx(slow, abs=5e-3)
