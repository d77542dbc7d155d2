"""scenario_to_toml (tomli-w) round-trips: any description, names, FMU options, hosts and
link policies come back as loads_scenario reads them."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
from bipform.agents.control.model import FmuRef
from bipform.orchestrator.spec import (
    HostPlacement,
    Placement,
    link_policy_of,
    load_scenario,
    loads_scenario,
    placement_of,
    scenario_to_toml,
)
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

SPECS = Path(__file__).resolve().parents[1] / "specs"
PAPER = load_scenario(SPECS / "paper_example.toml")
AGENT_LINKS = sorted((ln.src, ln.dst) for ln in PAPER.links if ln.src >= 1)

_text = st.text(
    st.characters(blacklist_categories=("Cs",), blacklist_characters="\x00"), max_size=40
)
_var = st.text(st.characters(min_codepoint=33, max_codepoint=0x2FF), min_size=1, max_size=12)
_host = st.from_regex(r"[A-Za-z0-9][A-Za-z0-9_.\-]{0,11}", fullmatch=True)


@st.composite
def scenarios(draw):
    followers = list(PAPER.followers)
    idx = draw(st.integers(0, len(followers) - 1))
    f = followers[idx]
    ref = FmuRef(
        path=draw(_text.filter(bool)),
        inputs=tuple(draw(st.lists(_var, min_size=f.m, max_size=f.m))),
        outputs=tuple(draw(st.lists(_var, min_size=f.p, max_size=f.p))),
        states=tuple(draw(st.lists(_var, max_size=3))),
        parameters=tuple(
            draw(st.dictionaries(_var, st.floats(-1e6, 1e6), max_size=3)).items()
        ),  # dotted, quoted, unicode names
        model="given",
        order=draw(st.none() | st.integers(1, 9)),
        u_op=draw(st.none() | st.tuples(*[st.floats(-10, 10)] * f.m)),
        max_fit_error=draw(st.floats(1e-6, 1.0)),
        identify_steps=draw(st.integers(1, 5000)),
    )
    followers[idx] = dataclasses.replace(f, fmu=ref)
    sc = dataclasses.replace(
        PAPER, description=draw(_text), followers=tuple(followers), text="", source=""
    )
    names = [g.name for g in followers]
    n_hosts = draw(st.integers(0, 3))
    host_names = draw(st.lists(_host, min_size=n_hosts, max_size=n_hosts, unique=True))
    slots = draw(st.lists(st.integers(-1, n_hosts - 1), min_size=7, max_size=7)) if n_hosts else []
    hosts = tuple(
        HostPlacement(
            name=h,
            agents=tuple(i for i in range(1, 7) if slots[i] == b),
            plants=tuple(n for n, s in zip(["leader", *names], slots) if s == b),
        )
        for b, h in enumerate(host_names)
    )
    chosen = draw(st.lists(st.sampled_from(AGENT_LINKS), unique=True, max_size=4))
    policy = {
        link: (draw(st.sampled_from(["abort", "hold-last"])), draw(st.floats(0.01, 30.0)))
        for link in chosen
    }
    return sc, Placement(hosts=hosts), policy


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(case=scenarios())
def test_scenario_to_toml_round_trips(case):
    sc, placement, policy = case
    text = scenario_to_toml(sc, placement=placement, link_policy=policy)
    again = loads_scenario(text, "dump")
    assert again.description == sc.description
    assert again.links == sc.links and again.run == sc.run
    for f, g in zip(sc.followers, again.followers, strict=True):
        assert g.name == f.name and g.fmu == f.fmu
        for key in ("A", "B", "C", "D", "x0", "delta"):
            np.testing.assert_array_equal(getattr(f, key), getattr(g, key))
    assert placement_of(again) == placement
    assert link_policy_of(again) == policy
    # and the dump of what was read is the same text: nothing is lost on a second trip
    assert scenario_to_toml(again) == text


def test_shipped_hosts_and_policies_survive_a_dump():
    for path in sorted(SPECS.glob("*.toml")):
        sc = load_scenario(path)
        again = loads_scenario(scenario_to_toml(sc), "dump")
        assert placement_of(again) == placement_of(sc), path.name
        assert link_policy_of(again) == link_policy_of(sc), path.name
