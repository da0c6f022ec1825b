"""The Bus wrapper over real Zenoh: latest-only subscriptions, drop counters, liveliness."""

from __future__ import annotations

import threading

import pytest

from protocol.messages import AgentState, WorldState
from tests.integration.conftest import client

pytestmark = pytest.mark.timeout(60)


def test_a_slow_handler_of_a_latest_only_subscription_gets_the_newest_state_and_skips_the_rest(router, fleet):
    seen: list[int] = []
    release, done = threading.Event(), threading.Event()
    with client(router, fleet) as sub, client(router, fleet) as pub:

        def slow(_k: str, ws: WorldState) -> None:
            seen.append(ws.tick)
            release.wait(10)  # the first sample blocks the worker while the rest arrive
            if ws.tick == 49:
                done.set()

        sub.subscribe_latest(sub.keys.state, WorldState, slow)
        p = pub.publisher(pub.keys.state)
        assert pub.wait_matching(p, 10)
        for t in range(50):
            pub.put(pub.keys.state, WorldState(t * 0.02, t, (AgentState(0, (0.0, 0.0), (0.0, 0.0)),)))
        release.set()
        assert done.wait(10)  # the newest sample is handled ...
        # ... and every earlier one was either handled or counted as overtaken (they arrive in order)
        assert seen[-1] == 49 and seen == sorted(seen)
        assert sub.skipped[sub.keys.state] > 0 and len(seen) + sub.skipped[sub.keys.state] == 50


def test_liveliness_tokens_are_seen_and_their_loss_too(router, fleet):
    events: list[tuple[str, str, bool]] = []
    changed = threading.Condition()
    with client(router, fleet) as watcher:

        def on(role: str, ident: str, alive: bool) -> None:
            with changed:
                events.append((role, ident, alive))
                changed.notify_all()

        watcher.watch_alive(on)
        f = client(router, fleet, "follower", 3)
        with changed:
            assert changed.wait_for(lambda: ("follower", "3", True) in events, timeout=10)
        f.close()
        with changed:
            assert changed.wait_for(lambda: ("follower", "3", False) in events, timeout=10)
