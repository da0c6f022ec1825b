"""Where the formation-aware A* spends its time: `python -m bench.breakdown [--n N | --scenario NAME] [--repeats R]`.

Times the controller steps (the search's and the final pass's), the final pass and the closed-form
translations inside each plan of the scaling benchmark (bench.run.scaling_problem, N robots) or of
a shipped scenario (its own A* options), each plan beside a leader-only search in the same run,
and prints what the ratio to the leader-only search would be with the controller steps at zero
cost (the most a compiled step kernel could give). Prints numbers; asserts nothing.

It also measures the floor of the steps in numpy: it keeps every controller step's input from one
plan, runs the same inputs again as they ran and then joined into batches of REBATCH edges (the
same teams in the same states, fewer numpy calls), and prints the steps' time each way: what the
steps would cost if the search could always step that many edges at once.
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

import numpy as np

import formation.planning.astar as astar_module
import formation.planning.prediction as prediction
from bench.run import SCALING_OPTIONS, deadline, leader_only, load, machine, scaling_problem
from formation.planning import astar

REBATCH = (16, 64)  # edges per re-batched step call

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


@contextmanager
def kept_steps(inputs: list[tuple[Any, ...]]) -> Iterator[None]:
    """Keep the arguments of every controller step of the prediction (copies) in `inputs`."""
    saved = prediction.step_checked

    def keep(x: Any, tau: Any, model: Any, far: Any = None) -> Any:
        inputs.append((x.copy(), tau.copy(), model, None if far is None else far.copy()))
        return saved(x, tau, model, far)

    prediction.step_checked = keep
    try:
        yield
    finally:
        prediction.step_checked = saved


def rebatched(inputs: list[tuple[Any, ...]], size: int, out: list[Any] | None = None) -> float:
    """Seconds to step the kept inputs again: as they ran (size 0), or joined into calls of `size`
    edges each (one team per edge; a batched step steps each team as a call of its own would).
    With `out`, the new positions of every call are appended to it."""
    if size <= 0:
        t = time.perf_counter()
        for x, tau, model, far in inputs:
            new = prediction.step_checked(x, tau, model, far)[0]
            if out is not None:
                out.append(new)
        return time.perf_counter() - t
    model = inputs[0][2]
    assert all(i[2] is model for i in inputs), "the kept steps are of one model"
    xs = np.concatenate([i[0] for i in inputs])
    taus = np.concatenate([i[1] for i in inputs])
    # no far mask measures every robot, as an all-False one does
    fars = None
    if any(i[3] is not None for i in inputs):
        fars = np.concatenate([np.zeros(i[0].shape[:-1], dtype=bool) if i[3] is None else i[3] for i in inputs])
    t = time.perf_counter()
    for a in range(0, xs.shape[0], size):
        new = prediction.step_checked(xs[a : a + size], taus[a : a + size], model, None if fars is None else fars[a : a + size])[0]
        if out is not None:
            out.append(new)
    return time.perf_counter() - t


def print_floor(problem: Any, opts: Any) -> None:
    """The steps of one plan as they ran and re-batched (see the module docstring)."""
    inputs: list[tuple[Any, ...]] = []
    with kept_steps(inputs):
        astar.plan(problem, opts, deadline(600))
    if not inputs:
        print("steps of one plan: none (every edge was answered without the controller)")
        return
    edge_steps = sum(i[0].shape[0] for i in inputs)
    as_run = statistics.median(rebatched(inputs, 0) for _ in range(3))
    print(f"steps of one plan: {len(inputs)} calls, {edge_steps} edge-steps ({edge_steps / max(len(inputs), 1):.1f} edges per call)")
    print(f"   as they ran: {as_run:.3f} s ({1e3 * as_run / max(edge_steps, 1):.3f} ms per edge-step)")
    for size in REBATCH:
        t = statistics.median(rebatched(inputs, size) for _ in range(3))
        share = t / max(as_run, 1e-12)
        print(f"   re-batched by {size}: {t:.3f} s ({1e3 * t / max(edge_steps, 1):.3f} ms per edge-step, {share:.2f} of as run)")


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
    print_floor(problem, opts)
    return 0


if __name__ == "__main__":
    sys.exit(main())
