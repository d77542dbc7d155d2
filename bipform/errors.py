"""The project's exceptions: one base, a few subclasses that also subclass builtins."""

from __future__ import annotations

__all__ = [
    "BipformError",
    "TransportTimeout",
    "PeerError",
    "ProtocolError",
    "ParticipantError",
]


class BipformError(Exception):
    """Base of every error bipform raises on purpose (the CLI prints ``error: <message>``)."""


class TransportTimeout(BipformError, TimeoutError):
    """A lock-step barrier timed out; the message names the agent, the link and the step."""

    def __init__(
        self,
        message: str,
        *,
        agent: int | None = None,
        step: int | None = None,
        link: str | None = None,
    ) -> None:
        super().__init__(message)
        self.agent = agent
        self.step = step
        self.link = link


class PeerError(BipformError, RuntimeError):
    """A controller peer failed (process died, bad configuration, error reported)."""


class ProtocolError(BipformError, ValueError):
    """A peer speaks another protocol version or sent an unusable message."""


class ParticipantError(BipformError, RuntimeError):
    """A co-simulation participant (an FMU) failed at a step; names it and the step."""

    def __init__(
        self, message: str, *, participant: str | None = None, step: int | None = None
    ) -> None:
        super().__init__(message)
        self.participant = participant
        self.step = step
