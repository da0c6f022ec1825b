"""A bounded soak: rounds of the paper's mission, each a fresh system of separate processes, with
obstacles added and removed every few seconds and one fault per round from a rotation (a follower,
the planner, the world, the leader or the router killed and started again). Reports per round:
outcome, collisions (must be 0), world states the observer missed, messages the processes
refused or skipped, replans, and each process's memory growth.

    python -m tests.faults.soak [--rounds R] [--speed X] [--json FILE]   # the long version

`tests/faults/test_soak.py` runs one short round in CI. Every wait is bounded; every process is
torn down at the end of its round.
"""

from __future__ import annotations

import argparse
import itertools
import json
import signal
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

from launcher.health_cmd import collect
from protocol.messages import Obstacle
from tests.faults.fleet import Fleet

FAULTS = ("follower-3", "planner", "world", "leader", "router")
# off the path, near it (a replan around), and on the far side: never on robots, never blocking
SPOTS = ((30.0, 5.0), (12.0, 20.3), (5.0, 35.0), (35.0, 34.0))


@dataclass
class Round:
    fault: str
    outcome: str = ""
    wall_s: float = 0.0
    collisions: int = 0
    missed_states: int = 0
    obstacle_changes: int = 0
    replans: int = 0
    dropped: dict[str, int] = field(default_factory=dict)
    dropped_keys: dict[str, int] = field(default_factory=dict)  # "process key" -> refused there
    skipped: dict[str, int] = field(default_factory=dict)
    rss_growth_mb: dict[str, float] = field(default_factory=dict)


def _rss_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        return None
    return None


def one_round(tmp: Path, fault: str, speed: float, period_s: float = 3.0, timeout_s: float = 240.0) -> Round:
    r = Round(fault)
    fleet = Fleet("narrow_passage", tmp, speed=speed)
    t0 = time.monotonic()
    try:
        obs = fleet.start_all()
        obs.wait_for(lambda s: s.statuses and s.statuses[-1].state == "executing", 120, "the first plan")
        rss0 = {name: _rss_mb(p.pid) for name, p in fleet.procs.items()}
        faulted = restarted = False
        added: list[str] = []
        next_change = time.monotonic() + period_s
        k = 0
        deadline = time.monotonic() + timeout_s
        while not any(e.kind == "goal_reached" for e in obs.seen.events):
            if time.monotonic() > deadline:
                r.outcome = f"timeout: leader {obs.seen.statuses[-1].state if obs.seen.statuses else '?'}"
                break
            st = obs.seen.statuses[-1] if obs.seen.statuses else None
            if st is not None and st.state == "failed":
                r.outcome = f"leader failed: {st.detail}"
                break
            now = time.monotonic()
            if now >= next_change:
                next_change = now + period_s
                if added and (k % 2 == 1 or len(added) >= 2):
                    oid = added.pop(0)
                    obs.bus.delete(obs.bus.keys.obstacle(oid))
                else:
                    x, y = SPOTS[k % len(SPOTS)]
                    oid = f"soak-{k}"
                    obs.bus.put(obs.bus.keys.obstacle(oid), Obstacle(oid, (x, y, 1.0), (0.8, 0.8, 2.0)))
                    added.append(oid)
                k += 1
                r.obstacle_changes += 1
                if not faulted and k == 2:
                    fleet.kill(fault, signal.SIGKILL)
                    fleet.wait_exit(fault, 10)
                    faulted = True
                elif faulted and not restarted and k == 3:
                    fleet.start(fault)
                    restarted = True
            with obs.cond:
                obs.cond.wait(0.2)  # woken by anything the observer records
        else:
            r.outcome = "goal reached"
        r.wall_s = time.monotonic() - t0
        seen = obs.seen
        r.collisions = len(seen.collisions())
        r.replans = max(0, len({ref.plan_id for ref in seen.references}) - 1)
        ticks = [t for t, _x in seen.states]
        r.missed_states = _missed(ticks)
        for h in collect(obs.bus, 1.0):
            name = f"{h.role}-{h.id}" if h.role == "follower" else h.role
            r.dropped[name] = sum(h.dropped.values())
            r.dropped_keys.update({f"{name} {key}": n for key, n in h.dropped.items() if n})
            r.skipped[name] = sum(h.skipped.values())
        for name, p in fleet.procs.items():
            before, after = rss0.get(name), _rss_mb(p.pid)
            if before is not None and after is not None and fleet.starts.get(name, 1) == 1:
                r.rss_growth_mb[name] = round(after - before, 1)
    finally:
        fleet.close()
    return r


def _missed(times: list[float], dt: float = 0.02) -> int:
    """World states the observer never saw: gaps in simulated time larger than one tick (a world
    restart starts a new epoch from its snapshot, so time may step back; that is not a loss)."""
    missed = 0
    for a, b in itertools.pairwise(times):
        if b > a + 1.5 * dt:
            missed += round((b - a) / dt) - 1
    return missed


def _row(i: int, r: Round) -> str:
    growth = ", ".join(f"{k} {v:+.0f}" for k, v in sorted(r.rss_growth_mb.items()))
    return (
        f"{i:5d} | {r.fault:<10} | {r.outcome[:14]:<14} | {r.wall_s:6.1f} | {r.collisions:10d} | {r.missed_states:13d} | "
        f"{r.obstacle_changes:16d} | {r.replans:7d} | {sum(r.dropped.values())} / {sum(r.skipped.values())} | {growth}"
    )


def report(rounds: list[Round]) -> str:
    head = "round | fault      | outcome        | wall s | collisions | missed states | obstacle changes | replans | dropped / skipped"
    lines = [head + " | RSS growth (MB)"]
    lines += [_row(i, r) for i, r in enumerate(rounds, 1)]
    for i, r in enumerate(rounds, 1):
        if r.dropped_keys:  # refusals in a run without bad input: say where, so they can be explained
            lines.append(f"round {i} refused: " + ", ".join(f"{k}: {n}" for k, n in sorted(r.dropped_keys.items())))
    total = sum(r.collisions for r in rounds)
    lines.append(f"collisions over {len(rounds)} round(s): {total} (must be 0)")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rounds", type=int, default=len(FAULTS), help=f"rounds (default {len(FAULTS)}: each fault once)")
    ap.add_argument("--speed", type=float, default=1.0, help="world speed (default 1: real time)")
    ap.add_argument("--json", help="also write the rounds here")
    a = ap.parse_args(argv)
    rounds = []
    with tempfile.TemporaryDirectory(prefix="formation-soak-") as tmp:
        for i in range(a.rounds):
            d = Path(tmp) / f"round-{i + 1}"
            d.mkdir()
            rounds.append(one_round(d, FAULTS[i % len(FAULTS)], a.speed))
            print(_row(i + 1, rounds[-1]), flush=True)
    print(report(rounds))
    if a.json:
        Path(a.json).write_text(json.dumps([asdict(r) for r in rounds], indent=1))
    ok = all(r.collisions == 0 and r.outcome == "goal reached" for r in rounds)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
