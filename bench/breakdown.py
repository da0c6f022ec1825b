"""Where an A* plan spends its time: `python -m bench.breakdown [--n N | --scenario NAME] [--repeats R]`.

Times the parts of each plan of the scaling benchmark (bench.run.scaling_problem, N robots) or of a
shipped scenario (its own A* options): the start and goal checks, the heuristic's grid, the
compiled edge predictions of the search, the final pass (re-simulation and FCL), and the rest, the
search's own Python (open list, expansions, bookkeeping). The same for a leader-only search of the
same world in the same run, then the ratio of each part. Prints numbers; asserts nothing. For a
finer view of the Python, run a plan under a profiler (docs/method-notes.md, "Profiling").
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from collections import defaultdict
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import formation.planning.astar as astar_module
from bench.run import SCALING_OPTIONS, deadline, leader_only, load, machine, scaling_problem
from formation.planning import Problem, astar
from formation.planning.astar import AStarOptions

# part -> the (module, attribute) pairs through which A* calls it
PARTS: dict[str, tuple[tuple[Any, str], ...]] = {
    "start/goal checks": ((astar_module, "initial_state"),),
    "heuristic grid": ((astar_module, "leader_cost_to_go"),),
    "edge predictions (compiled)": ((astar_module, "predict"),),
    "final pass": ((astar_module, "verify_path"),),
}
REST = "search Python (the rest)"


@contextmanager
def timed_parts(acc: dict[str, float]) -> Iterator[None]:
    """Wrap each of PARTS so that the time spent in it is added to acc[name]; restored on exit."""
    saved = {(id(obj), attr): (obj, attr, getattr(obj, attr)) for pairs in PARTS.values() for obj, attr in pairs}

    def wrapper(name: str, fn: Callable[..., Any]) -> Callable[..., Any]:
        def run(*args: Any, **kwargs: Any) -> Any:
            t = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                acc[name] += time.perf_counter() - t

        return run

    try:
        for name, pairs in PARTS.items():
            for obj, attr in pairs:
                setattr(obj, attr, wrapper(name, saved[(id(obj), attr)][2]))
        yield
    finally:
        for obj, attr, fn in saved.values():
            setattr(obj, attr, fn)


def parts_of(problem: Problem, opts: AStarOptions) -> dict[str, float]:
    """One plan's seconds per part, REST and "whole"."""
    acc: dict[str, float] = defaultdict(float)
    with timed_parts(acc):
        t = time.perf_counter()
        astar.plan(problem, opts, deadline(600))
        whole = time.perf_counter() - t
    out = {name: acc[name] for name in PARTS}
    out[REST] = whole - sum(out.values())
    out["whole"] = whole
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.breakdown", description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=50, help="robots of the scaling benchmark (default 50)")
    ap.add_argument("--scenario", metavar="NAME", help="a shipped scenario (scenarios/NAME.toml) instead")
    ap.add_argument("--repeats", type=int, default=5, help="plans measured (default 5)")
    args = ap.parse_args(argv)
    if args.repeats < 1:
        ap.error(f"--repeats {args.repeats}: must be at least 1")
    if args.scenario:
        sc = load(args.scenario)
        problem, opts, what = sc.problem(), sc.planner.astar, args.scenario
    else:
        problem, opts, what = scaling_problem(args.n), SCALING_OPTIONS, f"N = {args.n}"
    alone = leader_only(problem)
    print(machine())
    for p in (problem, alone):
        astar.plan(p, opts, deadline(600))  # first-call costs (kernel loading) out of the numbers
    team: list[dict[str, float]] = []
    lead: list[dict[str, float]] = []
    for _ in range(args.repeats):
        team.append(parts_of(problem, opts))
        lead.append(parts_of(alone, opts))
    names = ["whole", *PARTS, REST]
    print(f"{what}: seconds, median of {args.repeats} plans each")
    print(f"   {'part':30s} {'formation-aware':>16s} {'leader-only':>12s} {'ratio':>7s}")
    for name in names:
        f = statistics.median(r[name] for r in team)
        g = statistics.median(r[name] for r in lead)
        ratio = f"{f / g:.1f}x" if g > 0 else "-"
        print(f"   {name:30s} {f:16.4f} {g:12.4f} {ratio:>7s}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
