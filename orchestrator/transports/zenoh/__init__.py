"""The Zenoh controller transport, in parts with one job each (see :mod:`.transport`)."""

from .session import free_port
from .transport import ZenohTransport

__all__ = ["ZenohTransport", "free_port"]
