"""Real Zenoh on loopback, in this process: a router on a free port and client sessions."""

from __future__ import annotations

import threading
import time
import uuid
from collections.abc import Callable, Iterator
from typing import TypeVar

import pytest

from launcher.run_cmd import free_port
from protocol.bus import Bus
from protocol.codec import encode
from protocol.config import BusOptions
from protocol.messages import Message

T = TypeVar("T")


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


def known_to_router(endpoint: str, fleet: str, key: str, token: bool = False, timeout_s: float = 10.0) -> None:
    """Wait (bounded) until the router knows of a queryable (or, with token, a liveliness token) on
    key that another session declared a moment ago, so that a get from any session from now on
    finds it: one that reaches the router before the declaration finds nothing and ends at once
    with no reply. A probe session of its own sees the declaration only through the router."""
    with client(endpoint, fleet, "tool", "probe") as probe:
        if not token:
            assert probe.wait_queryable(key, timeout_s), f"the router never knew of a queryable on {key}"
            return
        eventually(
            lambda: any(r.ok is not None for r in probe.session.liveliness().get(key, timeout=1.0)),
            f"the liveliness token {key}",
            timeout_s,
        )


def eventually(get: Callable[[], T], what: str, timeout_s: float = 10.0) -> T:
    """Call get until it returns something true, with a pause between calls (each asks the bus
    afresh): what it returned. The test fails naming `what` if that takes longer than timeout_s."""
    deadline = time.monotonic() + timeout_s
    while not (got := get()):
        assert time.monotonic() < deadline, f"{what}: not within {timeout_s:g} s"
        threading.Event().wait(0.01)
    return got
