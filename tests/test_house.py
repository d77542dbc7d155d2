"""The house rules: one error tree, exit statuses by type, ``--debug`` everywhere, given gains
checked before use."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from bipform.agents.control.design import DesignError, design
from bipform.agents.control.graph import GraphError
from bipform.fmus.builder import FmuBuildError
from bipform.orchestrator.cli import EXIT_CODES, exit_code, main
from bipform.orchestrator.spec import SpecError, load_scenario

from bipform import errors

SPECS = Path(__file__).resolve().parents[1] / "specs"


@pytest.mark.parametrize(
    "cls, builtin",
    [
        (SpecError, ValueError),
        (GraphError, ValueError),
        (DesignError, ValueError),
        (FmuBuildError, RuntimeError),
        (errors.UsageError, ValueError),
        (errors.TransportTimeout, TimeoutError),
        (errors.PeerError, RuntimeError),
        (errors.ProtocolError, ValueError),
        (errors.ParticipantError, RuntimeError),
    ],
)
def test_every_error_is_a_bipform_error_and_its_builtin(cls, builtin):
    assert issubclass(cls, errors.BipformError) and issubclass(cls, builtin)


def test_exit_codes_by_type():
    assert exit_code(errors.UsageError("x")) == 2
    assert exit_code(GraphError("x")) == 1 and exit_code(FileNotFoundError("x")) == 1
    assert exit_code(ValueError("a bug, not an input error")) is None
    assert EXIT_CODES[0][0] is errors.UsageError  # first match wins: usage before the base


def test_cli_spec_error_is_exit_1_with_one_line(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text((SPECS / "paper_example.toml").read_text().replace("[leader]", "[leaderx]", 1))
    assert main(["design", str(bad)]) == 1
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "bad.toml" in err and "Traceback" not in err


@pytest.mark.parametrize("sub", [["verify"], ["plot"], ["fmus", "inspect"]])
def test_debug_reaches_delegated_subcommands(sub, tmp_path, capsys):
    missing = str(tmp_path / "missing.file")
    assert main([*sub, missing]) == 1
    assert "Traceback" not in capsys.readouterr().err
    # a parser that did not take --debug would exit 2 (usage); with it, the subcommand shows
    # the traceback (printed, or the error raised on) and fails as without it
    for argv in (["--debug", *sub, missing], [*sub, missing, "--debug"]):
        try:
            code = main(argv)
        except errors.BipformError:
            code = 1
        else:
            assert "Traceback" in capsys.readouterr().err
        assert code == 1


def test_given_gains_of_the_wrong_shape_are_named_before_use():
    sc = load_scenario(SPECS / "paper_example.toml")
    f = sc.followers[2]
    for name, bad in [
        ("K1", np.zeros((f.m, f.n + 1))),
        ("K2", np.zeros(3)),
        ("K3", np.zeros((5, 5))),
    ]:
        followers = list(sc.followers)
        followers[2] = dataclasses.replace(f, **{name: bad})
        with pytest.raises(DesignError, match=rf"followers\[2\]\.{name} \({f.name}\): expected"):
            design(dataclasses.replace(sc, followers=tuple(followers)))
    # the right shapes are used as given
    ok = design(sc)
    followers = list(sc.followers)
    followers[2] = dataclasses.replace(f, K1=ok.agents[2].K1)
    again = design(dataclasses.replace(sc, followers=tuple(followers)))
    assert np.array_equal(again.agents[2].K1, ok.agents[2].K1)
