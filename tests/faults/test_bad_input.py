"""Bad input on every key each process subscribes to, in a running system: no process crashes,
nothing changes, and each process counts (its Health reply) and logs every refused message."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import time

import pytest

from launcher.health_cmd import collect
from protocol.messages import (
    AgentState,
    LeaderStatus,
    Message,
    Obstacle,
    ObstacleSet,
    Reference,
    RefWaypoint,
    VelocityCommand,
    WorldEvent,
    WorldState,
)
from tests.e2e.harness import ROOT
from tests.faults.fleet import Fleet
from tests.faults.lies import lies

pytestmark = pytest.mark.timeout(300)


def _health(fleet: Fleet) -> dict[str, dict[str, int]]:
    assert fleet.observer is not None
    return {f"{h.role}-{h.id}": h.dropped for h in collect(fleet.observer.bus, 1.0)}


def _ready(fleet: Fleet) -> set[str]:
    assert fleet.observer is not None
    return {f"{h.role}-{h.id}" for h in collect(fleet.observer.bus, 1.0) if h.ready}


def _send_each(fleet: Fleet, key: str, payloads: list[tuple[str, bytes]], receivers: list[str]) -> None:
    """Put the payloads one at a time; after each, every receiver's drop counter for the key must
    have gone up by one (bounded wait) before the next is sent."""
    obs = fleet.observer
    assert obs is not None
    counts = {r: _health(fleet).get(r, {}).get(key, 0) for r in receivers}
    for name, data in payloads:
        # blocking congestion control: a large lie must reach a busy receiver, not be dropped on the way
        obs.bus.session.put(key, data, congestion_control=obs.bus.zenoh.CongestionControl.BLOCK)
        deadline = time.monotonic() + 10.0
        while True:
            now = _health(fleet)
            missing = [r for r in receivers if now.get(r, {}).get(key, 0) < counts[r] + 1]
            if not missing:
                break
            assert time.monotonic() < deadline, f"{name!r} on {key}: not counted by {missing} (counts {now})"
            obs.bus.stop.wait(0.05)
        over = [r for r in receivers if now[r].get(key, 0) > counts[r] + 1]
        assert not over, f"{name!r} on {key} counted more than once by {over}"
        counts = {r: now[r].get(key, 0) for r in receivers}


def _logged(fleet: Fleet, name: str, key: str) -> int:
    return len(re.findall(rf"dropped a message on {re.escape(key)} ", fleet.log(name)))


def test_bad_messages_on_every_subscribed_key_are_refused_counted_and_logged_and_change_nothing(fleet: Fleet) -> None:
    n = fleet.sc.n
    followers = [f"follower-{k}" for k in range(1, n)]
    obs = fleet.start_all(without=("world",))
    k = obs.bus.keys
    obs.wait_for(lambda s: {"leader-0", "recorder-0", *followers} <= _ready(fleet), 30, "every process set up")
    agents = tuple(AgentState(i, (4.0 - i, 20.0), (0.0, 0.0)) for i in range(n))

    # 1. world state while no world runs (so no valid state can overtake a lie in the latest-only
    #    subscriptions): nobody may answer with a command
    state_lies = lies(WorldState(1.0, 50, agents, 0.1, 7))
    _send_each(fleet, k.state, state_lies, ["leader-0", *followers, "recorder-0"])
    assert not obs.seen.cmds, f"an agent answered a refused world state: {obs.seen.cmds[:3]}"

    # 2. the rest with the mission under way
    fleet.start("world")
    obs.wait_for(lambda s: s.statuses and s.statuses[-1].state == "executing" and s.statuses[-1].waypoint >= 2, 90, "the leader under way")
    plans = {r.plan_id for r in obs.seen.references}
    revision = obs.seen.obstacle_sets[-1].revision
    bounds = ((0.0, 0.0), (40.0, 40.0))
    everyone = ["leader-0", *followers, "recorder-0"]
    wp = RefWaypoint((4.0, 20.0), "circle", tuple((0.0, float(i)) for i in range(n)))
    cases: list[tuple[str, Message, list[str], bool]] = [
        (
            k.obstacle_set,
            ObstacleSet(99, (Obstacle("x", (1.0, 1.0, 1.0), (1.0, 1.0, 1.0)),), bounds),
            everyone,
            False,
        ),
        (k.reference, Reference("fake", 99, tuple(range(n)), (wp, wp)), [*followers, "recorder-0"], False),
        (k.status, LeaderStatus(1.0, "executing", "fake", 0, "circle", "", 0.0), [*followers, "recorder-0"], False),
        (k.events, WorldEvent(1.0, "collision", (0, 1), "fake"), ["recorder-0"], False),
        (k.cmd(2), VelocityCommand(2, 10, (1.0, 0.0), ""), ["world-0"], True),
        (k.obstacle("fuzz"), Obstacle("fuzz", (12.0, 20.0, 1.0), (1.0, 1.0, 2.0)), ["world-0"], False),
    ]
    sent: dict[str, int] = {k.state: len(state_lies)}
    for key, msg, receivers, huge in cases:
        payloads = lies(msg, huge=huge)
        _send_each(fleet, key, payloads, receivers)
        sent[key] = len(payloads)
    # lies that decode but that the receiver refuses: a command on another agent's key, an obstacle
    # whose id is not its key's, a reference for agents this team does not have
    _send_each(fleet, k.cmd(1), [("agent 2 on 1's key", _enc(VelocityCommand(2, 10, (1.0, 0.0))))], ["world-0"])
    _send_each(fleet, k.obstacle("a"), [("id b on key a", _enc(Obstacle("b", (12.0, 20.0, 1.0), (1.0, 1.0, 2.0))))], ["world-0"])
    strangers = Reference("strangers", 0, tuple(range(n + 3)), (RefWaypoint((4.0, 20.0), "c", ((0.0, 0.0),) * (n + 3)),))
    _send_each(fleet, k.reference, [("a team of strangers", _enc(strangers))], followers)

    # nothing changed: the same plan, the same obstacles, every process alive
    assert {r.plan_id for r in obs.seen.references if r.plan_id not in ("fake", "strangers")} == plans
    assert all(s.revision == revision for s in obs.seen.obstacle_sets[-3:]), [s.revision for s in obs.seen.obstacle_sets[-3:]]
    live = obs.wait_for(lambda s: all(cmd[0] > time.monotonic() - 1 for cmd in s.cmds[-1:]), 5, "commands still flowing")
    assert live
    dead = {name: p.returncode for name, p in fleet.procs.items() if p.poll() is not None}
    assert not dead, f"processes died: {dead}\n{fleet.logs_tail()}"
    # a log line for each (the log is rate-limited to 5 lines a second per key; the counter is exact)
    for key, m in sent.items():
        for name in ("recorder", "world") if key != k.state else ("leader", "recorder"):
            if key in _health(fleet).get(f"{name}-0", {}):
                assert _logged(fleet, name, key) >= min(m, 5), f"{name} logged {_logged(fleet, name, key)} of {m} drops on {key}"
    # what an operator sees
    cmd = [sys.executable, "-m", "launcher.cli", "health", "-e", fleet.endpoint, "--fleet", fleet.fleet]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=60, cwd=ROOT, env=dict(os.environ, PYTHONPATH=str(ROOT)))
    assert out.returncode == 0, out.stderr
    assert f"{len(fleet.procs) - 1} processes of fleet" in out.stdout, out.stdout  # all but the router
    assert f"world: scenario {fleet.sc.name!r} (digest {fleet.sc.digest})" in out.stdout, out.stdout
    assert f"dropped {sent[k.cmd(2)]:>6} on {k.cmd(2)}" in out.stdout, out.stdout
    obs.wait_for(lambda s: any(e.kind == "goal_reached" for e in s.events), 150, "the goal")
    assert not [e for e in obs.seen.events if e.kind == "collision" and e.detail != "fake"]


def _enc(msg: Message) -> bytes:
    from protocol.codec import encode

    return encode(msg)
