"""``bipform plot``: the paper-style figures are written for both laws."""

from __future__ import annotations

from pathlib import Path

import pytest

pytest.importorskip("matplotlib")

from bipform.orchestrator.log.plot import plot_log, plot_main  # noqa: E402
from bipform.orchestrator.log.testing import truncate_log  # noqa: E402

DATA = Path(__file__).resolve().parent / "data"

PNG = b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize(
    ("log", "kinds"),
    [
        ("paper_example_state.mcap", ["trajectories", "formation_errors", "observer_errors"]),
        (
            "paper_example_output.mcap",
            ["trajectories", "formation_errors", "observer_errors", "estimator_errors"],
        ),
    ],
)
def test_plot_log_writes_the_figures(tmp_path, log, kinds):
    paths = plot_log(DATA / log, tmp_path)
    stem = log.removesuffix(".mcap")
    assert [p.name for p in paths] == [f"{stem}_{k}.png" for k in kinds]
    for p in paths:
        data = p.read_bytes()
        assert data.startswith(PNG) and len(data) > 20_000, p


def test_truncated_and_diverging_logs_still_plot(tmp_path):
    cut = truncate_log(DATA / "paper_example_state.mcap", tmp_path / "cut.mcap", keep=0.5)
    assert len(plot_log(cut, tmp_path / "a")) == 3
    assert len(plot_log(DATA / "printed_gains_literal_forced.mcap", tmp_path / "b")) == 3


def test_plot_main(tmp_path, capsys):
    assert plot_main([str(DATA / "paper_example_state.mcap"), "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out.split()
    assert len(out) == 3 and all(Path(p).is_file() for p in out)
    assert plot_main([str(tmp_path / "missing.mcap")]) == 1
    assert capsys.readouterr().err.startswith("error: ")
    assert plot_main([]) == 2
