"""Moved: the Zenoh transport is the package :mod:`bipform.orchestrator.transports.zenoh`
(one module per job). This alias keeps ``from ...zenoh_transport import ZenohTransport``
working for code written before the split; new code imports from the package."""

from .zenoh import ZenohTransport, free_port

__all__ = ["ZenohTransport", "free_port"]
