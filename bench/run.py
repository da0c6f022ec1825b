"""Planner benchmarks: `python -m bench.run [--repeats R] [--quick]`. Prints numbers; asserts nothing.

1. narrow_passage: A* plan time and RRT* time to first solution (medians), each beside the
   leader-only planner on the same world measured in the same run, and RRT*'s whole anytime plan
   (the scenario's samples and time limit, as `formation plan` runs it).
2. Formation-aware A* against leader-only A* on the same grid for N = 6, 10, 20, 50
   (`--png FILE`: also as a chart of both times and their ratio against N).
3. RRT* (leader only) against OMPL's RRT* on the leader-only version of narrow_passage: time to first
   solution and path length after a fixed budget (needs the optional `ompl` package: pip install '.[bench]').
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from formation.control import Model
from formation.geometry import Box, World
from formation.params import Safety
from formation.planning import Deadline, PlanResult, Problem, astar, rrtstar
from formation.planning.astar import AStarOptions
from formation.planning.rrtstar import RRTStarOptions
from formation.planning.summary import path_length
from formation.scenario import Scenario, loads
from formation.shapes import from_offsets, make

ROOT = Path(__file__).resolve().parents[1]


def machine() -> str:
    cpu = "unknown CPU"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{cpu}, {os.cpu_count()} cores, Python {platform.python_version()}, numpy {np.__version__}"


def timed(fn: Callable[[], PlanResult]) -> tuple[float, PlanResult]:
    t0 = time.perf_counter()
    r = fn()
    return time.perf_counter() - t0, r


def median_time(fn: Callable[[], PlanResult], repeats: int) -> tuple[float, PlanResult]:
    times, last = [], None
    for _ in range(repeats):
        t, last = timed(fn)
        times.append(t)
    assert last is not None
    return statistics.median(times), last


def leader_only(problem: Problem) -> Problem:
    """The same world and start/goal for the leader alone (the paper's 'A* for only the leader')."""
    lead = from_offsets("leader", [[0.0, 0.0]])
    return Problem(problem.model, problem.weights, (lead,), problem.start, "leader", problem.goal, None, problem.goal_tolerance)


def load(name: str) -> Scenario:
    path = ROOT / "scenarios" / f"{name}.toml"
    return loads(path.read_text(), str(path))


def deadline(s: float = 120.0) -> Deadline:
    return Deadline(s, time.monotonic)


def bench_narrow_passage(repeats: int) -> None:
    sc = load("narrow_passage")
    print("\n## narrow_passage (paper Environment 1, N = 6)")
    t_f, r_f = median_time(lambda: astar.plan(sc.problem(), sc.planner.astar, deadline()), repeats)
    t_l, r_l = median_time(lambda: astar.plan(leader_only(sc.problem()), sc.planner.astar, deadline()), repeats)
    weighted = dataclasses.replace(sc.planner.astar, heuristic_weight=1.2)
    t_w, r_w = median_time(lambda: astar.plan(sc.problem(), weighted, deadline()), repeats)
    print(
        f"A*  formation-aware: median {t_f:.3f} s over {repeats} runs"
        f" ({r_f.status}, {r_f.stats.nodes_expanded} nodes, {r_f.stats.edges_evaluated} edges)   (target: <= 1 s)"
    )
    print(f"A*  leader-only:     median {t_l:.3f} s ({r_l.status}, {r_l.stats.nodes_expanded} nodes)   ratio {t_f / t_l:.1f}x")
    same = "the same plan" if abs(r_w.cost.total - r_f.cost.total) < 1e-6 else f"cost {r_w.cost.total:.2f} vs {r_f.cost.total:.2f}"
    print(f"A*  weighted (epsilon 1.2): median {t_w:.3f} s ({r_w.stats.nodes_expanded} nodes; {same})")
    firsts, fails = [], 0
    lead_firsts: list[float] = []
    samples: list[int] = []
    whole: list[float] = []
    costs: list[float] = []
    for seed in range(repeats):
        opts = dataclasses.replace(sc.planner.rrtstar, seed=seed, stop_at_first=True)
        r = rrtstar.plan(sc.problem(), opts, deadline(60))
        if r.ok and r.stats.first_solution_s is not None:
            firsts.append(r.stats.first_solution_s)
            samples.append(r.stats.iterations)
        else:
            fails += 1
        rl = rrtstar.plan(leader_only(sc.problem()), opts, deadline(60))
        if rl.ok and rl.stats.first_solution_s is not None:
            lead_firsts.append(rl.stats.first_solution_s)
        # the whole anytime plan as `formation plan` runs it: the scenario's samples and time limit
        t0 = time.perf_counter()
        rw = rrtstar.plan(sc.problem(), dataclasses.replace(sc.planner.rrtstar, seed=seed), deadline(sc.planner.time_limit_s))
        if rw.ok:
            whole.append(time.perf_counter() - t0)
            costs.append(rw.cost.total)
    med = f"median {statistics.median(firsts):.3f} s (min {min(firsts):.3f}, max {max(firsts):.3f})" if firsts else "no solution"
    print(f"RRT* formation-aware first solution: {med} over seeds 0..{repeats - 1}   (target: <= 2 s)")
    if samples:
        print(f"     median {statistics.median(samples):g} samples to it (min {min(samples)}, max {max(samples)})")
    print(f"     {fails} seed(s) without a solution in {sc.planner.rrtstar.max_iterations} samples")
    if lead_firsts:
        print(f"RRT* leader-only first solution:     median {statistics.median(lead_firsts):.3f} s")
    if whole:
        print(
            f"RRT* formation-aware whole plan ({sc.planner.rrtstar.max_iterations} samples or {sc.planner.time_limit_s:g} s):"
            f" median {statistics.median(whole):.3f} s, cost {statistics.median(costs):.2f} over {len(whole)} seed(s)"
        )


def scaling_world() -> World:
    """60 x 30 m with clutter along both sides and two boxes in the lane (a 7 m wide team fits)."""
    rng = np.random.default_rng(11)
    boxes = []
    for i in range(14):
        x = 8 + i * 3.5
        boxes.append(Box(f"s{i}", (x, float(rng.uniform(1.5, 4.0)), 1.0), (2.0, 2.0, 2.0), float(rng.uniform(0, 1.5))))
        boxes.append(Box(f"n{i}", (x + 1.5, float(rng.uniform(26.0, 28.5)), 1.0), (2.0, 2.0, 2.0), float(rng.uniform(0, 1.5))))
    boxes.append(Box("lane-1", (22.0, 12.0, 1.0), (3.0, 3.0, 2.0)))
    boxes.append(Box("lane-2", (38.0, 19.0, 1.0), (3.0, 3.0, 2.0)))
    return World(((0.0, 0.0), (60.0, 30.0)), tuple(boxes))


SCALING_OPTIONS = AStarOptions(resolution=1.0)


def scaling_problem(n: int) -> Problem:
    """N robots in one shape (a grid at 1.5 m spacing, clear of the barrier band) across the
    scaling world, with the paper's weights."""
    model = Model(scaling_world(), Safety(r_s=120.0))  # r_s large enough that condition 3 admits a grid of 50
    return Problem(model, load("narrow_passage").weights, (make("grid", n, 1.5),), (12.0, 15.0), "grid", (55.0, 15.0), None, 1.0)


ScalingRow = tuple[int, float, float]  # N, formation-aware A* (s), leader-only A* (s)
PAPER_RATIO, GOAL_RATIO = 5.0, 3.0


def bench_scaling(ns: list[int], repeats: int) -> list[ScalingRow]:
    """The paper's claim is about the neighbour-generating step, so both searches use one shape and
    the same grid (`scaling_problem`); the per-node ratio is the cost of predicting the followers.
    Returns the medians, a row per N."""
    print("\n## formation-aware A* vs leader-only A* on the same grid (resolution 1 m, one shape: grid at 1.5 m)")
    print("   N | formation A* (s) | leader-only A* (s) | ratio | nodes (formation / leader) | per-node ratio | status")
    opts = SCALING_OPTIONS
    rows: list[ScalingRow] = []
    for n in ns:
        problem = scaling_problem(n)
        alone = leader_only(problem)
        t_f, r_f = median_time(lambda: astar.plan(problem, opts, deadline(600)), repeats)  # noqa: B023 (called at once)
        t_l, r_l = median_time(lambda: astar.plan(alone, opts, deadline(600)), repeats)  # noqa: B023
        nodes = f"{r_f.stats.nodes_expanded:>10} / {r_l.stats.nodes_expanded:<10}"
        per_node = (t_f / max(r_f.stats.nodes_expanded, 1)) / (t_l / max(r_l.stats.nodes_expanded, 1))
        print(f"{n:4d} | {t_f:16.3f} | {t_l:18.3f} | {t_f / t_l:5.1f}x | {nodes}     | {per_node:13.1f}x | {r_f.status}")
        rows.append((n, t_f, t_l))
    ran = "" if 50 in ns else f" (not measured here: this run had N = {', '.join(map(str, ns))} only)"
    print(f"   (paper: about {PAPER_RATIO:g}x up to 50 agents; our goal: at most {GOAL_RATIO:g}x at N = 50{ran})")
    return rows


def scaling_chart(rows: list[ScalingRow], path: Path, host: str) -> None:
    """Both plan times against N (left) and their ratio against the paper's 5x and the 3x goal (right)."""
    from launcher.figure import plt  # the project's matplotlib, set up without a display

    ns = [r[0] for r in rows]
    fig, (left, right) = plt.subplots(1, 2, figsize=(10, 4))
    left.plot(ns, [r[1] for r in rows], "o-", color="tab:blue", label="formation-aware A*")
    left.plot(ns, [r[2] for r in rows], "s--", color="0.4", label="leader-only A* (same grid)")
    left.set_xlabel("robots N")
    left.set_ylabel("plan time, median (s)")
    left.set_ylim(bottom=0)
    left.legend(fontsize=8)
    right.plot(ns, [r[1] / r[2] for r in rows], "o-", color="tab:red", label="measured ratio")
    right.axhline(PAPER_RATIO, color="0.5", ls=":", label=f"paper: about {PAPER_RATIO:g}x")
    right.axhline(GOAL_RATIO, color="tab:green", ls="--", label=f"goal: at most {GOAL_RATIO:g}x at N = 50")
    right.set_xlabel("robots N")
    right.set_ylabel("formation-aware / leader-only")
    right.set_ylim(bottom=0)
    right.legend(fontsize=8)
    for ax in (left, right):
        ax.set_xticks(ns)
        ax.grid(alpha=0.3)
    fig.suptitle(f"formation-aware A* against leader-only A* (scaling world, one shape)\n{host}", fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, format="png")  # exactly at path, whatever its suffix (without one, matplotlib would add ".png")
    plt.close(fig)


def bench_ompl(repeats: int, budget_s: float) -> None:
    print(f"\n## leader-only RRT* vs OMPL RRT* (narrow_passage world, leader alone, budget {budget_s:.1f} s)")
    try:
        from bench.ompl_leader import ompl_rrtstar_leader
    except ImportError as e:
        print(f"skipped: OMPL is not available ({e}); install it with: pip install '.[bench]'")
        return
    sc = load("narrow_passage")
    problem = leader_only(sc.problem())
    ours_first, ours_len, om_first, om_len = [], [], [], []
    for seed in range(repeats):
        opts = RRTStarOptions(seed=seed, stop_at_first=True, eta=2.0)
        r = rrtstar.plan(problem, opts, deadline(60))
        if r.ok and r.stats.first_solution_s is not None:
            ours_first.append(r.stats.first_solution_s)
        r2 = rrtstar.plan(
            problem, dataclasses.replace(opts, stop_at_first=False, max_iterations=100_000), Deadline(budget_s, time.monotonic)
        )
        if r2.ok:
            ours_len.append(path_length(r2.waypoints))
        o = ompl_rrtstar_leader(sc.world, problem.start, problem.goal, problem.goal_tolerance, sc.model.clear.c_s, budget_s, seed)
        if o["first_solution_s"] is not None:
            om_first.append(o["first_solution_s"])
        if o["cost_after_budget"] is not None:
            om_len.append(o["cost_after_budget"])

    def med(v: list[float]) -> str:
        return f"{statistics.median(v):.3f}" if v else "n/a"

    print(f"first solution (s), median of {repeats}: ours {med(ours_first)}   OMPL {med(om_first)}   ratio {_ratio(ours_first, om_first)}")
    print(f"path length after {budget_s:.1f} s (m), median: ours {med(ours_len)}   OMPL {med(om_len)}   (straight line 26.0 m)")


def _ratio(a: list[float], b: list[float]) -> str:
    if not a or not b:
        return "n/a"
    return f"{statistics.median(a) / statistics.median(b):.1f}x"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=5, help="runs (or seeds) per measurement (default 5)")
    ap.add_argument("--quick", action="store_true", help="fewer repeats and N = 6, 20 only")
    ap.add_argument("--budget", type=float, default=2.0, help="RRT* budget for the OMPL comparison (s)")
    ap.add_argument("--png", type=Path, metavar="FILE", help="also draw the scaling comparison (section 2) to FILE")
    args = ap.parse_args(argv)
    if args.repeats < 1:
        ap.error(f"--repeats {args.repeats}: must be at least 1")
    if args.png is not None:
        from launcher.tool import check_writable

        try:
            check_writable(args.png, "--png")
        except ValueError as e:
            ap.error(str(e))
    repeats = 2 if args.quick else args.repeats
    host = machine()
    print(f"# planner benchmarks\nmachine: {host}")
    bench_narrow_passage(repeats)
    rows = bench_scaling([6, 20] if args.quick else [6, 10, 20, 50], max(1, repeats // 2))
    bench_ompl(repeats, args.budget)
    if args.png is not None:
        scaling_chart(rows, args.png, host)
        print(f"\nchart: {args.png}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
