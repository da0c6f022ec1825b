"""OMPL's RRT* on the leader alone: the baseline for the leader-only RRT* benchmark (needs the optional `ompl` package).

A 2-D point in a RealVectorStateSpace bounded by `world.bounds` is planned with `ompl.geometric.RRTstar` (path length
objective, goal = disc of radius `goal_tolerance`, range 2 m, motions checked every 0.02 m). Written for the nanobind
bindings of OMPL 2.x (`pip install ompl`); a state is valid iff the robot box at it is inside the bounds and has
clearance >= c_s. One run of `budget_s` gives both numbers: the time of the first exact solution is read by the
termination condition, which OMPL evaluates once per RRT* iteration, and the cost is that of the best path at the end.
"""

from __future__ import annotations

import itertools
import math
import time
from collections.abc import Sequence
from typing import Any, cast

import numpy as np
from ompl import base as ob
from ompl import geometric as og
from ompl import util as ou

from formation.geometry import World

MOTION_STEP_M = 0.02  # motion-check resolution along edges
RANGE_M = 2.0  # RRT* maximum edge length
_ZERO_SEED = 2**32 - 1  # OMPL refuses seed 0 (it keeps the old seed, so runs stop being reproducible); use this instead


class _SegmentValidator(ob.MotionValidator):
    """Checks a motion at the same states as OMPL's DiscreteMotionValidator (the end state and the interior states
    j / n, n = space.validSegmentCount) but with one vectorised world call per motion instead of one Python callback per
    state, which is about 10-20x faster here. Only the two-state checkMotion is provided, the one RRT* uses."""

    def __init__(self, si: ob.SpaceInformation, space: ob.RealVectorStateSpace, world: World, c_s: float) -> None:
        super().__init__(si)
        self._space = space  # not `si`: holding it would make a reference cycle through C++ that Python cannot collect
        self._world = world
        self._c_s = c_s

    def checkMotion(self, s1: ob.State, s2: ob.State) -> bool:  # OMPL's name
        a = np.array(cast(ob.RealVectorStateType, s1)[0:2])
        b = np.array(cast(ob.RealVectorStateType, s2)[0:2])
        n = max(1, self._space.validSegmentCount(s1, s2))
        p = a + np.arange(1, n + 1)[:, None] / n * (b - a)  # s1 is valid already (OMPL's convention)
        return bool(np.all(self._world.in_bounds(p)) and np.all(self._world.clearance(p) >= self._c_s))


def _seed_ompl(seed: int) -> None:
    """Seed OMPL's global seed generator; every RNG created afterwards (planner, samplers) draws its seed from it.

    After the first RNG of the process exists OMPL logs "Random number generation already started. Changing seed now
    will not lead to deterministic sampling." It still reseeds the generator, so new planners are reproducible (checked:
    same seed -> same iterations and cost, in one process in any order and across processes); only RNGs created before
    the call keep their streams. The message is silenced for that reason.
    """
    if not 0 <= seed < 2**32:
        raise ValueError(f"seed must be in [0, 2**32), got {seed}")
    level = ou.getLogLevel()
    ou.setLogLevel(ou.LOG_NONE)
    try:
        ou.RNG.setSeed(seed if seed > 0 else _ZERO_SEED)
    finally:
        ou.setLogLevel(level)


def ompl_rrtstar_leader(
    world: World,
    start: Sequence[float],
    goal: Sequence[float],
    goal_tolerance: float,
    c_s: float,
    budget_s: float,
    seed: int,
    *,
    batch_motion_check: bool = True,
) -> dict[str, Any]:
    """Run OMPL's RRT* for the leader for `budget_s` s (wall clock, from the solve call) with OMPL seeded by `seed`.

    Returns {"first_solution_s": time to the first exact solution or None, "cost_after_budget": length of the best
    path after the budget or None, "solved": an exact solution exists, "path": its waypoints [(x, y), ...] or []}.
    `batch_motion_check=False` uses OMPL's own DiscreteMotionValidator (same checked states, one Python call each).
    OMPL's INFO logging is silenced during the call.
    """
    if not (math.isfinite(budget_s) and budget_s > 0):
        raise ValueError(f"budget_s must be finite and > 0, got {budget_s}")
    level = ou.getLogLevel()
    ou.setLogLevel(ou.LOG_WARN)
    try:
        return _plan(world, start, goal, goal_tolerance, c_s, budget_s, seed, batch_motion_check)
    finally:
        ou.setLogLevel(level)


def _plan(
    world: World,
    start: Sequence[float],
    goal: Sequence[float],
    goal_tolerance: float,
    c_s: float,
    budget_s: float,
    seed: int,
    batch_motion_check: bool,
) -> dict[str, Any]:
    _seed_ompl(seed)  # before anything allocates an RNG
    (x0, y0), (x1, y1) = world.bounds
    space = ob.RealVectorStateSpace(2)
    bounds = ob.RealVectorBounds(2)
    for i, (lo, hi) in enumerate(((x0, x1), (y0, y1))):
        bounds.setLow(i, float(lo))
        bounds.setHigh(i, float(hi))
    space.setBounds(bounds)

    ss = og.SimpleSetup(space)
    si = ss.getSpaceInformation()
    buf = np.empty((1, 2))

    def is_valid(state: ob.State) -> bool:
        s = cast(ob.RealVectorStateType, state)
        buf[0, 0], buf[0, 1] = s[0], s[1]
        return bool(world.in_bounds(buf)[0]) and bool(world.clearance(buf)[0] >= c_s)

    ss.setStateValidityChecker(is_valid)
    si.setStateValidityCheckingResolution(MOTION_STEP_M / space.getMaximumExtent())  # longest valid segment = 0.02 m
    validator = _SegmentValidator(si, space, world, c_s) if batch_motion_check else None
    if validator is not None:
        si.setMotionValidator(validator)

    s0 = cast(ob.RealVectorStateType, space.allocState())
    s0[0], s0[1] = float(start[0]), float(start[1])
    g = cast(ob.RealVectorStateType, space.allocState())
    g[0], g[1] = float(goal[0]), float(goal[1])
    ss.setStartAndGoalStates(s0, g, float(goal_tolerance))  # GoalState + threshold: the disc around the goal
    ss.setOptimizationObjective(ob.PathLengthOptimizationObjective(si))
    planner = og.RRTstar(si)
    planner.setRange(RANGE_M)
    ss.setPlanner(planner)

    first: list[float] = []
    t0 = time.perf_counter()

    def stop() -> bool:
        elapsed = time.perf_counter() - t0
        if not first and math.isfinite(planner.bestCost().value()):  # bestCost is finite once a goal state is in the tree
            first.append(elapsed)
        return elapsed >= budget_s

    ss.solve(ob.PlannerTerminationCondition(stop))
    elapsed = time.perf_counter() - t0
    solved = ss.haveExactSolutionPath()
    if solved and not first:  # found in the last iteration, after the final check
        first.append(elapsed)
    path: list[tuple[float, float]] = []
    cost = None
    if solved:
        sol = ss.getSolutionPath()
        path = [(float(st[0]), float(st[1])) for st in (cast(ob.RealVectorStateType, s) for s in sol.getStates())]
        cost = float(sol.length())
    return {"first_solution_s": first[0] if solved else None, "cost_after_budget": cost, "solved": solved, "path": path}


def _path_is_valid(world: World, path: Sequence[tuple[float, float]], c_s: float, step: float = MOTION_STEP_M) -> bool:
    """Every segment sampled at most `step` apart (end points included) is in bounds with clearance >= c_s."""
    pts = np.asarray(path, dtype=float)
    for a, b in itertools.pairwise(pts):
        n = max(1, math.ceil(float(np.linalg.norm(b - a)) / step))
        p = a + np.linspace(0.0, 1.0, n + 1)[:, None] * (b - a)
        if not (np.all(world.in_bounds(p)) and np.all(world.clearance(p) >= c_s - 1e-9)):
            return False
    return True


if __name__ == "__main__":
    from formation.geometry import Box

    w = World(((0.0, 0.0), (20.0, 10.0)), (Box("w", (10.0, 4.0, 1.0), (1.0, 8.0, 2.0)),))  # wall with a gap at the top
    start_, goal_, tol_, c_s_ = (2.0, 2.0), (18.0, 2.0), 0.5, 0.051
    res = ompl_rrtstar_leader(w, start_, goal_, tol_, c_s_, 1.0, 1)
    print({k: v for k, v in res.items() if k != "path"}, f"({len(res['path'])} waypoints)")
    assert res["solved"] and res["first_solution_s"] is not None and res["cost_after_budget"] is not None, res
    path_ = res["path"]
    assert np.allclose(path_[0], start_) and math.dist(path_[-1], goal_) <= tol_ + 1e-9, (path_[0], path_[-1])
    assert _path_is_valid(w, path_, c_s_), "path leaves the bounds or comes closer than c_s to the wall"
    length = sum(math.dist(p, q) for p, q in itertools.pairwise(path_))
    assert abs(length - res["cost_after_budget"]) < 1e-9 and length >= math.dist(start_, goal_) - tol_
    print("self-check passed")
