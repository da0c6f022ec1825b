"""Where the formation-aware A* spends its time: `python -m bench.breakdown [--n N | --scenario NAME] [--repeats R]`.

Times the controller steps (the search's and the final pass's), the final pass and the closed-form
translations inside each plan of the scaling benchmark (bench.run.scaling_problem, N robots) or of
a shipped scenario (its own A* options), each plan beside a leader-only search in the same run,
and prints what the ratio to the leader-only search would be with the controller steps at zero
cost (the most a compiled step kernel could give). Prints numbers; asserts nothing.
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
import formation.planning.prediction as prediction
from bench.run import SCALING_OPTIONS, deadline, leader_only, load, machine, scaling_problem
from formation.planning import astar

PARTS = {
    "controller steps (search and final pass)": (prediction._Run, "_step"),
    "final pass (with its own steps)": (astar_module, "verify_path"),
    "closed-form translations": (prediction, "_fast_translations"),
}


@contextmanager
def timed_parts(acc: dict[str, float]) -> Iterator[None]:
    """Wrap each of PARTS so that the time spent in it is added to acc[name]; restored on exit."""
    saved = {name: getattr(obj, attr) for name, (obj, attr) in PARTS.items()}

    def wrapper(name: str, fn: Callable[..., Any]) -> Callable[..., Any]:
        def run(*args: Any, **kwargs: Any) -> Any:
            t = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                acc[name] += time.perf_counter() - t

        return run

    try:
        for name, (obj, attr) in PARTS.items():
            setattr(obj, attr, wrapper(name, saved[name]))
        yield
    finally:
        for name, (obj, attr) in PARTS.items():
            setattr(obj, attr, saved[name])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.breakdown", description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=50, help="robots of the scaling benchmark (default 50)")
    ap.add_argument("--scenario", metavar="NAME", help="a shipped scenario (scenarios/NAME.toml) instead")
    ap.add_argument("--repeats", type=int, default=5, help="plans measured (default 5)")
    args = ap.parse_args(argv)
    if args.scenario:
        sc = load(args.scenario)
        problem, opts, what = sc.problem(), sc.planner.astar, args.scenario
    else:
        problem, opts, what = scaling_problem(args.n), SCALING_OPTIONS, f"N = {args.n}"
    print(machine())
    astar.plan(problem, opts, deadline(600))  # first-call costs out of the numbers
    names = list(PARTS)
    print(f"{what}: whole plan | " + " | ".join(names) + " | leader-only | (whole - steps) / leader-only")
    rows = []
    for _ in range(max(1, args.repeats)):
        acc: dict[str, float] = defaultdict(float)
        with timed_parts(acc):
            t = time.perf_counter()
            astar.plan(problem, opts, deadline(600))
            whole = time.perf_counter() - t
        t = time.perf_counter()
        astar.plan(leader_only(problem), opts, deadline(600))
        lead = time.perf_counter() - t
        rows.append([whole, *(acc[k] for k in names), lead, (whole - acc[names[0]]) / lead])
        print("   " + " | ".join(f"{v:.3f}" for v in rows[-1][:-1]) + f" | {rows[-1][-1]:.1f}x")
    med = [statistics.median(c) for c in zip(*rows, strict=True)]
    print("median: " + " | ".join(f"{v:.3f}" for v in med[:-1]) + f" | {med[-1]:.1f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
