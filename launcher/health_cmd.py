"""`formation health`: every role process of a running system, how long it has run and what it
refused; then the world's and the leader's state, and what is wrong (exit 1 when anything is)."""

from __future__ import annotations

import argparse
import sys
import threading
from collections import Counter
from dataclasses import dataclass

from launcher import tool
from protocol.bus import SINGLE_ROLES, Bus
from protocol.messages import Health, LeaderStatus, ObstacleSet, WorldState


def collect(bus: Bus, timeout_s: float) -> list[Health]:
    """Every process's Health reply (all repliers), sorted by role and id."""
    return sorted(bus.healths(bus.keys.health_all, timeout_s), key=lambda h: (h.role, h.id.zfill(6)))


def report(got: list[Health], fleet: str) -> list[str]:
    """The lines `formation health` prints: one per process, then what it dropped and skipped, per key."""
    lines = [f"{len(got)} processes of fleet {fleet!r}:"]
    for h in got:
        state = "ready" if h.ready else "starting"
        counts = f"dropped {sum(h.dropped.values()):<5} skipped {sum(h.skipped.values())}"
        lines.append(f"  {h.role:<9} {h.id:>3}  {state:<8} pid {h.pid:<7} up {h.uptime_s:8.1f} s  {counts}")
        lines += [f"      dropped {n:>6} on {key}" for key, n in sorted(h.dropped.items())]
        lines += [f"      skipped {n:>6} on {key}" for key, n in sorted(h.skipped.items())]
    return lines


@dataclass
class Seen:
    """The newest world state and leader status heard while the health answers came in, and the
    world's obstacle set (asked for)."""

    world: WorldState | None = None
    leader: LeaderStatus | None = None
    obstacles: ObstacleSet | None = None


def listen(bus: Bus) -> tuple[Seen, threading.Event]:
    """Subscribe to world state and leader status; the event is set once both have come."""
    seen, both = Seen(), threading.Event()

    def on_state(_k: str, ws: WorldState) -> None:
        seen.world = ws
        if seen.leader is not None:
            both.set()

    def on_status(_k: str, st: LeaderStatus) -> None:
        seen.leader = st
        if seen.world is not None:
            both.set()

    bus.subscribe_latest(bus.keys.state, WorldState, on_state)
    bus.subscribe(bus.keys.status, LeaderStatus, on_status)
    return seen, both


def diagnose(got: list[Health], seen: Seen) -> tuple[list[str], list[str]]:
    """(what the world and the leader say, what is wrong): the roles a running system needs that did
    not answer (the world's robot count tells which followers), a leader that failed, collisions."""
    say: list[str] = []
    wrong: list[str] = []
    roles = {(h.role, h.id) for h in got}
    ws, st = seen.world, seen.leader
    if seen.obstacles is not None and seen.obstacles.scenario:
        o = seen.obstacles
        digest = o.scenario_digest or "?"
        say.append(f"world: scenario {o.scenario!r} (digest {digest}), {len(o.obstacles)} obstacles (revision {o.revision})")
    if ws is not None:
        goal = "goal reached" if ws.goal_reached else "goal not reached yet"
        say.append(f"world: t = {ws.t:.1f} s, {len(ws.agents)} robots, {ws.collisions} collisions, {goal}")
    if st is not None:
        where = f" on plan {st.plan_id}, waypoint {st.waypoint}" if st.plan_id else ""
        shape = f" in {st.formation}" if st.formation else ""
        detail = f" ({st.detail})" if st.detail and st.detail != f"plan {st.plan_id}" else ""
        say.append(f"leader: {st.state}{where}{shape}{detail}")
    twice = Counter((h.role, h.id) for h in got if h.role in SINGLE_ROLES and h.claim != "yielded")  # (one giving way exits)
    for (role, ident), k in sorted(twice.items()):
        if k > 1:
            pids = ", ".join(str(h.pid) for h in got if (h.role, h.id) == (role, ident) and h.claim != "yielded")
            who = f"follower {ident}" if role == "follower" else role
            wrong.append(f"{k} processes run as {who} (pids {pids}): one is allowed; stop the others")
    if ("world", "0") not in roles:
        wrong.append("no world is running: nothing moves, and no agent gets a world state")
    elif ws is None:
        wrong.append("the world answers but sent no world state while this listened (paused, stuck, or not allowed to be read here)")
    if ("leader", "0") not in roles:
        wrong.append("no leader is running: the followers hold")
    if not any(r == "planner" for r, _ in roles):
        wrong.append("no planner is running: the leader cannot plan or replan (it retries with backoff)")
    if ws is not None:
        missing = [k for k in range(1, len(ws.agents)) if ("follower", str(k)) not in roles]
        if missing:
            wrong.append(f"follower(s) {missing} not running (the world has {len(ws.agents)} robots: followers 1..{len(ws.agents) - 1})")
        if ws.collisions:
            wrong.append(f"the world has counted {ws.collisions} collision(s) since the start")
    if st is not None and st.state == "failed":
        wrong.append(f"the leader has given up: {st.detail}")
    if not any(r == "recorder" for r, _ in roles):
        say.append("no recorder is running: this run is not being recorded")
    return say, wrong


def main(args: argparse.Namespace) -> int:
    opts = tool.options(args, "health")
    if opts is None:
        return 2
    bus = tool.connect(opts, "health")
    if bus is None:
        return 1
    with bus:
        seen, both = listen(bus)
        got = collect(bus, args.wait)
        if got:
            both.wait(min(args.wait, 1.0))  # world state comes at 50 Hz, leader status at >= 2.5 Hz
        if any(h.role == "world" for h in got):
            seen.obstacles = bus.get_one(bus.keys.obstacle_set, ObstacleSet, timeout_s=min(args.wait, 1.0))
        others = tool.other_fleets(bus) if not got else ""
    if not got:
        print(
            f"formation health: no process of fleet {opts.fleet!r} answered (is the system running, on this endpoint and fleet?){others}",
            file=sys.stderr,
        )
        return 1
    say, wrong = diagnose(got, seen)
    print("\n".join(report(got, opts.fleet) + say))
    if wrong:
        print("problems:\n" + "\n".join(f"  {w}" for w in wrong))
        return 1
    return 0
