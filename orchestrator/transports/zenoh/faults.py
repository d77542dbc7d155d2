"""What the run does when links fail: link policies and fault injection, as the orchestrator
hands them out.

Link policies (``link_policy``, from the scenario's ``graph.on_timeout`` / ``link_timeout`` /
``[[graph.link_policy]]``) go into the agents' configurations (``AgentConfig.link_policy``,
specs/protocol.md 10.1); every link timeout must be shorter than the step timeout (the
orchestrator's own wait for u_i(k) always aborts the run). Fault injection
(:class:`~bipform.agents.peer.faults.InjectSpec`) is this process's (``inject``) and the agent
processes' (``agent_inject``: one text, or one per agent with key 0 for every agent not
named); agents sharing a process must share a spec.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import replace

from ....agents.control.laws import AgentConfig
from ....agents.peer.faults import InjectSpec
from ....errors import BipformError

__all__ = [
    "AgentInject",
    "check_link_timeouts",
    "inject_of",
    "own_inject",
    "parse_agent_inject",
    "with_link_policy",
]

#: ``agent_inject`` after :func:`parse_agent_inject`: off, one text, or one text per agent
AgentInject = dict[int, str] | str | None


def own_inject(inject: InjectSpec | str | None) -> InjectSpec | None:
    """The orchestrator's own injection (r, MEAS and CONTROL puts); ValueError for stop=K."""
    spec = InjectSpec.parse(inject) if isinstance(inject, str) else inject
    if spec is not None and spec.stop is not None:
        raise ValueError("inject: stop=K is for agent processes (agent_inject)")
    return spec


def parse_agent_inject(agent_inject: str | Mapping[int, str] | None) -> AgentInject:
    """Check every text now (ValueError here, not in the agent); keys to int."""
    if isinstance(agent_inject, Mapping):
        out = {int(i): t for i, t in agent_inject.items()}
        for t in out.values():
            InjectSpec.parse(t, source="agent_inject")
        return out
    InjectSpec.parse(agent_inject, source="agent_inject")
    return agent_inject


def inject_of(agent_inject: AgentInject, group: tuple[int, ...]) -> str | None:
    """The injection text of the agent process hosting ``group`` (None: off)."""
    ai = agent_inject
    if ai is None or isinstance(ai, str):
        return ai
    texts = {ai[i] if i in ai else ai.get(0) for i in group} - {None}
    if len(texts) > 1:
        raise BipformError(
            f"agent_inject: agents {', '.join(map(str, group))} share a process but have "
            "different injection specs"
        )
    return texts.pop() if texts else None


def with_link_policy(
    configs: tuple[AgentConfig, ...],
    policy: Mapping[tuple[int, int], tuple[str, float]],
    run_id: str,
) -> tuple[AgentConfig, ...]:
    """``configs`` with ``{(j, i): (on_timeout, timeout s)}`` in their ``link_policy``;
    BipformError for a link the run does not have."""
    by_agent = {c.i: c for c in configs}
    for j, i in policy:
        c = by_agent.get(i)
        if c is None or j == 0 or j not in c.neighbours:
            raise BipformError(f"link_policy: run {run_id} has no agent link {j} -> {i}")
    return tuple(
        replace(
            c,
            link_policy=tuple((j, *policy[(j, c.i)]) for j in c.neighbours if (j, c.i) in policy),
        )
        for c in configs
    )


def check_link_timeouts(configs: tuple[AgentConfig, ...], timeout: float) -> None:
    """BipformError unless every link timeout is shorter than the step timeout."""
    for cfg in configs:
        for j, policy, t in cfg.link_policy:
            if t >= timeout:
                raise BipformError(
                    f"link {j} -> {cfg.i}: link timeout {t:g} s ({policy}) must be shorter "
                    f"than the step timeout {timeout:g} s (the orchestrator's wait "
                    "for u(k) would end the run first)"
                )
