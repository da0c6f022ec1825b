"""`formation health`: every role process of a running system, how long it has run and what it refused."""

from __future__ import annotations

import argparse
import sys

from launcher import tool
from protocol.bus import Bus
from protocol.codec import decode_as
from protocol.messages import DecodeError, Health


def collect(bus: Bus, timeout_s: float) -> list[Health]:
    """Every process's Health reply (all repliers, not consolidated), sorted by role and id."""
    out = []
    replies = bus.session.get(bus.keys.health_all, timeout=timeout_s, consolidation=bus.zenoh.ConsolidationMode.NONE)
    for r in replies:
        if r.ok is None:
            continue
        try:
            out.append(decode_as(r.ok.payload.to_bytes(), Health))
        except DecodeError as e:
            bus.drop(bus.keys.health_all, str(e))
    return sorted(out, key=lambda h: (h.role, h.id.zfill(6)))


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


def main(args: argparse.Namespace) -> int:
    opts = tool.options(args, "health")
    if opts is None:
        return 2
    bus = tool.connect(opts, "health")
    if bus is None:
        return 1
    with bus:
        got = collect(bus, args.wait)
    if not got:
        print(
            f"formation health: no process of fleet {opts.fleet!r} answered (is the system running, on this endpoint and fleet?)",
            file=sys.stderr,
        )
        return 1
    print("\n".join(report(got, opts.fleet)))
    return 0
