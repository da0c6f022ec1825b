"""The Bus wrapper over real Zenoh: latest-only subscriptions, drop counters, liveliness."""

from __future__ import annotations

import logging
import os
import threading
import time
from collections.abc import Callable

import pytest

from launcher.health_cmd import collect
from protocol.bus import ASK_JOIN_S, CLOSE_TIMEOUT_S, JOIN_BUDGET_S, LOG_BURST, Bus
from protocol.config import BusOptions
from protocol.messages import AgentState, WorldEvent, WorldState
from tests.integration.conftest import client, eventually, known_to_router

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


def test_a_handler_that_hangs_neither_stalls_the_publisher_nor_other_receivers_nor_loses_what_waits(router, fleet):
    """A handler that hangs must not cost messages: Zenoh feeds a callback through a channel of 256
    samples, and once it is full the router's queue towards the process fills and the router cuts
    the link, losing what it held. The bus's dispatcher queue takes them instead (MAX_BACKLOG)."""
    n = 3000
    release, all_in = threading.Event(), threading.Event()
    got: list[int] = []
    other: list[int] = []
    handled = threading.Condition()
    with client(router, fleet) as stuck, client(router, fleet) as fine, client(router, fleet) as pub:

        def hang(_k: str, ev: WorldEvent) -> None:
            release.wait(30)
            with handled:
                got.append(int(ev.t))
                handled.notify_all()

        def keep(_k: str, ev: WorldEvent) -> None:
            other.append(int(ev.t))
            if len(other) == n:
                all_in.set()

        stuck.subscribe(stuck.keys.events, WorldEvent, hang)
        fine.subscribe(fine.keys.events, WorldEvent, keep)
        # a publisher's match proves one subscriber known, not both: each receiver declares a mark
        # after its subscriber, and the router knows the subscriber once it knows the mark
        for name, b in (("stuck", stuck), ("fine", fine)):
            b.queryable(f"{b.keys.fleet}/test-mark-{name}", lambda q: q.drop())
            assert pub.wait_queryable(f"{b.keys.fleet}/test-mark-{name}", 10.0)
        p = pub.publisher(pub.keys.events)
        assert pub.wait_matching(p, 10)
        filler = "x" * 2000  # 6 MB in all: far more than the link's queues hold
        for i in range(n):
            pub.put(pub.keys.events, WorldEvent(float(i), "info", (), filler))
        assert all_in.wait(20), f"the other receiver got {len(other)} of {n} while one handler hung"
        assert other == list(range(n))
        release.set()  # the hung process then handles everything that waited, in order
        with handled:
            assert handled.wait_for(lambda: len(got) == n, timeout=20), f"{len(got)} of {n} handled"
        assert got == list(range(n)) and not stuck.dropped


def test_a_bus_whose_handlers_hang_still_closes_within_its_budget(router, fleet):
    # four latest-only handlers stuck at once: each used to get 2 s to end (8 s here, more than a
    # role's exit watchdog allows); together they get JOIN_BUDGET_S, the session CLOSE_TIMEOUT_S
    release = threading.Event()
    entered = threading.Semaphore(0)
    with client(router, fleet) as pub:
        sub = client(router, fleet)
        keys = [f"{sub.keys.fleet}/test-hang/{k}" for k in range(4)]

        def stuck(_k: str, _ws: WorldState) -> None:
            entered.release()
            release.wait(30)

        try:
            for key in keys:
                sub.subscribe_latest(key, WorldState, stuck)
            for key in keys:
                p = pub.publisher(key)
                assert pub.wait_matching(p, 10)
                pub.put(key, WorldState(0.0, 0, (AgentState(0, (0.0, 0.0), (0.0, 0.0)),)))
            assert all(entered.acquire(timeout=10) for _ in keys)  # every handler is stuck now
            t0 = time.monotonic()
            sub.close()
            took = time.monotonic() - t0
        finally:
            release.set()
            sub.close()
    assert took <= JOIN_BUDGET_S + CLOSE_TIMEOUT_S + 1.0, f"close took {took:.1f} s"


def test_a_get_still_out_when_the_bus_closes_has_ended_when_close_returns(router, fleet):
    # a replier that never answers keeps the get out for its whole timeout; close ends the session,
    # and with it the get, and waits for the asking thread (so it is not left inside Zenoh's code
    # while the interpreter exits)
    held, asked = [], threading.Event()
    with client(router, fleet) as replier:

        def keep(query) -> None:
            held.append(query)
            asked.set()

        key = f"{replier.keys.fleet}/test-slow"
        replier.queryable(key, keep)
        bus = client(router, fleet)
        assert bus.wait_queryable(key, 10.0)
        real_get = bus.get_one

        def slow_get(*args, **kwargs):  # the get's thread takes a while to leave Zenoh's code
            try:
                return real_get(*args, **kwargs)
            finally:
                threading.Event().wait(0.5)

        bus.get_one = slow_get  # type: ignore[method-assign]
        try:
            th = bus.ask(key, WorldState, lambda _m: None, timeout_s=30.0)
            assert th is not None and asked.wait(10)
            assert bus.ask(key, WorldState, lambda _m: None) is None  # one at a time per key
            bus.close()
            assert not th.is_alive()
            assert bus.ask(key, WorldState, lambda _m: None) is None  # and none once closing
        finally:
            bus.close()
            for q in held:
                q.drop()


def test_the_threads_of_gets_still_out_share_one_wait_on_close(router, fleet):
    # four gets out on four keys whose threads each take 5 s to leave after the session ends: close
    # waits ASK_JOIN_S for them together (before, ASK_JOIN_S each: 4 s), then leaves them (daemons)
    held, asked = [], threading.Semaphore(0)
    release = threading.Event()
    with client(router, fleet) as replier:

        def keep(query) -> None:
            held.append(query)
            asked.release()

        keys = [f"{replier.keys.fleet}/test-slow-{k}" for k in range(4)]
        for key in keys:
            replier.queryable(key, keep)
        bus = client(router, fleet)
        assert all(bus.wait_queryable(k, 10.0) for k in keys)
        real_get = bus.get_one

        def slow_get(*args, **kwargs):
            try:
                return real_get(*args, **kwargs)
            finally:
                release.wait(5.0)

        bus.get_one = slow_get  # type: ignore[method-assign]
        try:
            threads = [bus.ask(key, WorldState, lambda _m: None, timeout_s=30.0) for key in keys]
            assert all(th is not None for th in threads)
            assert all(asked.acquire(timeout=10) for _ in keys)  # every get is out
            t0 = time.monotonic()
            bus.close()
            took = time.monotonic() - t0
            assert any(th is not None and th.is_alive() for th in threads)  # left behind after the budget
        finally:
            release.set()
            bus.close()
            for q in held:
                q.drop()
    assert took < ASK_JOIN_S + 2.0, f"close took {took:.1f} s with four slow gets out"


def test_wait_queryable_says_when_a_get_would_find_a_queryable_declared_elsewhere(router, fleet):
    with client(router, fleet) as replier, client(router, fleet) as asker:
        key = f"{replier.keys.fleet}/test-q"
        t0 = time.monotonic()
        assert not asker.wait_queryable(key, 0.3)  # none yet: False, after the bounded wait
        assert time.monotonic() - t0 >= 0.3
        replier.queryable(key, lambda q: (q.reply_err(b"here"), q.drop()))
        assert asker.wait_queryable(key, 10.0)
        replies = list(asker.session.get(key, timeout=5.0))
        assert len(replies) == 1 and replies[0].err.payload.to_bytes() == b"here"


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


def test_a_second_world_leader_or_follower_of_the_same_id_in_a_fleet_is_refused_and_one_after_the_first_is_not(router, fleet, monkeypatch):
    import protocol.bus as bus_module

    monkeypatch.setattr(bus_module, "DUPLICATE_WAIT_S", 0.5)

    def second(role: str, ident: int = 0) -> None:
        with Bus(BusOptions(connect=(router,), fleet=fleet, connect_timeout_s=10.0), role, ident) as b:
            b.refuse_duplicate()

    with client(router, fleet, "leader") as first:
        known_to_router(router, fleet, first.keys.health("leader", 0))  # its Health, declared a moment ago
        already = f"a leader is already running on fleet '{fleet}'.*stop it first, or start this one with another --fleet"
        with pytest.raises(ValueError, match=already):
            second("leader")
        with client(router, fleet, "follower", 2) as f2:
            known_to_router(router, fleet, f2.keys.health("follower", 2))
            with pytest.raises(ValueError, match="follower 2 is already running"):
                second("follower", 2)
        second("follower", 3)  # another id is another robot
        with client(router, fleet, "planner"):
            second("planner")  # more than one planner or recorder may serve a fleet
    second("leader")  # the first one has gone, its token with it


@pytest.mark.parametrize("trial", range(4))
def test_of_two_leaders_started_at_the_same_moment_exactly_one_keeps_the_role(router, fleet, trial):
    # both open their bus, then check at once (a barrier): neither has a liveliness token yet, so
    # only the claims in their Health decide
    opts = BusOptions(connect=(router,), fleet=fleet, connect_timeout_s=10.0)
    buses = [Bus(opts, "leader"), Bus(opts, "leader")]
    at_once = threading.Barrier(2, timeout=10)
    outcome: dict[int, str] = {}

    def check(i: int) -> None:
        at_once.wait()
        try:
            buses[i].refuse_duplicate()
            outcome[i] = "kept"
        except ValueError as e:
            outcome[i] = str(e)

    threads = [threading.Thread(target=check, args=(i,)) for i in range(2)]
    try:
        for th in threads:
            th.start()
        for th in threads:
            th.join(timeout=20)
        assert len(outcome) == 2, "a check did not end"
        kept = [i for i, o in outcome.items() if o == "kept"]
        assert len(kept) == 1, outcome
        refused = outcome[1 - kept[0]]
        assert f"on fleet '{fleet}'" in refused and "stop it first" in refused
        assert buses[kept[0]].health().claim == "held" and buses[1 - kept[0]].health().claim == "yielded"
    finally:
        for b in buses:
            b.close()


def test_a_process_still_waiting_for_a_stale_token_does_not_make_a_later_one_give_way(router, fleet):
    # a world waiting for the token of one just killed is not contending yet ("checking"); one that
    # contends ("pending") with a lower nonce is given way to (a reviewer's case: the waiting one then
    # hit its deadline too, and neither kept the role)
    opts = BusOptions(connect=(router,), fleet=fleet, connect_timeout_s=10.0)
    with Bus(opts, "world") as waiting:
        waiting.nonce = "0" * 16  # lower than any other: it would win a contest
        assert waiting.health().claim == "checking"
        with Bus(opts, "world") as later:
            later.nonce = "f" * 16
            later.refuse_duplicate()
            assert later.health().claim == "held"
    with Bus(opts, "world") as contending, Bus(opts, "world") as later:
        contending.nonce, contending._claim = "0" * 16, "pending"
        later.nonce = "f" * 16
        answered_by(later, contending)
        outcome = claim_until_given_way(later)
        contending._claim = "held"  # the lower nonce takes the role once the higher has given way
        refused = outcome()
        assert "at the same moment as this one" in refused and "that one keeps the role" in refused


def answered_by(bus: Bus, other: Bus, timeout_s: float = 10.0) -> None:
    """Wait (bounded) until other, whose Health was declared a moment ago, answers bus's gets on its
    health key (a get that reaches the router before the declaration finds nothing; the check under
    test asks once). Told apart from bus's own Health on that key by its nonce."""
    eventually(
        lambda: any(h.nonce == other.nonce for h in bus.healths(other.keys.health(other.role, other.ident))),
        f"{other.role}'s Health",
        timeout_s,
    )


def claim_until_given_way(bus: Bus) -> Callable[[], str]:
    """Start bus.refuse_duplicate in a thread and return once the bus has given way ("yielded"), with
    a function that waits (bounded) for the check's end: "held", or the refusal's text."""
    done: list[str] = []

    def run() -> None:
        try:
            bus.refuse_duplicate()
            done.append(bus.health().claim)
        except ValueError as e:
            done.append(str(e))

    th = threading.Thread(target=run, daemon=True)
    th.start()
    end, tick = time.monotonic() + 10, threading.Event()
    while bus.health().claim != "yielded" and th.is_alive() and time.monotonic() < end:
        tick.wait(0.02)
    assert bus.health().claim == "yielded", f"it did not give way: {done or bus.health().claim}"

    def outcome() -> str:
        th.join(timeout=15)
        assert done, "the check did not end"
        return done[0]

    return outcome


def test_one_that_gave_way_contends_again_when_the_rival_goes_without_taking_the_role(router, fleet):
    # a lower nonce killed in the milliseconds of its contest left the role to nobody before
    opts = BusOptions(connect=(router,), fleet=fleet, connect_timeout_s=10.0)
    with Bus(opts, "leader") as later:
        later.nonce = "f" * 16
        contending = Bus(opts, "leader")
        contending.nonce, contending._claim = "0" * 16, "pending"
        try:
            answered_by(later, contending)
            outcome = claim_until_given_way(later)
        finally:
            contending.close()  # gone without holding
        assert outcome() == "held"


def test_of_two_processes_holding_one_role_the_younger_stops_once_they_see_each_other(router, fleet, monkeypatch):
    # what the start-up check cannot always prevent (peers not linked yet, several routers): two
    # running leaders; the one up for longer keeps the role whatever the nonces say
    import protocol.bus as bus_module

    monkeypatch.setattr(bus_module, "DUPLICATE_WATCH_S", 0.2)
    with client(router, fleet, "leader") as old, client(router, fleet, "leader") as young:
        old.nonce, young.nonce = "f" * 16, "0" * 16  # the nonces alone would keep the young one
        old._started -= 30.0  # up for 30 s more
        assert young.stop.wait(10), "the younger leader did not stop"
        assert not old.stop.is_set() and old.duplicate is None
        assert young.duplicate is not None and f"a leader is also running on fleet '{fleet}' (pid {os.getpid()}, up 30 s" in young.duplicate
        assert "this one, the younger, stops" in young.duplicate


def test_a_leader_started_beside_one_that_checked_already_is_refused_before_either_has_a_token(router, fleet):
    opts = BusOptions(connect=(router,), fleet=fleet, connect_timeout_s=10.0)
    with Bus(opts, "leader") as first:
        first.refuse_duplicate()  # holds the role, not ready yet (no token)
        with Bus(opts, "leader") as second, pytest.raises(ValueError, match=r"a leader is already running on fleet .*\(pid \d+, up"):
            second.refuse_duplicate()


def test_a_token_nobody_answers_for_is_waited_for_and_a_role_told_to_stop_meanwhile_stops_without_an_error(router, fleet, monkeypatch):
    import protocol.bus as bus_module

    # the token of a world that has just died, still alive in the router: a token with no Health behind it
    with client(router, fleet) as ghost:
        token = ghost.session.liveliness().declare_token(ghost.keys.alive("world", "0"))
        known_to_router(router, fleet, ghost.keys.alive("world", "0"), token=True)
        opts = BusOptions(connect=(router,), fleet=fleet, connect_timeout_s=10.0)
        with Bus(opts, "world") as b:
            threading.Timer(0.3, b.stop.set).start()  # SIGTERM's effect, during the wait (DUPLICATE_WAIT_S is 5 s)
            b.refuse_duplicate()  # returns: no "already running" error for a process that was told to stop
            assert b.stop.is_set()
        monkeypatch.setattr(bus_module, "DUPLICATE_WAIT_S", 0.5)
        with Bus(opts, "world") as b, pytest.raises(ValueError, match=r"a world is already running .*its liveliness token .* is alive"):
            b.refuse_duplicate()
        token.undeclare()


def test_every_dropped_message_is_counted_and_logged_up_to_a_burst_then_accounted_for(router, fleet, caplog):
    with client(router, fleet, "follower", 4) as bus, caplog.at_level(logging.WARNING, logger="formation.bus"):
        for i in range(LOG_BURST + 3):
            bus.drop("some/key", f"reason {i}")
        assert bus.dropped["some/key"] == LOG_BURST + 3
        lines = [r.getMessage() for r in caplog.records if "some/key" in r.getMessage()]
        assert len(lines) == LOG_BURST and lines[0].endswith("reason 0") and "(1 so far)" in lines[0]
        # a second later the next line says how many went unlogged
        bus._log_window["some/key"] = (bus._log_window["some/key"][0] - 1.0, *bus._log_window["some/key"][1:])
        bus.drop("some/key", "later")
        assert "3 more dropped without a log line" in caplog.records[-1].getMessage()


def test_a_process_answers_for_its_health_with_its_counters(router, fleet):
    with client(router, fleet, "follower", 4) as bus, client(router, fleet) as tool:
        bus.drop(bus.keys.reference, "a test")
        bus.skipped[bus.keys.state] += 2
        assert tool.wait_queryable(bus.keys.health("follower", 4), 10.0)  # declared a moment ago
        got = collect(tool, 1.0)
        assert [(h.role, h.id) for h in got] == [("follower", "4")]
        h = got[0]
        assert h.dropped == {bus.keys.reference: 1} and h.skipped == {bus.keys.state: 2} and h.uptime_s > 0
        assert h.pid == os.getpid()


def test_rust_log_turns_on_zenohs_own_log_uncoloured_and_it_is_off_without_it():
    """A role that cannot reach its router: with RUST_LOG=warn zenoh's own warning (why the connect
    failed) is in the output, without colour codes in a pipe; without RUST_LOG only our error line."""
    import subprocess
    import sys
    from pathlib import Path

    from launcher.run_cmd import free_port

    root = Path(__file__).resolve().parents[2]
    cmd = [sys.executable, "-m", "launcher.cli", "planner", "--connect", f"tcp/127.0.0.1:{free_port()}", "--connect-timeout", "1"]
    base = {k: v for k, v in os.environ.items() if k not in ("RUST_LOG", "NO_COLOR")}
    runs = {}
    for rust_log in ("warn", None):
        env = dict(base, PYTHONPATH=str(root), **({"RUST_LOG": rust_log} if rust_log else {}))
        out = subprocess.run(cmd, capture_output=True, text=True, timeout=30, cwd=root, env=env)
        assert out.returncode == 1 and "cannot join the bus" in out.stderr, out.stderr
        runs[rust_log] = out.stdout + out.stderr
    assert "WARN" in runs["warn"] and "zenoh::net::runtime" in runs["warn"], runs["warn"]
    assert "\x1b[" not in runs["warn"]
    assert "zenoh::" not in runs[None], runs[None]


def test_a_script_that_returns_without_closing_its_bus_still_exits(router, fleet):
    """zenoh-python runs callbacks through non-daemon threads that end only when their entity is
    undeclared, and the interpreter joins such threads before `atexit` runs: a script that forgot
    `Bus.close` (or `with Bus(...)`) used to wait at exit for good. The bus closes itself there."""
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    script = (
        "from protocol.bus import Bus\n"
        "from protocol.config import BusOptions\n"
        "from protocol.messages import WorldState\n"
        f"bus = Bus(BusOptions(connect=({router!r},), fleet={fleet!r}, connect_timeout_s=10.0), 'leader')\n"
        "bus.subscribe_latest(bus.keys.state, WorldState, lambda k, m: None)\n"
        "bus.subscribe(bus.keys.events, WorldState, lambda k, m: None)\n"
        "bus.watch_alive(lambda *a: None)\n"
        "bus.mark_ready()\n"
        "print('returning', flush=True)\n"
    )
    env = dict(os.environ, PYTHONPATH=str(root))
    try:
        out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=30, cwd=root, env=env)
    except subprocess.TimeoutExpired:
        pytest.fail("a script that did not close its Bus was still running 30 s after returning")
    assert out.returncode == 0 and "returning" in out.stdout, out.stderr
