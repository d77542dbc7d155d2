"""The run's counts: what every receiver accepted and rejected, links held, faults injected.

:class:`StatsBook` keeps what the agent processes report in their STATS messages (answers
to CONTROL stats) and builds the dict :meth:`ZenohTransport.stats` returns: accepted /
rejected counts by reason of the orchestrator and of every agent, summed and per agent; the
links with an agent-side policy (held count and steps per link j -> i, and ``held`` in all)
and what fault injection did (``inject``), when either is in use.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from ....agents.control.laws import AgentConfig
from ....agents.peer.keys import RunKeys

__all__ = ["StatsBook"]


class StatsBook:
    """The STATS reports of one run's agent processes."""

    def __init__(self) -> None:
        self.agents: dict[str, Any] = {}  # agent -> verifier counts
        self.processes: dict[str, Any] = {}  # process (first agent) -> its own counts
        self.links: dict[int, dict[int, Any]] = {}  # agent i -> in-link j -> its report
        self.inject: dict[str, Any] = {}  # process (first agent) -> counts
        self.direct_from: dict[str, int] = {}  # process (first agent) -> step
        self.forged_replies: dict[str, int] = {}  # process (first agent) -> forged CONFIGs
        self.seen: set[int] = set()  # agents reported since the last round began
        self.round_k = -1  # the step of the last round

    def begin(self, k: int) -> None:
        """A stats round at step k begins: nobody has reported yet."""
        self.seen = set()
        self.round_k = k

    def record(self, i: int, obj: dict[str, Any]) -> None:
        """The verified STATS object of the process whose first agent is ``i``."""
        for a, counts in obj.get("agents", {}).items():
            self.agents[str(a)] = counts
        self.processes[str(i)] = obj.get("process")
        self.seen.update(int(a) for a in obj.get("agents", {}))
        links = obj.get("links")
        if isinstance(links, dict):
            for a, per in links.items():
                if isinstance(per, dict):
                    self.links[int(a)] = {int(j): r for j, r in per.items()}
        if isinstance(obj.get("inject"), dict):
            self.inject[str(i)] = obj["inject"]
        if isinstance(obj.get("direct_from"), int):
            self.direct_from[str(i)] = obj["direct_from"]
        if isinstance(obj.get("forged_replies"), int):
            self.forged_replies[str(i)] = obj["forged_replies"]

    def totals(self, own: dict[str, Any]) -> tuple[int, int, dict[str, int]]:
        """accepted, repeats and rejected-by-reason over ``own`` and every report."""
        receivers = [own, *self.agents.values(), *[p for p in self.processes.values() if p]]
        accepted = 0
        repeats = 0
        rejected: dict[str, int] = {}
        for c in receivers:
            accepted += int(c.get("accepted", 0))
            repeats += int(c.get("repeats", 0))
            for reason, n in c.get("rejected", {}).items():
                rejected[reason] = rejected.get(reason, 0) + int(n)
        return accepted, repeats, rejected

    def link_stats(self, configs: Sequence[AgentConfig], keys: RunKeys) -> dict[str, Any]:
        """Every agent link with a policy: what it is and, from the agents' STATS, how many
        steps (which, and the step of the eta_j used instead) it held."""
        out: dict[str, Any] = {}
        for cfg in configs:
            rep = self.links.get(cfg.i, {})
            for j, policy, t in cfg.link_policy:
                got = rep.get(j)
                r: dict[str, Any] = got if isinstance(got, dict) else {}
                steps = [int(k) for k in r.get("steps", [])]
                out[f"{j}->{cfg.i}"] = {
                    "from": j,
                    "to": cfg.i,
                    "key": keys.eta(j),
                    "on_timeout": policy,
                    "timeout": t,
                    "held": int(r.get("held", len(steps))),
                    "steps": steps,
                    "used": [int(k) for k in r.get("used", [])],
                    "reported": j in rep,
                }
        return out
