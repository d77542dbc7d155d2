"""bench/latency.py's table: the bound 2 d + 1.2 T0, the ratio, and the merge into
bench/run.py's results file (rows of the same scenario and name replaced, the rest kept)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "bench"))
import latency  # noqa: E402


def _run(d: float, period: float) -> dict:
    return {"N": 6, "steps": 300, "log": True, "period_ms": period, "mean_period_ms": period}


def test_rows_bound_and_ratio_from_the_median_of_the_undelayed_runs():
    runs = {
        0.0: [_run(0, 3.0), _run(0, 5.0), _run(0, 4.0)],  # T0 = 4.0 (median)
        5.0: [_run(5, 14.0), _run(5, 16.0), {"error": "exit 1"}],  # failed run left out
        10.0: [{"error": "exit 1"}],
    }
    rows = {r["row"]: r for r in latency.rows_of(runs, "paper")}
    assert set(rows) == {"latency_d0", "latency_d5", "latency_d10"}
    d5 = rows["latency_d5"]
    assert d5["period_ms"] == 15.0 and d5["repeats"] == 2
    assert d5["bound_ms"] == 2 * 5 + 1.2 * 4.0
    assert d5["ratio"] == round(15.0 / 14.8, 3) and d5["ratio"] > 1  # 15 > 14.8: not met
    assert d5["over_round_trip_ms"] == 5.0
    assert rows["latency_d10"]["error"] == "exit 1"
    assert rows["latency_d0"]["ratio"] == round(1 / 1.2, 3)


def test_merge_replaces_same_rows_and_keeps_the_others(tmp_path):
    path = tmp_path / "results.json"
    old = [
        {"row": "full", "scenario": "paper", "steps_per_s": 371},
        {"row": "latency_d5", "scenario": "paper", "period_ms": 99.0},
        {"row": "latency_d5", "scenario": "N24", "period_ms": 16.3},
    ]
    path.write_text(json.dumps({"time": "t", "rows": old}))
    latency.merge(path, [{"row": "latency_d5", "scenario": "paper", "period_ms": 14.6}])
    data = json.loads(path.read_text())
    got = {(r["scenario"], r["row"]): r for r in data["rows"]}
    assert len(data["rows"]) == 3 and data["time"] == "t"
    assert got[("paper", "latency_d5")]["period_ms"] == 14.6
    assert got[("N24", "latency_d5")]["period_ms"] == 16.3
    assert got[("paper", "full")]["steps_per_s"] == 371
