"""Byte-level buses: one interface (:class:`Bus`), an in-memory and a Zenoh implementation.

``ZenohBus`` is imported lazily (``from protocol.bus.zenoh_bus import ZenohBus``) so
that code using only the in-process bus does not load Zenoh.
"""

from protocol.bus.base import (
    Bus,
    BusError,
    BusTimeoutError,
    Declaration,
    PendingReply,
    RemoteError,
    ReplyCache,
    RequestCancelledError,
)
from protocol.bus.faults import FaultSettings, FaultyBus
from protocol.bus.inprocess import InProcessBus, InProcessNetwork

__all__ = [
    "Bus",
    "BusError",
    "BusTimeoutError",
    "Declaration",
    "FaultSettings",
    "FaultyBus",
    "InProcessBus",
    "InProcessNetwork",
    "PendingReply",
    "RemoteError",
    "ReplyCache",
    "RequestCancelledError",
]
