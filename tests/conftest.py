"""Shared helpers: scenario loading and FCL ground-truth checks of plans."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
from hypothesis import settings

from formation.control import Model
from formation.geometry import FclWorld
from formation.planning.problem import PlanResult
from formation.scenario import Scenario, loads

# CI runs the property tests derandomized (the same examples every run, so a red run is
# reproducible); locally they explore new examples each run.
settings.register_profile("ci", derandomize=True, deadline=None, print_blob=True)
settings.register_profile("dev", deadline=None, print_blob=True)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci" if os.environ.get("CI") else "dev"))

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = ROOT / "scenarios"


def load(name: str) -> Scenario:
    path = SCENARIOS / f"{name}.toml"
    return loads(path.read_text(), str(path))


@pytest.fixture(scope="session")
def narrow() -> Scenario:
    return load("narrow_passage")


def fcl_violations(result: PlanResult, model: Model, seg_step: float = 0.02) -> list[str]:
    """Every waypoint and every straight segment between waypoints, checked with FCL (robot boxes vs
    obstacle boxes, robot boxes vs each other) plus the bounds. Returns what failed, empty if safe."""
    fw = FclWorld(model.world)
    bad: list[str] = []
    wps = result.waypoints
    for k in range(len(wps)):
        xa = wps[k].positions()
        xb = wps[k + 1].positions() if k + 1 < len(wps) else xa
        span = float(np.max(np.linalg.norm(xb - xa, axis=1)))
        m = max(1, int(np.ceil(span / seg_step)))
        for t in np.linspace(0.0, 1.0, m + 1) if k + 1 < len(wps) else [0.0]:
            x = xa + (xb - xa) * t
            for i, p in enumerate(x):
                if fw.collides(p):
                    bad.append(f"waypoint {k}+{t:.2f}: agent {i} at {p} hits an obstacle (FCL)")
                if not bool(model.world.in_bounds(p[None])[0]):
                    bad.append(f"waypoint {k}+{t:.2f}: agent {i} at {p} leaves the bounds")
            for i in range(len(x)):
                for j in range(i + 1, len(x)):
                    if fw.robots_collide(x[i], x[j]):
                        bad.append(f"waypoint {k}+{t:.2f}: agents {i} and {j} overlap (FCL)")
            if len(bad) > 5:
                return bad
    return bad
