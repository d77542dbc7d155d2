"""The project's exceptions: one tree rooted at :class:`BipformError`.

Every error bipform raises on purpose derives from BipformError and from the builtin that
fits, so ``except ValueError`` keeps working for callers that do not know the tree:

=======================  ======================  ==============================================
class                    also a                  raised by
=======================  ======================  ==============================================
UsageError               ValueError              the command lines (bad flags): exit status 2
SpecError                ValueError              orchestrator/spec.py (a scenario file)
GraphError               ValueError              agents/control/graph.py (a signed graph)
DesignError              ValueError              agents/control/design.py (gains, certificate)
IdentificationError      ValueError              agents/control/identify.py
CertificateError         ValueError              orchestrator/master.py (a failed certificate)
LogError                 ValueError              orchestrator/log (an unreadable MCAP log)
ThirdPartyFmuError       ValueError              orchestrator/plants/thirdparty.py
FmuBuildError            RuntimeError            fmus/builder.py (compiling an FMU)
TransportTimeout         TimeoutError            a lock-step barrier or a join timed out
PeerError                RuntimeError            a controller peer failed
ProtocolError            ValueError              another protocol version, an unusable message
ParticipantError         RuntimeError            an FMU failed at a step
=======================  ======================  ==============================================

The CLI maps them to exit statuses by type (:data:`bipform.orchestrator.cli.EXIT_CODES`):
UsageError 2, any other BipformError (and OSError) 1; anything else is an internal error
(exit 1, a traceback with ``--debug``).
"""

from __future__ import annotations

__all__ = [
    "BipformError",
    "UsageError",
    "TransportTimeout",
    "PeerError",
    "ProtocolError",
    "ParticipantError",
]


class BipformError(Exception):
    """Base of every error bipform raises on purpose (the CLI prints ``error: <message>``)."""


class UsageError(BipformError, ValueError):
    """A command line asks for something that cannot be (exit status 2)."""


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
