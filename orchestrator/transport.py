"""How the master talks to the controllers: one small interface, several transports.

The master does not know what carries the messages. Per step k it calls
``exchange(k, r, meas)`` with the leader state r(k) (node 0's "observer state") and each
agent's measurement (x_i(k) for law (16), y_i(k-1) for law (50), None at k = 0), and gets back
each agent's u_i(k) with the eta_i(k) (and xhat_i(k)) it used. Inside, the agents exchange
eta_j(k) on their signed links and advance to eta_i(k+1).

Call order: ``start(setup)`` -> ``exchange(0, ...)`` -> ``exchange(1, ...)`` ... -> ``close()``
(``close`` is always called, also after an error). A transport may offer ``fail(reason)``:
the master calls it before ``close`` when the run failed outside the transport (a plant, an
observer, Ctrl-C), so the controllers are aborted with the reason.

:class:`LocalTransport` runs every :class:`~bipform.agents.control.laws.AgentController` in this
process: fast, for unit tests and ``--transport local``. The Zenoh transport (separate peers)
is :mod:`bipform.orchestrator.transports.zenoh`.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from ..agents.control.laws import AgentConfig, AgentController

__all__ = ["RunSetup", "AgentReply", "ControllerTransport", "LocalTransport"]


@dataclass(frozen=True)
class RunSetup:
    """What a transport needs to start a run's controllers."""

    run_id: str
    configs: tuple[AgentConfig, ...]
    secret: bytes = b""
    timeout: float = 10.0
    options: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class AgentReply:
    u: np.ndarray
    eta: np.ndarray
    xhat: np.ndarray | None


class ControllerTransport(Protocol):
    name: str

    def start(self, setup: RunSetup) -> None: ...

    def exchange(
        self,
        k: int,
        r: np.ndarray,
        meas: Sequence[np.ndarray | None],
        meanwhile: Callable[[], None] | None = None,
    ) -> Sequence[AgentReply]:
        """u_i(k), eta_i(k) (, xhat_i(k)) of every controller, in configuration order.

        ``meanwhile`` is called once, after step k's messages are out and before the replies
        are awaited (a transport that does not wait calls it first); what it raises
        propagates.
        """
        ...

    def stats(self) -> dict[str, Any]: ...

    def close(self) -> None: ...


class LocalTransport:
    """All controllers in this process; the eta exchange is a list lookup."""

    name = "local"

    def __init__(self) -> None:
        self._ctls: list[AgentController] = []
        self._steps = 0

    def start(self, setup: RunSetup) -> None:
        self._ctls = [AgentController(c) for c in setup.configs]

    def exchange(
        self,
        k: int,
        r: np.ndarray,
        meas: Sequence[np.ndarray | None],
        meanwhile: Callable[[], None] | None = None,
    ) -> list[AgentReply]:
        if meanwhile is not None:
            meanwhile()
        replies = []
        for ctl, mi in zip(self._ctls, meas):
            u = ctl.control(k, mi)
            replies.append(
                AgentReply(u.copy(), ctl.eta.copy(), None if ctl.xhat is None else ctl.xhat.copy())
            )
        etas = {0: r}
        for c, rep in zip(self._ctls, replies):
            etas[c.cfg.i] = rep.eta
        for ctl in self._ctls:
            ctl.observe(k, etas)
        self._steps += 1
        return replies

    def stats(self) -> dict[str, Any]:
        return {"transport": self.name, "steps": self._steps, "rejected": {}, "accepted": 0}

    def fail(self, reason: str) -> None:
        """Nothing to abort: the controllers live in this process."""

    def close(self) -> None:
        self._ctls = []
