"""The world process's behaviour over real Zenoh: obstacles by put/delete/get, commands with a
time-to-live, ground-truth collisions and goal events, and validation of what arrives."""

from __future__ import annotations

import contextlib
import itertools
import os
import queue
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import TypedDict

import msgpack
import msgspec
import numpy as np
import pytest

from protocol.codec import decode_as, encode
from protocol.messages import MAX_OBSTACLES, Obstacle, ObstacleSet, VelocityCommand, WorldEvent, WorldState
from tests.conftest import SCENARIOS, load
from tests.integration.conftest import client, put_blocking
from world_sim.world import WorldOptions, WorldSim

pytestmark = pytest.mark.timeout(60)


class Running:
    def __init__(self, router: str, fleet: str, scenario: str = "open_field", **opts) -> None:
        self.sc = load(scenario)
        self.bus = client(router, fleet, "world")
        self.sim = WorldSim(self.bus, self.sc, WorldOptions(speed=5.0, **opts))
        self.thread = threading.Thread(target=self.sim.run, daemon=True)

    def __enter__(self) -> Running:
        self.thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.bus.stop.set()
        self.thread.join(timeout=10)
        self.bus.close()


def collect(bus, key, cls):
    q: queue.Queue = queue.Queue()
    bus.subscribe(key, cls, lambda _k, m: q.put(m))
    return q


def until(q: queue.Queue, pred, timeout: float = 10.0):
    """The first message from q that satisfies pred, within `timeout` seconds in all: the test fails
    after that, however many other messages keep coming."""
    end = time.monotonic() + timeout
    seen = 0
    while (left := end - time.monotonic()) > 0:
        try:
            m = q.get(timeout=left)
        except queue.Empty:
            break
        if pred(m):
            return m
        seen += 1
    raise AssertionError(f"no message met the condition within {timeout:.0f} s ({seen} others seen)")


def assert_dropped(w: Running, states: queue.Queue, n: int) -> None:
    """The world has dropped n messages, and no more 10 ticks after it got there: waited for on the
    state stream (the world's dispatcher may count the last bad message after the state the test
    would otherwise have looked at)."""
    until(states, lambda _s: sum(w.bus.dropped.values()) >= n)
    t = w.sim.tick
    until(states, lambda s: s.tick >= t + 10)
    assert sum(w.bus.dropped.values()) == n, dict(w.bus.dropped)


def test_obstacles_are_added_replaced_removed_and_served(router, fleet):
    with Running(router, fleet), client(router, fleet) as c:
        sets = collect(c, c.keys.obstacle_set, ObstacleSet)
        events = collect(c, c.keys.events, WorldEvent)
        assert c.wait_queryable(c.keys.obstacle_set, 10.0)  # the world declared it a moment ago
        first = c.get_one(c.keys.obstacle_set, ObstacleSet)
        assert first is not None and {o.id for o in first.obstacles} == {"box-a", "box-b"}
        assert (first.scenario, first.scenario_digest) == ("open_field", load("open_field").digest)  # who may join it
        rock = Obstacle("rock", (8.0, 8.0, 1.0), (1.0, 1.0, 2.0))
        c.put(c.keys.obstacle("rock"), rock)
        s = until(sets, lambda s: any(o.id == "rock" for o in s.obstacles))
        assert s.revision == first.revision + 1
        until(events, lambda e: e.kind == "obstacle_added" and "rock" in e.detail)
        c.put(c.keys.obstacle("rock"), Obstacle("rock", (8.0, 8.5, 1.0), (1.0, 1.0, 2.0)))  # replace
        s = until(sets, lambda s: any(o.id == "rock" and o.center[1] == 8.5 for o in s.obstacles))
        assert s.revision == first.revision + 2
        served = {str(r.ok.key_expr) for r in c.session.get(c.keys.obstacles_all, timeout=5.0) if r.ok is not None}
        assert c.keys.obstacle("rock") in served and len(served) == 3
        for oid in ("box-b", "rock"):  # one obstacle by its own key (before, only the first of the world's list answered)
            one = [r.ok for r in c.session.get(c.keys.obstacle(oid), timeout=5.0) if r.ok is not None]
            assert [str(r.key_expr) for r in one] == [c.keys.obstacle(oid)]
            assert decode_as(one[0].payload.to_bytes(), Obstacle).id == oid
        c.delete(c.keys.obstacle("rock"))
        s = until(sets, lambda s: all(o.id != "rock" for o in s.obstacles))
        assert s.revision == first.revision + 3


def test_the_changes_of_a_tick_are_applied_together_each_with_its_revision_and_event_and_an_unchanged_put_is_none(router, fleet):
    w = Running(router, fleet)  # not ticking: the changes wait for the next tick
    try:
        puts: list[tuple[str, object]] = []
        real_put = w.bus.put
        w.bus.put = lambda key, msg, **kw: (puts.append((key, msg)), real_put(key, msg, **kw))[1]  # type: ignore[method-assign]
        k, first = 60, w.sim.revision
        for i in range(k):
            w.sim._on_obstacle(w.bus.keys.obstacle(f"burst-{i}"), Obstacle(f"burst-{i}", (15.0, 0.5 + 0.1 * i, 1.0), (0.05, 0.05, 2.0)))
        assert puts == [] and w.sim.revision == first + k  # counted, not yet published
        with w.sim._lock:
            w.sim._apply_changes()
        end = time.monotonic() + 10.0  # the events go out from the world's events thread
        while len([1 for key, _ in puts if key == w.bus.keys.events]) < k and time.monotonic() < end:
            w.bus.stop.wait(0.01)
        sets = [m for key, m in puts if key == w.bus.keys.obstacle_set]
        events = [m for key, m in puts if key == w.bus.keys.events]
        assert len(sets) == 1 and sets[0].revision == first + k and len(sets[0].obstacles) == k + 2
        assert [e.detail for e in events] == [f"obstacle 'burst-{i}', revision {first + 1 + i}" for i in range(k)]
        puts.clear()
        w.sim._on_obstacle(w.bus.keys.obstacle("burst-0"), Obstacle("burst-0", (15.0, 0.5, 1.0), (0.05, 0.05, 2.0)))  # as it is
        with w.sim._lock:
            w.sim._apply_changes()
        assert puts == [] and w.sim.revision == first + k  # no change: no revision, no set, no event
    finally:
        w.bus.close()


@contextlib.contextmanager
def _world_process(router: str, fleet: str, tmp: Path) -> Iterator[subprocess.Popen[bytes]]:
    """`formation world` on open_field as a process of its own (its ticks not sharing this process's GIL), stopped after."""
    root = Path(__file__).resolve().parents[2]
    cmd = [
        sys.executable,
        "-m",
        "launcher.cli",
        "world",
        "-e",
        router,
        "--fleet",
        fleet,
        "--scenario",
        str(root / "scenarios" / "open_field.toml"),
    ]
    with open(tmp / "world.log", "wb") as log:
        p = subprocess.Popen(cmd, cwd=root, stdout=log, stderr=subprocess.STDOUT, env=dict(os.environ, PYTHONPATH=str(root)))
    try:
        yield p
    finally:
        p.terminate()
        try:
            p.wait(timeout=10)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(timeout=10)


def test_a_burst_of_10000_puts_is_applied_in_batches_and_the_states_keep_coming(router, fleet, tmp_path):
    """The world at its obstacle limit: 10 000 puts sent at once, applied in a few batches (one
    rebuild, snapshot and set each) while it ticks; then one more new obstacle is refused, with an
    event that names it, and a replacement of one it holds is still taken."""
    n = MAX_OBSTACLES - 2  # open_field has two obstacles of its own
    with _world_process(router, fleet, tmp_path), client(router, fleet) as c:
        events = collect(c, c.keys.events, WorldEvent)
        first = None
        end = time.monotonic() + 30.0  # the world process starting
        while first is None and time.monotonic() < end:
            first = c.get_one(c.keys.obstacle_set, ObstacleSet, timeout_s=1.0)
        assert first is not None, "the world process did not answer within 30 s"
        # the sets' revisions only (this process is the world's too: decoding 10 000 obstacles per set here would cost it the GIL)
        revision = msgspec.msgpack.Decoder(_Revision)
        applied: list[float] = []
        arrivals: list[float] = []
        subs = [
            c.session.declare_subscriber(c.keys.state, lambda _s: arrivals.append(time.monotonic())),
            c.session.declare_subscriber(
                c.keys.obstacle_set,
                lambda s: (
                    applied.append(time.monotonic())
                    if revision.decode(s.payload.to_bytes()).get("revision", 0) == first.revision + n
                    else None
                ),
            ),
        ]
        boxes = [encode(Obstacle(f"b{i}", (1.0 + (i % 100) * 0.35, 30.0 + (i // 100) * 0.35, 1.0), (0.1, 0.1, 2.0))) for i in range(n)]
        t0 = time.monotonic()
        for i, data in enumerate(boxes):
            c.session.put(c.keys.obstacle(f"b{i}"), data, congestion_control=c.zenoh.CongestionControl.BLOCK)
        while not applied:
            assert time.monotonic() - t0 < 30.0, f"{n} puts not applied in 30 s"
            c.stop.wait(0.05)
        for sub in subs:
            sub.undeclare()
        took = applied[0] - t0
        full = c.get_one(c.keys.obstacle_set, ObstacleSet, timeout_s=10.0)
        assert full is not None and len(full.obstacles) == MAX_OBSTACLES
        during = [b - a for a, b in itertools.pairwise(x for x in arrivals if x >= t0)]
        print(f"{n} puts applied in {took:.1f} s at revision {full.revision}; world-state gaps up to {max(during) * 1e3:.0f} ms")
        # the targets are 10 s and 0.5 s (docs/runtime.md has what this machine measures); the bounds here are
        # three times that, for a loaded 2-core CI machine, and still far from the 60 s and 6.5 s of one rebuild per put
        assert took < 30.0, f"{n} puts took {took:.1f} s to be applied"
        assert max(during) < 1.5, f"the world's states stopped for {max(during):.2f} s during the burst"
        sets = collect(c, c.keys.obstacle_set, ObstacleSet)
        # one more is refused and told; a replacement of one the world holds is still a change
        c.put(c.keys.obstacle("one-more"), Obstacle("one-more", (5.0, 5.0, 1.0), (0.5, 0.5, 2.0)))
        ev = until(events, lambda e: e.kind == "obstacle_refused")
        assert ev.detail.startswith("one-more: ") and "limit" in ev.detail, ev.detail
        root = Path(__file__).resolve().parents[2]  # what an operator sees
        cmd = [sys.executable, "-m", "launcher.cli", "obstacle", "add", "two-more", "--center", "6", "6", "-e", router, "--fleet", fleet]
        out = subprocess.run(cmd, capture_output=True, text=True, timeout=60, cwd=root, env=dict(os.environ, PYTHONPATH=str(root)))
        assert out.returncode == 1 and "its limit" in out.stderr, (out.returncode, out.stdout, out.stderr)
        c.put(c.keys.obstacle("b0"), Obstacle("b0", (1.0, 29.0, 1.0), (0.1, 0.1, 2.0)))
        moved = until(sets, lambda s: any(o.id == "b0" and o.center[1] == 29.0 for o in s.obstacles))
        assert len(moved.obstacles) == MAX_OBSTACLES and all(o.id != "one-more" for o in moved.obstacles)


class _Revision(TypedDict, total=False):
    """An ObstacleSet's revision alone: msgspec skips the rest (its obstacles) without building them."""

    revision: int


def test_an_obstacle_put_again_unchanged_over_the_bus_is_no_change(router, fleet):
    with Running(router, fleet) as w, client(router, fleet) as c:
        sets = collect(c, c.keys.obstacle_set, ObstacleSet)
        assert c.wait_queryable(c.keys.obstacle_set, 10.0)  # declared after the world's subscribers, a moment ago
        rock = Obstacle("rock", (8.0, 8.0, 1.0), (1.0, 1.0, 2.0))
        c.put(c.keys.obstacle("rock"), rock)
        s = until(sets, lambda s: any(o.id == "rock" for o in s.obstacles))
        c.put(c.keys.obstacle("rock"), rock)  # the same again: no change
        c.put(c.keys.obstacle("rock"), Obstacle("rock", (8.0, 8.5, 1.0), (1.0, 1.0, 2.0)))  # a change
        moved = until(sets, lambda s: any(o.id == "rock" and o.center[1] == 8.5 for o in s.obstacles))
        assert moved.revision == s.revision + 1 and w.sim.revision == s.revision + 1


def test_an_obstacle_put_or_removed_on_a_key_of_more_chunks_is_dropped_and_counted(router, fleet):
    # an id with '/' used to go unseen: the world listened on obstacles/* only
    with Running(router, fleet) as w, client(router, fleet) as c:
        states = collect(c, c.keys.state, WorldState)
        until(states, lambda s: s.tick >= 2)
        key = f"{c.keys.prefix}/world/obstacles/x/y"
        put_blocking(c, key, Obstacle("x/y", (8.0, 8.0, 1.0), (1.0, 1.0, 2.0)))
        c.session.delete(key)
        assert_dropped(w, states, 2)
        assert w.bus.dropped[key] == 2 and all(o.id != "x/y" for o in w.sim.obstacles.values())


def test_a_command_moves_its_robot_for_its_time_to_live_then_the_robot_stops(router, fleet):
    with Running(router, fleet) as w, client(router, fleet) as c:
        states = collect(c, c.keys.state, WorldState)
        st = until(states, lambda s: s.tick >= 2)
        p0 = np.array(st.agents[2].p)
        # stamped with the world's tick now, not the state's: at speed 5 the time-to-live is 20 ms of
        # wall time, and the state taken from the queue may already be a few ticks old
        put_blocking(c, c.keys.cmd(2), VelocityCommand(2, w.sim.tick, (0.0, -1.0)))
        moved = until(states, lambda s: s.agents[2].vel[1] < 0)
        # it stops once the command is older than its time-to-live, without any new command
        stopped = until(states, lambda s: s.tick > moved.tick and s.agents[2].vel == (0.0, 0.0))
        travelled = p0[1] - stopped.agents[2].p[1]
        assert 0 < travelled <= w.sim.opts.stale_s * 1.0 + 1e-9
        assert stopped.cmd_ttl_s == w.sim.opts.stale_s


def test_bad_commands_are_dropped_and_counted_without_moving_anything(router, fleet):
    with Running(router, fleet) as w, client(router, fleet) as c:
        states = collect(c, c.keys.state, WorldState)
        st = until(states, lambda s: s.tick >= 2)
        put_blocking(c, c.keys.cmd(1), VelocityCommand(2, st.tick, (1.0, 0.0)))  # agent 2's command on agent 1's key
        put_blocking(c, c.keys.cmd(1), b"\x00garbage")
        raw = msgpack.unpackb(encode(VelocityCommand(1, st.tick, (1.0, 0.0))))
        raw["u"] = [float("nan"), 0.0]
        put_blocking(c, c.keys.cmd(1), msgpack.packb(raw))
        put_blocking(c, c.keys.cmd(9), VelocityCommand(9, st.tick, (1.0, 0.0)))  # no such agent
        assert_dropped(w, states, 4)
        assert all(a.vel == (0.0, 0.0) for a in until(states, lambda s: True).agents)


def test_collisions_and_the_goal_are_reported_from_ground_truth(router, fleet):
    with Running(router, fleet, max_time_s=30.0) as w, client(router, fleet) as c:
        events = collect(c, c.keys.events, WorldEvent)
        states = collect(c, c.keys.state, WorldState)
        st = until(states, lambda s: s.tick >= 2)
        # drive agent 1 into agent 0 and the leader to the goal, one command per tick (speed-limited)
        goal = np.array(w.sc.goal)
        while True:
            p = {a.id: np.array(a.p) for a in st.agents}
            to_goal = goal - p[0]
            u0 = to_goal / max(np.linalg.norm(to_goal), 1e-9)
            u1 = (p[0] - p[1]) * 5.0
            now = w.sim.tick  # the world's tick, not the state's: a lagging test would send stale commands
            c.put(c.keys.cmd(0), VelocityCommand(0, now, (float(u0[0]), float(u0[1]))))
            c.put(c.keys.cmd(1), VelocityCommand(1, now, (float(u1[0]), float(u1[1]))))
            st = until(states, lambda s, t=st.tick: s.tick > t)
            if w.sim.goal_reached and w.sim.collision_count:
                # the world runs on its own clock: by now it may be ticks past the last state we have
                counted_by = w.sim.tick
                break
        seen: list[WorldEvent] = []
        until(events, lambda e: seen.append(e) or {"collision", "goal_reached"} <= {x.kind for x in seen})
        hit = next(e for e in seen if e.kind == "collision")
        assert hit.agents == (0, 1) and "touch" in hit.detail
        # and the world's running totals travel in every state from then on
        now = until(states, lambda s: s.tick >= counted_by)
        assert now.collisions == w.sim.collision_count >= 1 and now.goal_reached


def test_a_command_for_a_tick_that_has_not_happened_is_dropped(router, fleet):
    with Running(router, fleet) as w, client(router, fleet) as c:
        states = collect(c, c.keys.state, WorldState)
        st = until(states, lambda s: s.tick >= 2)
        put_blocking(c, c.keys.cmd(1), VelocityCommand(1, st.tick + 10_000, (1.0, 0.0)))  # from a world run before a restart
        assert_dropped(w, states, 1)
        assert until(states, lambda s: True).agents[1].vel == (0.0, 0.0)


def test_a_restarted_world_resumes_from_its_snapshot_in_a_new_epoch(router, fleet, tmp_path):
    state = tmp_path / "world.msgpack"
    with Running(router, fleet, state_file=state) as w, client(router, fleet) as c:
        states = collect(c, c.keys.state, WorldState)
        st = until(states, lambda s: s.tick >= 2)
        c.put(c.keys.obstacle("rock"), Obstacle("rock", (8.0, 8.0, 1.0), (1.0, 1.0, 2.0)))
        # move agent 2 for a while, one command per tick
        while st.tick < 40:
            c.put(c.keys.cmd(2), VelocityCommand(2, w.sim.tick, (0.0, -1.0)))
            st = until(states, lambda s, t=st.tick: s.tick > t)
        w.sim.collision_count = 3  # as if three contacts had happened: the snapshot keeps the count
        t_set = w.sim.tick  # counted from the world's tick: the queue's states may lag behind it
        until(states, lambda s: s.tick >= t_set + 15)  # stopped, and a snapshot taken since
        last = until(states, lambda s: True)
        epoch, revision = w.sim.epoch, w.sim.revision
    assert state.exists()
    with Running(router, fleet, state_file=state) as w2, client(router, fleet) as c:
        states = collect(c, c.keys.state, WorldState)
        st2 = until(states, lambda s: True)
        assert w2.sim.resumed and st2.epoch != epoch
        assert abs(st2.agents[2].p[1] - last.agents[2].p[1]) < 0.25  # within a snapshot period of travel
        assert st2.tick >= 40 and w2.sim.revision == revision + 1
        assert st2.collisions == 3 and not st2.goal_reached
        s = c.get_one(c.keys.obstacle_set, ObstacleSet)
        assert s is not None and "rock" in {o.id for o in s.obstacles} and s.epoch == st2.epoch


def test_a_state_file_of_another_scenario_or_garbage_is_refused_with_the_reason(router, fleet, tmp_path):
    from world_sim.world import SnapshotError

    bad = tmp_path / "bad.msgpack"
    bad.write_bytes(b"\x00 not a snapshot")
    sc = load("open_field")
    with client(router, fleet, "world") as bus:
        with pytest.raises(SnapshotError, match=r"bad.msgpack: unreadable .*delete it to start the scenario afresh"):
            WorldSim(bus, sc, WorldOptions(state_file=bad))
        other = tmp_path / "other.msgpack"
        WorldSim(bus, load("narrow_passage"), WorldOptions(state_file=other)).save_snapshot()
        with pytest.raises(SnapshotError, match=r"scenario 'narrow_passage' with 6 agents, this world runs 'open_field' with 3"):
            WorldSim(bus, sc, WorldOptions(state_file=other))
        toml = tmp_path / "open_field.toml"  # a scenario given as the state file: not one to delete
        toml.write_text((SCENARIOS / "open_field.toml").read_text())
        with pytest.raises(SnapshotError, match=r"looks like a text file, not a snapshot: give --state a path the world may write"):
            WorldSim(bus, sc, WorldOptions(state_file=toml))
