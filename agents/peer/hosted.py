"""One agent hosted by a peer process: its controller, checkers, buffers and link timers.

:class:`Hosted` is the per-agent state of the step machine of
:class:`bipform.agents.peer.runtime.PeerProcess` (MEAS(k) -> U(k), ETA(k) of every
in-neighbour -> ETA(k+1)) and the bookkeeping of its link policies (specs/protocol.md
section 10): an in-link j with a timeout starts its timer when U(k) is put; past it, "abort"
fails the agent and "hold-last" observes with the last eta_j used (counted per link).
No Zenoh here: the process declares the publishers and hands them in.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..control.laws import AgentConfig, AgentController
from .wire import FloatEncoder, FloatStream, Kind, Verifier

__all__ = ["Hosted", "meas_stream"]


def meas_stream(v: Verifier, cfg: AgentConfig) -> FloatStream:
    """Agent ``cfg.i``'s MEAS checker: x_i(k) (law 16), or y_i(k-1) and none at k = 0 (law 50)."""
    if cfg.law == "state":
        return v.float_stream(Kind.MEAS, 0, cfg.i, int(cfg.K1.shape[1]))
    p = 0 if cfg.C is None else int(cfg.C.shape[0])

    def n_floats(k: int) -> int:
        return 0 if k == 0 else p

    return v.float_stream(Kind.MEAS, 0, cfg.i, p, n_floats=n_floats)


@dataclass
class Hosted:
    """One hosted agent: its keys, configuration, controller and verifier."""

    cfg: AgentConfig
    ctl: AgentController
    verifier: Verifier
    pub_eta: Any
    pub_u: Any
    neighbours: tuple[int, ...]
    join_need: frozenset[int]
    # the step path's checkers and encoders (agents/peer/wire.py FloatStream / FloatEncoder)
    eta_in: dict[int, FloatStream]
    meas_in: FloatStream
    u_out: FloatEncoder
    eta_out: FloatEncoder
    meas: dict[int, np.ndarray | None] = field(default_factory=dict)
    etas: dict[int, dict[int, np.ndarray]] = field(default_factory=dict)
    u_sent: bool = False
    ready_sent: bool = False
    beat_mark: int = 0  # k + u_sent (U puts) at the last beat: unchanged -> BEAT due
    # link policies (specs/protocol.md section 10): j -> (on_timeout, timeout s)
    timeouts: dict[int, tuple[str, float]] = field(default_factory=dict)
    wait_since: float | None = None  # when U(k) was put with eta_j(k) of a timed link missing
    expired: set[int] = field(default_factory=set)  # hold-last links past their timeout at k
    last: dict[int, tuple[int, np.ndarray]] = field(default_factory=dict)  # hold-last: k', eta_j
    held: dict[int, list[tuple[int, int]]] = field(default_factory=dict)  # j -> [(k, k')]

    @property
    def i(self) -> int:
        return self.cfg.i

    # -- link policies -----------------------------------------------------------------------
    def with_held(
        self, k: int, have: dict[int, np.ndarray]
    ) -> tuple[dict[int, np.ndarray] | None, list[tuple[int, int]]]:
        """The states of step k with the last eta_j of every expired hold-last link j whose
        eta_j(k) is missing, and the (j, k') held; None while another in-link is awaited.
        The held links are counted (:attr:`held`)."""
        states = dict(have)
        held: list[tuple[int, int]] = []
        for j in self.neighbours:
            if j in states:
                continue
            if j not in self.expired or j not in self.last:
                return None, []
            kp, states[j] = self.last[j]
            held.append((j, kp))
        for j, kp in held:
            self.held.setdefault(j, []).append((k, kp))
        return states, held

    def observed(self, k: int, genuine: dict[int, np.ndarray]) -> None:
        """eta(k+1) is computed: remember the genuine eta_j(k) of hold-last links, stop the
        timers of step k."""
        for j, (policy, _) in self.timeouts.items():
            if policy == "hold-last" and j in genuine:
                self.last[j] = (k, genuine[j])
        self.wait_since = None
        self.expired.clear()

    def link_deadline(self) -> float | None:
        """When the earliest running link timer of step k runs out (None: none runs)."""
        if self.wait_since is None:
            return None
        best: float | None = None
        have = self.etas.get(self.ctl.k, {})
        for j, (_, t) in self.timeouts.items():
            if j in have or j in self.expired:
                continue
            due = self.wait_since + t
            if best is None or due < best:
                best = due
        return best

    def run_out(self, now: float) -> list[tuple[int, str, float]]:
        """(j, on_timeout, timeout) of every in-link whose timer ran out by ``now`` and that
        is not expired yet (the caller acts on it, then adds j to :attr:`expired`)."""
        if self.wait_since is None:
            return []
        have = self.etas.get(self.ctl.k, {})
        return [
            (j, policy, t)
            for j, (policy, t) in self.timeouts.items()
            if not (j in have or j in self.expired or now < self.wait_since + t)
        ]

    def link_report(self) -> dict[str, Any]:
        """STATS ``links`` of this agent: per in-link with a timeout, the steps held."""
        return {
            str(j): {
                "held": len(self.held.get(j, ())),
                "steps": [k for k, _ in self.held.get(j, ())],
                "used": [kp for _, kp in self.held.get(j, ())],
            }
            for j in self.timeouts
        }
