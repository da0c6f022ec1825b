"""Bad input on every key each process subscribes to, in a running system: no process crashes,
nothing changes, and each process counts (its Health reply) and logs every refused message. And a
hostile 16 MiB payload on each of those keys, one at a time, and one just within the key's byte
limit: the world's states keep coming and no process grows by more than 50 MB."""

from __future__ import annotations

import itertools
import os
import re
import subprocess
import sys
import time

import pytest

from launcher.health_cmd import collect
from protocol.bus import Bus
from protocol.config import BusOptions
from protocol.limits import max_bytes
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
from tests.faults.lies import HOSTILE_BYTES, hostile, lies

pytestmark = pytest.mark.timeout(300)


def _health(fleet: Fleet) -> dict[str, dict[str, int]]:
    assert fleet.observer is not None
    return {f"{h.role}-{h.id}": h.dropped for h in collect(fleet.observer.bus, 1.0)}


def _ready(fleet: Fleet) -> set[str]:
    assert fleet.observer is not None
    return {f"{h.role}-{h.id}" for h in collect(fleet.observer.bus, 1.0) if h.ready}


PROBE = b"\x00 not msgpack"  # refused by every receiver, and small enough for every key


def _send_each(fleet: Fleet, key: str, message_type: str, payloads: list[tuple[str, bytes]], receivers: list[str]) -> None:
    """Put the payloads one at a time; after each, every receiver's drop counter for the key must
    have gone up by exactly one (bounded wait) before the next is sent. A payload above the key's
    byte limit must be stopped by the router: it is followed by a probe, and only the probe counts."""
    limit = max_bytes(message_type)
    for name, data in payloads:
        _put_counted(fleet, key, [data] if len(data) <= limit else [data, PROBE], receivers, name)


def _rss_mb(pid: int, field: str = "VmRSS") -> float:
    """A process's resident memory (VmRSS), or its peak since the last `_reset_peak` (VmHWM), in MB."""
    with open(f"/proc/{pid}/status", encoding="ascii") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1]) / 1024
    raise AssertionError(f"no {field} for process {pid}")


def _reset_peak(pid: int) -> None:
    with open(f"/proc/{pid}/clear_refs", "w", encoding="ascii") as f:  # "5": the peak RSS starts again from now
        f.write("5")


def _put_counted(fleet: Fleet, key: str, payloads: list[bytes], receivers: list[str], name: str = "a hostile payload") -> None:
    """Put the payloads on key in order, then wait until every receiver's drop counter has gone up
    by exactly one (bounded wait): the last payload refused, every one before it stopped on the way."""
    obs = fleet.observer
    assert obs is not None
    before = {r: _health(fleet).get(r, {}).get(key, 0) for r in receivers}
    for data in payloads:  # blocking congestion control: a large one must reach a busy receiver, not be dropped on the way
        obs.bus.session.put(key, data, congestion_control=obs.bus.zenoh.CongestionControl.BLOCK)
    deadline = time.monotonic() + 10.0
    while True:
        now = _health(fleet)
        missing = [r for r in receivers if now.get(r, {}).get(key, 0) < before[r] + 1]
        if not missing:
            break
        assert time.monotonic() < deadline, f"{name!r} on {key}: not counted by {missing} (counts {now})"
        obs.bus.stop.wait(0.05)
    over = {r: now[r].get(key, 0) - before[r] for r in receivers if now[r].get(key, 0) > before[r] + 1}
    assert not over, f"{name!r} on {key}: counted more than once (a payload above the key's limit got through?) by {over}"


def _hostile_on_every_key(fleet: Fleet, cases: list[tuple[str, str, list[str]]]) -> None:
    """On each key in turn (its type, its receivers), the report's 16 MiB of small maps: the router
    stops it (its receive limit; a probe after it is the only thing counted). Meanwhile the world's
    states (their arrival in a session that takes nothing else) may have no gap over 100 ms beyond
    the longest of a quiet stretch just before. Then on each key a payload of small maps just within
    the key's limit, which every receiver gets and refuses. No process's peak memory may rise more
    than 50 MB above where it stood, in either round."""
    obs = fleet.observer
    assert obs is not None
    arrivals: list[float] = []
    watch = Bus(BusOptions(connect=(fleet.endpoint,), fleet=fleet.fleet, connect_timeout_s=10.0), "tool")
    sub = watch.session.declare_subscriber(watch.keys.state, lambda _s: arrivals.append(time.monotonic()))
    pids = {name: p.pid for name, p in fleet.procs.items() if name != "router" and p.poll() is None}
    worst: dict[str, float] = {}

    def each_key(within: bool) -> list[float]:
        """The gaps between world states while every key gets its payload."""
        start = len(arrivals)
        for key, message_type, receivers in cases:
            base = {name: _rss_mb(pid) for name, pid in pids.items()}
            for pid in pids.values():
                _reset_peak(pid)
            data = hostile(message_type, min(HOSTILE_BYTES, max_bytes(message_type)) - 256) if within else hostile(message_type)
            what = f"{len(data):,} bytes of maps as a {message_type}"
            if key == obs.bus.keys.plan and within:  # the planner's queryable: answered with a PlanError
                replies = list(obs.bus.session.get(key, payload=data, timeout=20.0))
                assert replies and replies[0].err is not None, f"the planner answered {what} with {replies}"
            elif key == obs.bus.keys.plan:  # stopped by the router: no answer from the planner, Zenoh's timeout only
                replies = list(obs.bus.session.get(key, payload=data, timeout=3.0))
                assert all(r.ok is None and r.err.payload.to_bytes() == b"Timeout" for r in replies), f"the planner answered {what}"
            else:  # the world's states are latest-only: with the world running a payload may be overtaken (skipped, not dropped)
                counted = [] if key == obs.bus.keys.state else receivers
                _put_counted(fleet, key, [data] if within else [data, PROBE], counted, what)
            for name, pid in pids.items():
                worst[name] = max(worst.get(name, 0.0), _rss_mb(pid, "VmHWM") - base[name])
        return [b - a for a, b in itertools.pairwise(arrivals[max(start - 1, 0) :])]

    try:
        t0 = time.monotonic()
        while len(arrivals) < 200:  # the quiet stretch: the gaps this loaded machine shows anyway
            assert time.monotonic() - t0 < 20.0, f"only {len(arrivals)} world states in 20 s"
            obs.bus.stop.wait(0.05)
        normal = max(b - a for a, b in itertools.pairwise(arrivals))
        stopped = each_key(within=False)
        refused = each_key(within=True)
    finally:
        sub.undeclare()
        watch.close()
    print(
        f"hostile payloads: world state gaps up to {max(stopped) * 1e3:.0f} ms with 16 MiB on every key, "
        f"{max(refused) * 1e3:.0f} ms with payloads within each key's limit (quiet: {normal * 1e3:.0f} ms)"
    )
    print("  peak memory growth per process (MB): " + ", ".join(f"{n} {g:.0f}" for n, g in sorted(worst.items())))
    assert max(stopped) <= normal + 0.1, f"the world's states stopped for {max(stopped) * 1e3:.0f} ms (quiet: {normal * 1e3:.0f} ms)"
    grew = {n: round(g) for n, g in worst.items() if g > 50.0}
    assert not grew, f"processes grew by more than 50 MB on a hostile payload: {grew}"


def _logged(fleet: Fleet, name: str, key: str) -> int:
    return len(re.findall(rf"dropped a message on {re.escape(key)} ", fleet.log(name)))


def test_bad_and_hostile_messages_on_every_subscribed_key_are_refused_counted_and_logged_and_change_nothing(fleet: Fleet) -> None:
    n = fleet.sc.n
    followers = [f"follower-{k}" for k in range(1, n)]
    obs = fleet.start_all(without=("world",))
    k = obs.bus.keys
    obs.wait_for(lambda s: {"leader-0", "recorder-0", *followers} <= _ready(fleet), 30, "every process set up")
    agents = tuple(AgentState(i, (4.0 - i, 20.0), (0.0, 0.0)) for i in range(n))

    # 1. world state while no world runs (so no valid state can overtake a lie in the latest-only
    #    subscriptions): nobody may answer with a command
    state_lies = lies(WorldState(1.0, 50, agents, 0.1, 7))
    _send_each(fleet, k.state, "WorldState", state_lies, ["leader-0", *followers, "recorder-0"])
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
        _send_each(fleet, key, msg.TYPE, payloads, receivers)
        sent[key] = len(payloads)
    # lies that decode but that the receiver refuses: a command on another agent's key, an obstacle
    # whose id is not its key's, a reference for agents this team does not have
    _send_each(fleet, k.cmd(1), "VelocityCommand", [("agent 2 on 1's key", _enc(VelocityCommand(2, 10, (1.0, 0.0))))], ["world-0"])
    _send_each(
        fleet, k.obstacle("a"), "Obstacle", [("id b on key a", _enc(Obstacle("b", (12.0, 20.0, 1.0), (1.0, 1.0, 2.0))))], ["world-0"]
    )
    strangers = Reference("strangers", 0, tuple(range(n + 3)), (RefWaypoint((4.0, 20.0), "c", ((0.0, 0.0),) * (n + 3)),))
    _send_each(fleet, k.reference, "Reference", [("a team of strangers", _enc(strangers))], [*followers, "recorder-0"])

    # 3. hostile payloads (16 MiB, and within the key's limit) on every subscribed key of every role, one at a time
    _hostile_on_every_key(
        fleet,
        [
            (k.state, "WorldState", ["leader-0", *followers, "recorder-0"]),
            (k.obstacle_set, "ObstacleSet", everyone),
            (k.reference, "Reference", [*followers, "recorder-0"]),
            (k.status, "LeaderStatus", [*followers, "recorder-0"]),
            (k.events, "WorldEvent", ["recorder-0"]),
            (k.cmd(2), "VelocityCommand", ["world-0"]),
            (k.obstacle("fuzz"), "Obstacle", ["world-0"]),
            (k.plan, "PlanRequest", []),
        ],
    )
    for key in (k.obstacle_set, k.reference, k.status, k.events, k.cmd(2), k.obstacle("fuzz")):
        sent[key] = sent.get(key, 0) + 2  # the probe after 16 MiB, and the payload within the limit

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
