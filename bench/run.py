"""Planner benchmarks: `python -m bench.run [--repeats R] [--quick] [--png FILE] [--no-baseline]`.
Prints numbers; asserts nothing.

Every figure is a median of several runs (or seeds) beside a baseline measured in the same run:
the leader-only search on the same world, OMPL's RRT* (the optional `ompl` package), and the same
figures for BASELINE, the commit before the compiled kernels (its planner run from `git archive`
in a child process; skipped without git history or with --no-baseline).

1. narrow_passage A* (exact and weighted) against the baseline commit; the CBF-QP controller mode
   against the barrier mode on the same problem.
2. Formation-aware A* against leader-only A* on the same grid for N = 6, 10, 20, 50: whole plan and
   per expanded node, now and at the baseline (`--png FILE`: as a chart).
3. RRT* on narrow_passage: time from the first sample to the first solution (the set-up before it
   and the final passes until it apart), formation-aware against our leader-only, and our
   leader-only against OMPL's (same goal disc).
4. The planner service over Zenoh on loopback (router and planner processes): its first request
   against a warm one, two concurrent requests against one, and formation-aware against a
   one-robot team at N = 50 over the wire.
5. Start-up: the CLI's import, and loading the compiled kernels from numba's cache.
"""

from __future__ import annotations

import argparse
import dataclasses
import gc
import json
import math
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from formation.control import Model
from formation.geometry import Box, World
from formation.params import Safety
from formation.planning import Deadline, PlanResult, Problem, astar, rrtstar
from formation.planning.astar import AStarOptions
from formation.planning.rrtstar import RRTStarOptions
from formation.scenario import Scenario, loads
from formation.shapes import from_offsets, make

ROOT = Path(__file__).resolve().parents[1]
BASELINE = "0469354"  # the commit before the compiled kernels (issue 23's first change)
TARGETS: list[tuple[str, str, str, str]] = []  # (measure, now, baseline, target) for the closing table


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
SCALING_NS = (6, 10, 20, 50)


def scaling_problem(n: int) -> Problem:
    """N robots in one shape (a grid at 1.5 m spacing, clear of the barrier band) across the
    scaling world, with the paper's weights."""
    model = Model(scaling_world(), Safety(r_s=120.0))  # r_s large enough that condition 3 admits a grid of 50
    return Problem(model, load("narrow_passage").weights, (make("grid", n, 1.5),), (12.0, 15.0), "grid", (55.0, 15.0), None, 1.0)


def ratio(a: float, b: float) -> str:
    return f"{a / b:.1f}x" if b > 0 and np.isfinite(a) and np.isfinite(b) else "n/a"


def target(measure: str, now: str, base: str, goal: str) -> None:
    TARGETS.append((measure, now, base, goal))


# --- the baseline commit, in a child process -----------------------------------------------------

# What the child measures with the baseline's planner (its API: astar.plan / rrtstar.plan with a
# Deadline, bench.run.scaling_problem and leader_only). Prints one JSON object.
BASELINE_SCRIPT = r"""
import dataclasses, json, statistics, sys, time
from formation.control import Model
from formation.planning import Deadline, astar, rrtstar
from bench.run import SCALING_OPTIONS, leader_only, load, scaling_problem
repeats, ns, cbf = int(sys.argv[1]), [int(v) for v in sys.argv[2].split(",")], sys.argv[3] == "1"
def dl(s=600.0): return Deadline(s, time.monotonic)
def med(fn, r):
    ts = []
    for _ in range(r):
        t = time.perf_counter(); out = fn(); ts.append(time.perf_counter() - t)
    return statistics.median(ts), out
out = {}
sc = load("narrow_passage")
astar.plan(sc.problem(), sc.planner.astar, dl())
out["narrow_astar_s"], r = med(lambda: astar.plan(sc.problem(), sc.planner.astar, dl()), repeats)
out["narrow_astar_cost"] = r.cost.total
if cbf:
    m = Model(sc.world, sc.model.safety, dataclasses.replace(sc.model.control, mode="cbf"))
    out["cbf_astar_s"], _ = med(lambda: astar.plan(dataclasses.replace(sc.problem(), model=m), sc.planner.astar, dl()), 1)
out["scaling"] = {}
for n in ns:
    p = scaling_problem(n); a = leader_only(p)
    tf, rf = med(lambda: astar.plan(p, SCALING_OPTIONS, dl()), max(1, repeats // 2))
    tl, rl = med(lambda: astar.plan(a, SCALING_OPTIONS, dl()), max(1, repeats // 2))
    out["scaling"][n] = [tf, tl, rf.stats.nodes_expanded, rl.stats.nodes_expanded]
firsts, lead = [], []
for seed in range(repeats):
    opts = dataclasses.replace(sc.planner.rrtstar, seed=seed, stop_at_first=True)
    r = rrtstar.plan(sc.problem(), opts, dl(60))
    if r.ok: firsts.append(r.stats.first_solution_s)
    r = rrtstar.plan(leader_only(sc.problem()), opts, dl(60))
    if r.ok: lead.append(r.stats.first_solution_s)
out["rrt_first_s"] = statistics.median(firsts) if firsts else None
out["rrt_leader_first_s"] = statistics.median(lead) if lead else None
print(json.dumps(out))
"""


def baseline_figures(repeats: int, ns: tuple[int, ...], cbf: bool) -> dict[str, Any] | None:
    """The baseline commit's figures, measured now in a child process on its own sources."""
    with tempfile.TemporaryDirectory(prefix="bench-baseline-") as d:
        try:
            arch = subprocess.run(
                ["git", "-C", str(ROOT), "archive", BASELINE, "formation", "bench", "scenarios"], capture_output=True, timeout=60
            )
            if arch.returncode != 0:
                print(f"   (baseline {BASELINE} not measured: git archive failed: {arch.stderr.decode(errors='replace').strip()[:200]})")
                return None
            subprocess.run(["tar", "-x", "-C", d], input=arch.stdout, check=True, timeout=60)
        except (OSError, subprocess.SubprocessError) as e:
            print(f"   (baseline {BASELINE} not measured: {e})")
            return None
        env = {**os.environ, "PYTHONPATH": d}
        args = [sys.executable, "-c", BASELINE_SCRIPT, str(repeats), ",".join(map(str, ns)), "1" if cbf else "0"]
        out = subprocess.run(args, cwd=d, env=env, capture_output=True, text=True, timeout=3600)
        if out.returncode != 0:
            print(f"   (baseline {BASELINE} failed: {out.stderr.strip()[-400:]})")
            return None
        figures: dict[str, Any] = json.loads(out.stdout.strip().splitlines()[-1])
        figures["scaling"] = {int(k): v for k, v in figures["scaling"].items()}
        return figures


# --- 1. narrow_passage ---------------------------------------------------------------------------


def bench_narrow_passage(repeats: int, base: dict[str, Any] | None) -> None:
    sc = load("narrow_passage")
    print("\n## 1. narrow_passage (paper Environment 1, N = 6): A*")
    t_f, r_f = median_time(lambda: astar.plan(sc.problem(), sc.planner.astar, deadline()), repeats)
    t_l, _ = median_time(lambda: astar.plan(leader_only(sc.problem()), sc.planner.astar, deadline()), repeats)
    weighted = dataclasses.replace(sc.planner.astar, heuristic_weight=1.2)
    t_w, r_w = median_time(lambda: astar.plan(sc.problem(), weighted, deadline()), repeats)
    print(
        f"A*  exact: median {t_f:.3f} s over {repeats} runs ({r_f.status}, cost {r_f.cost.total:.2f},"
        f" {r_f.stats.nodes_expanded} nodes, {r_f.stats.edges_evaluated} edges); leader-only {t_l:.3f} s ({ratio(t_f, t_l)})"
    )
    if base is not None:
        b_s = base["narrow_astar_s"]
        print(f"    baseline {BASELINE}: {b_s:.3f} s (cost {base['narrow_astar_cost']:.2f}): {ratio(b_s, t_f)} faster now")
    target(
        "narrow_passage exact A*, faster than the baseline",
        f"{t_f:.3f} s",
        f"{base['narrow_astar_s']:.3f} s: {ratio(base['narrow_astar_s'], t_f)}" if base else "n/a",
        ">= 5x faster",
    )
    same = "the same plan" if abs(r_w.cost.total - r_f.cost.total) < 1e-6 else f"cost {r_w.cost.total:.2f} vs {r_f.cost.total:.2f}"
    print(f"A*  weighted (epsilon 1.2): median {t_w:.3f} s ({r_w.stats.nodes_expanded} nodes; {same})")
    cbf_model = Model(sc.world, sc.model.safety, dataclasses.replace(sc.model.control, mode="cbf"))
    cbf_problem = dataclasses.replace(sc.problem(), model=cbf_model)
    t_c, r_c = median_time(lambda: astar.plan(cbf_problem, sc.planner.astar, deadline()), repeats)
    what = f"{r_c.status}, cost {r_c.cost.total:.2f}, {r_c.stats.edges_evaluated} edges"
    print(f"A*  CBF-QP mode: median {t_c:.3f} s ({what}): {ratio(t_c, t_f)} the barrier mode")
    b_cbf = base.get("cbf_astar_s") if base else None
    if b_cbf:
        print(f"    baseline {BASELINE}: {b_cbf:.2f} s, {ratio(b_cbf, base['narrow_astar_s'])} its barrier mode")  # type: ignore[index]
    target(
        "CBF-QP mode / barrier mode, narrow_passage A*",
        f"{ratio(t_c, t_f)} ({t_c:.3f} / {t_f:.3f} s)",
        f"{ratio(b_cbf, base['narrow_astar_s'])} ({b_cbf:.2f} / {base['narrow_astar_s']:.2f} s)" if base and b_cbf else "n/a",
        "<= 5x",
    )


# --- 2. scaling ----------------------------------------------------------------------------------


class ScalingRow(NamedTuple):
    """Section 2's medians for one N, now and at the baseline commit (nan where not measured)."""

    n: int
    formation_s: float
    leader_s: float
    per_node: float  # the ratio per expanded node
    base_formation_s: float = math.nan
    base_leader_s: float = math.nan
    base_per_node: float = math.nan


PAPER_RATIO, GOAL_RATIO, GOAL_PER_NODE = 5.0, 3.0, 2.0


def bench_scaling(ns: tuple[int, ...], repeats: int, base: dict[str, Any] | None) -> list[ScalingRow]:
    """The paper's claim is about the neighbour-generating step, so both searches use one shape and
    the same grid (`scaling_problem`); the per-node ratio is the cost of predicting the followers.
    Returns the medians, a row per N."""
    print("\n## 2. formation-aware A* vs leader-only A* on the same grid (resolution 1 m, one shape: grid at 1.5 m)")
    print("   N | formation A* (s) | leader-only (s) | ratio | per node | nodes (formation / leader)", end="")
    print(" | baseline: formation, leader-only, ratio, per node")
    rows: list[ScalingRow] = []
    for n in ns:
        problem = scaling_problem(n)
        alone = leader_only(problem)
        t_f, r_f = median_time(lambda: astar.plan(problem, SCALING_OPTIONS, deadline(600)), repeats)  # noqa: B023 (called at once)
        t_l, r_l = median_time(lambda: astar.plan(alone, SCALING_OPTIONS, deadline(600)), repeats)  # noqa: B023
        per_node = (t_f / max(r_f.stats.nodes_expanded, 1)) / (t_l / max(r_l.stats.nodes_expanded, 1))
        b = base["scaling"].get(n) if base else None
        b_txt = "n/a"
        if b is not None:
            b_pn = (b[0] / max(b[2], 1)) / (b[1] / max(b[3], 1))
            b_txt = f"{b[0]:.3f} s, {b[1]:.3f} s, {b[0] / b[1]:.1f}x, {b_pn:.1f}x"
        nodes = f"{r_f.stats.nodes_expanded:>6} / {r_l.stats.nodes_expanded:<6}"
        print(f"{n:4d} | {t_f:16.3f} | {t_l:15.3f} | {t_f / t_l:4.1f}x | {per_node:7.1f}x | {nodes:26s} | {b_txt}")
        rows.append(ScalingRow(n, t_f, t_l, per_node, *((b[0], b[1], b_pn) if b is not None else ())))
        why = ""
        if b is not None and t_f / t_l > GOAL_RATIO and t_f < b[0]:
            why = f"; formation-aware {ratio(b[0], t_f)} faster, leader-only {ratio(b[1], t_l)} faster than the baseline"
        target(
            f"formation-aware / leader-only A*, N = {n}",
            f"{t_f / t_l:.1f}x ({t_f:.3f} / {t_l:.3f} s){why}",
            f"{b[0] / b[1]:.1f}x ({b[0]:.3f} / {b[1]:.3f} s)" if b else "n/a",
            "<= 3x",
        )
        target(f"the same per expanded node, N = {n}", f"{per_node:.1f}x", b_txt.split(", ")[-1] if b else "n/a", "<= 2x")
    print(f"   (paper: about {PAPER_RATIO:g}x up to 50 agents; our goal: at most {GOAL_RATIO:g}x at every N)")
    return rows


def scaling_chart(rows: list[ScalingRow], path: Path, host: str) -> None:
    """The plan times against N, now and at the baseline (left, log scale), and the ratios whole and
    per expanded node against the goals and the paper's 5x (right)."""
    from launcher.figure import plt  # the project's matplotlib, set up without a display

    ns = [r.n for r in rows]
    base = any(math.isfinite(r.base_formation_s) for r in rows)
    fig, (left, right) = plt.subplots(1, 2, figsize=(10, 4.2))
    left.plot(ns, [r.formation_s for r in rows], "o-", color="tab:blue", label="formation-aware A*")
    left.plot(ns, [r.leader_s for r in rows], "s-", color="0.3", label="leader-only A* (same grid)")
    if base:
        left.plot(ns, [r.base_formation_s for r in rows], "o--", color="tab:blue", alpha=0.45, label=f"formation-aware at {BASELINE}")
        left.plot(ns, [r.base_leader_s for r in rows], "s--", color="0.3", alpha=0.45, label=f"leader-only at {BASELINE}")
    left.set_yscale("log")
    left.set_xlabel("robots N")
    left.set_ylabel("plan time, median (s, log scale)")
    left.legend(fontsize=7)
    right.plot(ns, [r.formation_s / r.leader_s for r in rows], "o-", color="tab:red", label="whole plan")
    right.plot(ns, [r.per_node for r in rows], "^-", color="tab:orange", label="per expanded node")
    if base:
        right.plot(
            ns, [r.base_formation_s / r.base_leader_s for r in rows], "o--", color="tab:red", alpha=0.4, label=f"whole, at {BASELINE}"
        )
        right.plot(ns, [r.base_per_node for r in rows], "^--", color="tab:orange", alpha=0.4, label=f"per node, at {BASELINE}")
    right.axhline(PAPER_RATIO, color="0.5", ls=":", label=f"paper: about {PAPER_RATIO:g}x")
    right.axhline(GOAL_RATIO, color="tab:red", ls=(0, (1, 3)), lw=1, label=f"goal, whole: {GOAL_RATIO:g}x")
    right.axhline(GOAL_PER_NODE, color="tab:orange", ls=(0, (1, 3)), lw=1, label=f"goal, per node: {GOAL_PER_NODE:g}x")
    right.set_xlabel("robots N")
    right.set_ylabel("formation-aware / leader-only")
    right.set_ylim(0, max([6.0, *(r.base_per_node for r in rows if math.isfinite(r.base_per_node))]) * 1.05)
    right.legend(fontsize=7, ncol=2)
    for ax in (left, right):
        ax.set_xticks(ns)
        ax.grid(alpha=0.3)
    fig.suptitle(f"formation-aware A* against leader-only A* (scaling world, one shape), now and before the kernels\n{host}", fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, format="png")  # exactly at path, whatever its suffix (without one, matplotlib would add ".png")
    plt.close(fig)


# --- 3. RRT* -------------------------------------------------------------------------------------


def search_s(r: PlanResult) -> float | None:
    """A first solution's time from the first sample, without the set-up and the final passes."""
    st = r.stats
    return None if st.first_solution_s is None else st.first_solution_s - st.setup_s - st.first_pass_s


def bench_rrtstar(repeats: int, budget_s: float, base: dict[str, Any] | None) -> None:
    sc = load("narrow_passage")
    print(f"\n## 3. RRT* on narrow_passage: the first solution, seeds 0..{repeats - 1}")
    rows: dict[str, list[PlanResult]] = {"formation-aware": [], "leader-only": []}
    for seed in range(repeats):
        opts = dataclasses.replace(sc.planner.rrtstar, seed=seed, stop_at_first=True)
        rows["formation-aware"].append(rrtstar.plan(sc.problem(), opts, deadline(60)))
        lead_opts = RRTStarOptions(seed=seed, stop_at_first=True, eta=2.0)
        rows["leader-only"].append(rrtstar.plan(leader_only(sc.problem()), lead_opts, deadline(60)))
    med: dict[str, dict[str, float]] = {}
    for name, rs in rows.items():
        ok = [r for r in rs if r.ok and r.stats.first_solution_s is not None]
        if not ok:
            print(f"{name}: no first solution")
            continue
        m = {
            "search": statistics.median(search_s(r) or 0.0 for r in ok),
            "setup": statistics.median(r.stats.setup_s for r in ok),
            "pass": statistics.median(r.stats.first_pass_s for r in ok),
            "whole": statistics.median(r.stats.first_solution_s or 0.0 for r in ok),
            "samples": statistics.median(r.stats.iterations for r in ok),
        }
        med[name] = m
        print(
            f"{name:16s} first sample -> first solution {m['search'] * 1e3:7.1f} ms ({m['samples']:g} samples);"
            f" set-up before it {m['setup'] * 1e3:6.1f} ms, final passes {m['pass'] * 1e3:6.1f} ms; whole {m['whole'] * 1e3:7.1f} ms"
            f" ({len(rs) - len(ok)} seeds without one)"
        )
    if len(med) == 2:
        f, g = med["formation-aware"], med["leader-only"]
        b = (
            f"{base['rrt_first_s'] / base['rrt_leader_first_s']:.1f}x (whole)"
            if base and base.get("rrt_first_s") and base.get("rrt_leader_first_s")
            else "n/a"
        )
        target(
            "RRT* first solution, formation-aware / our leader-only",
            f"{ratio(f['search'], g['search'])} from the first sample; {ratio(f['whole'], g['whole'])} whole",
            b,
            "<= 3x",
        )
    try:
        from bench.ompl_leader import ompl_rrtstar_leader
    except ImportError as e:
        print(f"OMPL: skipped, the optional package is not installed ({e}): pip install '.[bench]'")
        target("RRT* first solution, our leader-only / OMPL's", "n/a (no ompl)", "n/a", "<= 2x")
        return
    problem = leader_only(sc.problem())
    om = []
    for seed in range(repeats):
        o = ompl_rrtstar_leader(sc.world, problem.start, problem.goal, problem.goal_tolerance, sc.model.clear.c_s, budget_s, seed)
        if o["first_solution_s"] is not None:
            om.append(o["first_solution_s"])
    if om and "leader-only" in med:
        ours = med["leader-only"]["search"]
        o_med = statistics.median(om)
        print(f"OMPL RRT* (leader alone, the same goal disc): first solution {o_med * 1e3:.1f} ms", end="")
        print(f"; ours from the first sample {ours * 1e3:.1f} ms ({ratio(ours, o_med)})")
        target(
            "RRT* first solution, our leader-only / OMPL's (from the first sample)",
            f"{ratio(ours, o_med)} ({ours * 1e3:.1f} / {o_med * 1e3:.1f} ms)",
            "about 6x (set-up included)",
            "<= 2x",
        )


# --- 4. the planner service over Zenoh -----------------------------------------------------------


def request_of(problem: Problem, rid: str, options: AStarOptions, time_limit_s: float = 120.0) -> Any:
    """A PlanRequest for an A* problem (what a leader would send for it)."""
    from protocol.convert import to_obstacle
    from protocol.messages import CONTROL_FIELDS, FormationSpec, PlanRequest

    m = problem.model
    return PlanRequest(
        request_id=rid,
        algorithm="astar",
        n_agents=problem.n,
        start=problem.start,
        start_formation=problem.start_formation,
        goal=problem.goal,
        formations=tuple(FormationSpec(f.name, tuple((float(a), float(b)) for a, b in f.offsets)) for f in problem.library),
        obstacles=tuple(to_obstacle(b) for b in m.world.obstacles),
        bounds=(tuple(m.world.bounds[0]), tuple(m.world.bounds[1])),
        robot_size=tuple(m.world.robot.size),
        safety={k: getattr(m.safety, k) for k in ("r_c", "d_s", "d_c", "r_s", "o_s")},
        weights=dataclasses.asdict(problem.weights),
        resolution=options.resolution,
        time_limit_s=time_limit_s,
        seed=0,
        goal_tolerance=problem.goal_tolerance,
        control={k: float(getattr(m.control, k)) for k in CONTROL_FIELDS},
    )


class Service:
    """A router and a planner process (--workers 2) on a free loopback port, and a client session."""

    def __init__(self, tmp: Path) -> None:
        from launcher.run_cmd import free_port
        from protocol.bus import Bus
        from protocol.config import BusOptions

        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.fleet = f"bench{os.getpid()}"
        env = {**os.environ, "PYTHONPATH": str(ROOT), "RERUN_TELEMETRY_ENABLED": "false"}
        cli = [sys.executable, "-m", "launcher.cli"]
        self.logs = [open(tmp / f"{role}.log", "wb") for role in ("router", "planner")]  # noqa: SIM115 (closed in close)
        self.procs = [
            subprocess.Popen([*cli, "router", "-l", self.endpoint], stdout=self.logs[0], stderr=subprocess.STDOUT, env=env, cwd=ROOT),
        ]
        self.bus = Bus(BusOptions(connect=(self.endpoint,), fleet=self.fleet, connect_timeout_s=30.0), "tool")
        t0 = time.monotonic()
        self.procs.append(
            subprocess.Popen(
                [*cli, "planner", "-e", self.endpoint, "--fleet", self.fleet, "--workers", "2", "--keep-failed", ""],
                stdout=self.logs[1],
                stderr=subprocess.STDOUT,
                env=env,
                cwd=ROOT,
            )
        )
        if not self.bus.wait_queryable(self.bus.keys.plan, 180.0):
            raise RuntimeError(f"the planner never came up: see {tmp / 'planner.log'}")
        self.start_s = time.monotonic() - t0

    def ask(self, req: Any) -> tuple[float, Any]:
        """One request's round trip (s: from encoding the request to holding the decoded answer, as
        a leader does) and its answer."""
        from protocol.codec import decode_as, encode
        from protocol.messages import PlanError, PlanReply

        t0 = time.perf_counter()
        replies = list(self.bus.session.get(self.bus.keys.plan, payload=encode(req), timeout=600.0))
        r = replies[0]
        if r.ok is not None:
            out: Any = decode_as(r.ok.payload.to_bytes(), PlanReply)
        else:
            assert r.err is not None
            out = decode_as(r.err.payload.to_bytes(), PlanError)
        return time.perf_counter() - t0, out

    def close(self) -> None:
        self.bus.close()
        for p in reversed(self.procs):
            p.terminate()
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()
        for f in self.logs:
            f.close()


def bench_service(repeats: int) -> None:
    print("\n## 4. the planner service over Zenoh on loopback (router and planner processes, --workers 2)")
    sc = load("narrow_passage")
    req = request_of(sc.problem(), "first", sc.planner.astar, 60.0)
    gc.collect()  # this process decodes the replies as a leader does, whose start-up heap is frozen (launcher.roles)
    gc.freeze()
    with tempfile.TemporaryDirectory(prefix="bench-service-") as d:
        svc = Service(Path(d))
        try:
            first, _ = svc.ask(req)
            warm = statistics.median(svc.ask(dataclasses.replace(req, request_id=f"warm-{i}"))[0] for i in range(repeats))
            print(f"up in {svc.start_s:.1f} s (its workers load the kernels first)", end="")
            print(f"; first request {first:.3f} s, warm {warm:.3f} s ({ratio(first, warm)})")
            target("the planner service's first request / a warm one", f"{ratio(first, warm)} ({first:.3f} / {warm:.3f} s)", "-", "<= 2x")
            one = warm
            pairs = []
            for i in range(repeats):
                t0 = time.perf_counter()
                ts = [threading.Thread(target=svc.ask, args=(dataclasses.replace(req, request_id=f"pair-{i}-{k}"),)) for k in range(2)]
                for t in ts:
                    t.start()
                for t in ts:
                    t.join()
                pairs.append(time.perf_counter() - t0)
            two = statistics.median(pairs)
            print(f"two concurrent requests: both answered in {two:.3f} s against {one:.3f} s for one ({ratio(two, one)})")
            target("two concurrent plan requests / one", f"{ratio(two, one)} ({two:.3f} / {one:.3f} s)", "-", "<= 1.3x")
            team = request_of(scaling_problem(50), "n50", SCALING_OPTIONS, 600.0)
            alone = request_of(leader_only(scaling_problem(50)), "n1", SCALING_OPTIONS, 600.0)
            svc.ask(team)
            t_team = [svc.ask(dataclasses.replace(team, request_id=f"n50-{i}")) for i in range(max(1, repeats // 2))]
            t_alone = [svc.ask(dataclasses.replace(alone, request_id=f"n1-{i}")) for i in range(max(1, repeats // 2))]
            a = statistics.median(t for t, _ in t_team)
            b = statistics.median(t for t, _ in t_alone)
            pa = statistics.median(float(r.stats.get("time_s", 0.0)) for _, r in t_team if hasattr(r, "stats"))
            pb = statistics.median(float(r.stats.get("time_s", 0.0)) for _, r in t_alone if hasattr(r, "stats"))
            print(f"N = 50 over the wire (scaling world): round trip {a:.3f} s against {b:.3f} s for a one-robot team", end="")
            print(f" ({ratio(a, b)}); the planner's own {pa:.3f} / {pb:.3f} s")
            target("N = 50 over the wire, formation-aware / one-robot team", f"{ratio(a, b)} ({a:.3f} / {b:.3f} s)", "-", "<= 3x")
        finally:
            svc.close()


# --- 5. start-up ---------------------------------------------------------------------------------


def bench_startup(repeats: int) -> None:
    print("\n## 5. start-up: the CLI, the planning stack's import and the kernels' cache load (each a fresh process)")
    env = {**os.environ, "PYTHONPATH": str(ROOT)}

    def child(code: str) -> float:
        out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True, timeout=600, check=True)
        return float(out.stdout.strip().splitlines()[-1])

    def wall(*args: str) -> float:
        t = time.perf_counter()
        subprocess.run([sys.executable, *args], cwd=ROOT, env=env, capture_output=True, timeout=600, check=True)
        return time.perf_counter() - t

    def med_child(code: str) -> float:
        return statistics.median(child(code) for _ in range(repeats))

    bare = statistics.median(wall("-c", "pass") for _ in range(repeats))
    cli = statistics.median(wall("-m", "launcher.cli", "--help") for _ in range(repeats))
    clock = "import time; t = time.perf_counter(); "
    numba_s = med_child(clock + "import numba; print(time.perf_counter() - t)")
    modules = "formation.planning.astar, formation.planning.rrtstar, formation.scenario"
    stack = med_child(clock + f"import {modules}; print(time.perf_counter() - t)")
    load_s = med_child("import time; import formation.warmup as w; t = time.perf_counter(); w.warm(); print(time.perf_counter() - t)")
    print(f"formation --help (python -m launcher.cli --help), whole process: {cli:.2f} s (python itself: {bare:.2f} s)")
    print(f"import of the planning stack (astar, rrtstar, scenario): {stack:.2f} s, of which numba's own import {numba_s:.2f} s")
    print(f"loading every kernel from the cache (formation.warmup): {load_s:.2f} s")
    print("   (compiling them, the first time after an install or an edit of formation/kernels: about a minute; scripts/setup.sh does it)")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=5, help="runs (or seeds) per measurement (default 5)")
    ap.add_argument("--quick", action="store_true", help="fewer repeats, N = 6 and 20 only, no baseline CBF plan")
    ap.add_argument("--budget", type=float, default=2.0, help="OMPL's time budget per seed (s)")
    ap.add_argument("--png", type=Path, metavar="FILE", help="also draw the scaling comparison (section 2) to FILE")
    ap.add_argument("--no-baseline", action="store_true", help=f"do not measure the baseline commit {BASELINE}")
    ap.add_argument("--only", choices=["narrow", "scaling", "rrtstar", "service", "startup"], action="append", help="only these sections")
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
    ns = (6, 20) if args.quick else SCALING_NS
    only = set(args.only or ["narrow", "scaling", "rrtstar", "service", "startup"])
    host = machine()
    print(f"# planner benchmarks\nmachine: {host}\ndate: {time.strftime('%Y-%m-%d %H:%M %Z')}")
    from formation.warmup import warm

    warm()  # the kernels loaded before anything is timed (section 5 times the loading itself)
    base = None
    if not args.no_baseline and only & {"narrow", "scaling", "rrtstar"}:
        print(f"baseline: commit {BASELINE} (before the compiled kernels), measured now in a child process ...", flush=True)
        base = baseline_figures(repeats, ns, cbf=not args.quick)
    if "narrow" in only:
        bench_narrow_passage(repeats, base)
    rows = bench_scaling(ns, max(1, repeats // 2 + 1), base) if "scaling" in only else []
    if "rrtstar" in only:
        bench_rrtstar(max(repeats, 5), args.budget, base)
    if "service" in only:
        bench_service(repeats)
    if "startup" in only:
        bench_startup(min(repeats, 3))
    if args.png is not None and rows:
        scaling_chart(rows, args.png, host)
        print(f"\nchart: {args.png}")
    if TARGETS:
        print(f"\n## the targets (now: this run; baseline: commit {BASELINE} in this run)")
        w = max(len(t[0]) for t in TARGETS)
        for measure, now, b, goal in TARGETS:
            print(f"   {measure:{w}s} | now {now} | baseline {b} | target {goal}")
    return 0


if __name__ == "__main__":
    code = main()
    if "ompl" in sys.modules:  # OMPL's nanobind bindings print a page of "leaked instance" lines at interpreter exit
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    sys.exit(code)
