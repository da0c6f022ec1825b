"""`formation obstacle add|remove|list`: change the obstacles of a running system over the bus."""

from __future__ import annotations

import argparse
import queue
import sys
import time

from launcher import tool
from protocol.config import bus_options
from protocol.convert import to_box
from protocol.keys import check_chunk
from protocol.messages import MAX_OBSTACLES, Obstacle, ObstacleSet, WorldEvent, parse_obstacle_detail


def main(args: argparse.Namespace) -> int:
    try:
        if not args.wait > 0:
            raise ValueError(f"--wait must be > 0 seconds, got {args.wait:g}")
        opts = bus_options(args, default_timeout_s=tool.CONNECT_TIMEOUT_S)
        if args.action == "add":
            c = list(args.center)
            s = list(args.size)
            if len(s) not in (2, 3) or len(c) not in (2, 3):
                raise ValueError("--center takes x y [z] and --size sx sy [sz]")
            if len(s) == 2:
                s.append(2.0)
            if len(c) == 2:
                c.append(s[2] / 2)
            check_chunk(args.id, "obstacle id")
            ob = Obstacle.from_wire(Obstacle(args.id, tuple(c), tuple(s), args.yaw).to_wire())  # validates like the world will
        elif args.action == "remove":
            check_chunk(args.id, "obstacle id")
    except ValueError as e:
        print(f"formation obstacle: error: {e}", file=sys.stderr)
        return 2
    bus = tool.connect(opts, "obstacle")
    if bus is None:
        return 1
    with bus:
        sets: queue.Queue[ObstacleSet] = queue.Queue()
        events: queue.Queue[WorldEvent] = queue.Queue()
        bus.subscribe(bus.keys.obstacle_set, ObstacleSet, lambda _k, m: sets.put(m))
        bus.subscribe(bus.keys.events, WorldEvent, lambda _k, m: events.put(m))
        t0 = time.monotonic()
        deadline = t0 + args.wait  # for the whole command: the world's answer and its confirmation
        cur = bus.get_one(bus.keys.obstacle_set, ObstacleSet, timeout_s=args.wait)
        if cur is None:
            took = time.monotonic() - t0
            within = f" within {args.wait:g} s" if took >= args.wait - 0.1 else ""
            print(
                f"formation obstacle: no world answered on fleet {opts.fleet!r}{within}; is a world running (on that fleet)?"
                + tool.other_fleets(bus),
                file=sys.stderr,
            )
            return 1
        if args.action == "list":
            print(f"revision {cur.revision}, {len(cur.obstacles)} obstacles:")
            for o in cur.obstacles:
                print(f"  {o.id:<16} center {list(o.center)}  size {list(o.size)}  yaw {o.yaw:g}")
            return 0
        old = {o.id: o for o in cur.obstacles}
        if args.action == "remove" and args.id not in old:
            have = ", ".join(sorted(old)[:12]) + (", ..." if len(old) > 12 else "") or "none"
            print(f"formation obstacle: error: the world has no obstacle {args.id!r} (it has: {have})", file=sys.stderr)
            return 1
        if args.action == "add":
            if change(old.get(args.id), ob) == "unchanged":
                print(f"obstacle {args.id!r} is already there as given: nothing changed (the world is at revision {cur.revision})")
                return 0
            if args.id not in old and len(old) >= MAX_OBSTACLES:
                print(
                    f"formation obstacle: error: the world holds {len(old):,} obstacles, its limit: it would refuse {args.id!r}; "
                    "remove some first (formation obstacle remove ID)",
                    file=sys.stderr,
                )
                return 1
            bus.put(bus.keys.obstacle(ob.id), ob)
        else:
            bus.delete(bus.keys.obstacle(args.id))

        seen: list[WorldEvent] = []
        while (left := deadline - time.monotonic()) > 0:
            try:
                got = sets.get(timeout=min(left, 0.1))
            except queue.Empty:
                refused = _refused(events, seen, args.id) if args.action == "add" else None
                if refused is not None:
                    print(f"formation obstacle: error: the world refused {args.id!r}: {refused}", file=sys.stderr)
                    return 1
                continue
            if confirms(cur, got, args.id, args.action):
                verb = "removed" if args.action == "remove" else change(old.get(args.id) if got.epoch == cur.epoch else None, ob)
                print(f"obstacle {args.id!r} {verb}: the world is at revision {got.revision} with {len(got.obstacles)} obstacles")
                if args.action == "add":
                    _warn_outside(ob, got)
                    for ev in seen:  # the events taken while waiting, for the overlap check
                        events.put(ev)
                    _warn_overlap(events, args.id, (cur.revision if got.epoch == cur.epoch else 0, got.revision))
                return 0
        print(
            f"formation obstacle: the world did not confirm within {args.wait:g} s (is a world running on fleet {opts.fleet!r}?)",
            file=sys.stderr,
        )
        return 1


def _refused(events: queue.Queue[WorldEvent], seen: list[WorldEvent], oid: str) -> str | None:
    """The world's reason when an `obstacle_refused` event names oid (events taken are kept in seen)."""
    while True:
        try:
            ev = events.get_nowait()
        except queue.Empty:
            return None
        seen.append(ev)
        if ev.kind == "obstacle_refused" and ev.detail.startswith(f"{oid}: "):
            return ev.detail[len(oid) + 2 :]


def confirms(before: ObstacleSet, s: ObstacleSet, oid: str, action: str) -> bool:
    """Does the world's set s confirm the change (add: oid is there; remove: it is gone), made after
    the world sent `before`? A world started afresh meanwhile counts its revisions again (a new
    epoch), so any set of another epoch is newer."""
    newer = s.epoch != before.epoch or s.revision > before.revision
    present = any(o.id == oid for o in s.obstacles)
    return newer and (present if action == "add" else not present)


def change(before: Obstacle | None, after: Obstacle) -> str:
    """What putting `after` did to the world's obstacle of that id (`before`, None if it had none)."""
    if before is None:
        return "added"
    if before.center == after.center and before.size == after.size and before.yaw == after.yaw:
        return "unchanged"
    if before.size == after.size and before.yaw == after.yaw:
        return "moved"
    return "changed" if before.center == after.center else "moved and changed"


def _warn_outside(ob: Obstacle, s: ObstacleSet) -> None:
    """Say so when the obstacle's footprint lies wholly outside the world's bounds."""
    (x0, y0), (x1, y1) = s.bounds
    if to_box(ob).outside(((x0, y0), (x1, y1))):
        print(
            f"warning: the obstacle lies outside the world's bounds ({x0:g}, {y0:g}) .. ({x1:g}, {y1:g}): no robot can reach it",
            file=sys.stderr,
        )


OVERLAP_WAIT_S = 1.0  # for the world's event of the change, which follows its obstacle set


def _warn_overlap(events: queue.Queue[WorldEvent], oid: str, revisions: tuple[int, int]) -> None:
    """Say so when the world reports that the obstacle landed on robots (they are in collision now):
    its event of the change, whose revision is in (revisions[0], revisions[1]] (the world applies
    the changes of one tick together, so the set that confirmed it may be newer)."""
    end = time.monotonic() + OVERLAP_WAIT_S
    while (left := end - time.monotonic()) > 0:
        try:
            ev = events.get(timeout=left)
        except queue.Empty:
            return
        parsed = parse_obstacle_detail(ev.detail) if ev.kind == "obstacle_added" else None
        if parsed is not None and parsed[0] == oid and revisions[0] < parsed[1] <= revisions[1]:
            if ev.agents:
                print(f"warning: the obstacle overlaps robots {list(ev.agents)}: the world counts them in collision", file=sys.stderr)
            return
