"""Load every compiled kernel before it is needed: from numba's cache in about a second, or, the first
time after an install or an edit of a kernel, compiled (about a minute on 2 cores).

`warm()` plans a small problem with both planners and calls the controllers, in both controller
modes, through the functions the planners and the agents use (the kernels take one array type per
argument, formation.kernels.arg), so that every later call finds its machine code ready (tested:
nothing compiles after it). `python -m formation.warmup` does it and says
where the cache is (scripts/setup.sh and the Dockerfile run it)."""

from __future__ import annotations

import sys

import numpy as np

from formation.control import Model, follower_velocities, potential_gradient, step_followers
from formation.geometry import Box, World
from formation.kernels import _cache
from formation.mission import follower_command, safe_command
from formation.params import ControlParams, Weights
from formation.planning import Deadline, Problem, astar, rrtstar
from formation.planning.astar import AStarOptions
from formation.planning.final_pass import segment_safe, thin
from formation.planning.prediction import EdgeRequest, simulate_edges
from formation.planning.rrtstar import RRTStarOptions
from formation.shapes import from_offsets


def warm(planners: bool = True) -> None:
    """Run every kernel once: a small A* and RRT* plan (with a team and alone; without `planners`,
    not) and the controllers' calls, in both controller modes."""
    world = World(((0.0, 0.0), (12.0, 8.0)), (Box("warm", (6.0, 6.0, 1.0), (1.5, 1.5, 2.0), 0.3),))
    x = np.array([[2.0, 2.0], [1.0, 2.0], [2.0, 1.0]])
    tau = x - x[0]
    library = (from_offsets("warm", tau), from_offsets("pair", [[0.0, 0.0], [-1.2, 0.0], [-2.4, 0.0]]))
    for mode in ("barrier", "cbf"):
        model = Model(world, control=ControlParams(mode=mode))
        team = Problem(model, Weights(), library, (2.0, 2.0), "warm", (9.0, 2.0), None, 0.5)
        alone = Problem(model, Weights(), (from_offsets("warm", [[0.0, 0.0]]),), (2.0, 2.0), "warm", (9.0, 2.0), None, 0.5)
        for problem in (team, alone) if planners else ():
            astar.plan(problem, AStarOptions(resolution=1.0), Deadline())
            rrtstar.plan(problem, RRTStarOptions(max_iterations=30, guide_resolution=0.5), Deadline())
        c0 = world.clearance(x)
        out = simulate_edges([EdgeRequest(x, np.array([3.0, 2.0]), tau, c0)], model, record=True, allow_fast=False, snap=True)[0]
        thin(out.states, model, 0.3)
        follower_velocities(x, tau, model)
        step_followers(x, tau, model)
        follower_command(1, x, tau, model, 0.1)
        safe_command(0, np.array([0.5, 0.0]), x, model, 0.1)
    potential_gradient(x, tau, model)
    segment_safe(x, x + 0.1, model)
    world.clearances(x)
    world.closer_than(x, 0.1)
    world.boxes_clear(x, x + 0.1, 0.1)
    world.clearance(x, cap=0.5)


def main() -> int:
    where = _cache.folder()
    warm()
    print(f"planning kernels ready (cache: {where or 'no folder writable: compiled for this process only'})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
