"""`formation obstacle add|remove|list`: change the obstacles of a running system over the bus."""

from __future__ import annotations

import argparse
import queue
import sys
import time

from launcher import tool
from protocol.config import bus_options
from protocol.messages import Obstacle, ObstacleSet


def main(args: argparse.Namespace) -> int:
    try:
        opts = bus_options(args)
        if args.action == "add":
            c = list(args.center)
            s = list(args.size)
            if len(s) not in (2, 3) or len(c) not in (2, 3):
                raise ValueError("--center takes x y [z] and --size sx sy [sz]")
            if len(s) == 2:
                s.append(2.0)
            if len(c) == 2:
                c.append(s[2] / 2)
            ob = Obstacle.from_wire(Obstacle(args.id, tuple(c), tuple(s), args.yaw).to_wire())  # validates like the world will
        elif args.action == "remove":
            from protocol.keys import check_chunk

            check_chunk(args.id, "obstacle id")
    except ValueError as e:
        print(f"formation obstacle: error: {e}", file=sys.stderr)
        return 2
    bus = tool.connect(opts, "obstacle")
    if bus is None:
        return 1
    with bus:
        sets: queue.Queue[ObstacleSet] = queue.Queue()
        bus.subscribe(bus.keys.obstacle_set, ObstacleSet, lambda _k, m: sets.put(m))
        if args.action == "list":
            cur = bus.get_one(bus.keys.obstacle_set, ObstacleSet, timeout_s=args.wait)
            if cur is None:
                print(f"no world answered on fleet {opts.fleet!r} within {args.wait:g} s", file=sys.stderr)
                return 1
            print(f"revision {cur.revision}, {len(cur.obstacles)} obstacles:")
            for o in cur.obstacles:
                print(f"  {o.id:<16} center {list(o.center)}  size {list(o.size)}  yaw {o.yaw:g}")
            return 0
        if args.action == "add":
            bus.put(bus.keys.obstacle(ob.id), ob, must_arrive=True)
        else:
            bus.delete(bus.keys.obstacle(args.id))

        def done(s: ObstacleSet) -> bool:
            present = any(o.id == args.id for o in s.obstacles)
            return present if args.action == "add" else not present

        deadline = time.monotonic() + args.wait
        while (left := deadline - time.monotonic()) > 0:
            try:
                got = sets.get(timeout=left)
            except queue.Empty:
                break
            if done(got):
                verb = "added" if args.action == "add" else "removed"
                print(f"obstacle {args.id!r} {verb}: the world is at revision {got.revision} with {len(got.obstacles)} obstacles")
                return 0
        hint = f"is a world running on fleet {opts.fleet!r}?" + (f" does {args.id!r} exist?" if args.action == "remove" else "")
        print(f"the world did not confirm within {args.wait:g} s ({hint})", file=sys.stderr)
        return 1
