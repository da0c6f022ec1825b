"""Real Zenoh on loopback, in this process: a router on a free port and client sessions."""

from __future__ import annotations

import uuid
from collections.abc import Iterator

import pytest

from launcher.run_cmd import free_port
from protocol.bus import Bus
from protocol.codec import encode
from protocol.config import BusOptions
from protocol.messages import Message


@pytest.fixture
def router() -> Iterator[str]:
    ep = f"tcp/127.0.0.1:{free_port()}"
    bus = Bus(BusOptions(listen=(ep,), mode="router"), "router")
    try:
        yield ep
    finally:
        bus.close()


@pytest.fixture
def fleet() -> str:
    return "t" + uuid.uuid4().hex[:8]


def client(endpoint: str, fleet: str, role: str = "tool", ident: int | str = 0) -> Bus:
    """A session as `role` (a stand-in for that process: its liveliness token is declared at once)."""
    bus = Bus(BusOptions(connect=(endpoint,), fleet=fleet, connect_timeout_s=10.0), role, ident)
    bus.mark_ready()
    return bus


def put_blocking(bus: Bus, key: str, msg: Message | bytes) -> None:
    """A test's one-off put that blocks rather than drops for a slow receiver, whatever the message
    (Bus.put lets a stream's message, a command or a state, be dropped: the next one follows)."""
    bus.session.put(key, msg if isinstance(msg, bytes) else encode(msg), congestion_control=bus.zenoh.CongestionControl.BLOCK)
