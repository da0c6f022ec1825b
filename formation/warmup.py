"""Load every compiled kernel before it is needed: from numba's cache in about a second, or, the first
time after an install or an edit of a kernel, compiled (about a minute on 2 cores).

`warm()` calls each kernel once through the functions the planner and the controllers use, with
arrays of the types they pass (a world's read-only arrays; fresh float arrays for the rest), so
that every later call finds its machine code ready. `python -m formation.warmup` does it and says
where the cache is (scripts/setup.sh and the Dockerfile run it)."""

from __future__ import annotations

import sys

import numpy as np

from formation.control import Model, follower_velocities, potential_gradient, step_followers
from formation.geometry import Box, World
from formation.kernels import _cache
from formation.mission import follower_command, safe_command
from formation.params import ControlParams
from formation.planning.final_pass import segment_safe, thin
from formation.planning.prediction import EdgeRequest, predict, simulate_edges


def warm() -> None:
    """Run every kernel once on a small problem (both controller modes)."""
    world = World(((0.0, 0.0), (10.0, 10.0)), (Box("warm", (5.0, 7.0, 1.0), (1.0, 1.0, 2.0), 0.3),))
    x = np.array([[2.0, 2.0], [1.0, 2.0], [2.0, 1.0]])
    tau = x - x[0]
    b = np.array([3.0, 2.0])
    for mode in ("barrier", "cbf"):
        model = Model(world, control=ControlParams(mode=mode))
        c0 = world.clearance(x)
        predict(model, x[None], b[None], tau[None], c0[None], np.ones(1))
        predict(model, x[:1][None], b[None], tau[:1][None], c0[:1][None], np.ones(1))
        out = simulate_edges([EdgeRequest(x, b, tau, c0)], model, record=True, allow_fast=False, snap=True)[0]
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
