"""Missions that cannot be completed: the world reports what happened, the leader holds and says
why, and `formation run` exits non-zero naming the cause."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from protocol.messages import Obstacle
from tests.e2e.harness import ROOT, Observer, RunProcess

pytestmark = pytest.mark.timeout(200)


def _under_way(obs: Observer) -> None:
    obs.wait_for(lambda s: s.statuses and s.statuses[-1].state == "executing" and s.states and s.states[-1][1][0, 0] > 4.0, 90, "under way")


def _moved_in_last(obs: Observer, k: int = 50) -> float:
    """How far any robot travelled over the last k world states the observer saw."""
    last = [x for _t, x in obs.seen.states[-k:]]
    return float(max(np.max(np.linalg.norm(x - last[0], axis=1)) for x in last))


def test_an_obstacle_dropped_onto_robots_is_reported_the_team_holds_and_the_run_fails_naming_it(tmp_path: Path) -> None:
    run = RunProcess("open_field", tmp_path, "--speed", "2", "--lockstep", "-q", timeout=150)
    obs = Observer(run.endpoint, run.fleet)
    try:
        _under_way(obs)
        p = obs.seen.states[-1][1][1]
        obs.bus.put(obs.bus.keys.obstacle("onto-1"), Obstacle("onto-1", (float(p[0]), float(p[1]), 1.0), (1.0, 1.0, 2.0)))
        ev = obs.wait_for(lambda s: next((e for e in s.events if e.kind == "obstacle_added" and e.agents), None), 20, "the world's report")
        assert 1 in ev.agents and "overlaps agents" in ev.detail
        assert run.wait(120) == 1
        out = run.output()
        assert "the leader gave up: infeasible_start" in out, out[-3000:]
        assert "obstacle 'onto-1' is on robots [1" in out, out[-3000:]
        # the three answers it gave up after, and no request for followers lost while the run ended
        assert "  3 plan request(s) failed, kept in" in out, out[-3000:]
        # holding: in the last states before the end nobody moved more than a few centimetres
        assert _moved_in_last(obs) < 0.1
    finally:
        run.stop()
        obs.close()


def test_an_obstacle_put_on_the_goal_makes_the_run_fail_with_infeasible_goal(tmp_path: Path) -> None:
    run = RunProcess("open_field", tmp_path, "--speed", "2", "--lockstep", "-q", timeout=150)
    obs = Observer(run.endpoint, run.fleet)
    try:
        _under_way(obs)
        obs.bus.put(obs.bus.keys.obstacle("on-goal"), Obstacle("on-goal", (13.5, 5.0, 1.0), (1.0, 1.0, 2.0)))
        assert run.wait(120) == 1
        out = run.output()
        assert "the leader gave up: infeasible_goal" in out and "is inside obstacle 'on-goal'" in out, out[-3000:]
        assert "collisions (world ground truth): 0" in out
    finally:
        run.stop()
        obs.close()


def test_a_start_inside_an_obstacle_fails_at_once_naming_the_agent(tmp_path: Path) -> None:
    text = (ROOT / "scenarios" / "open_field.toml").read_text()
    bad = tmp_path / "on_start.toml"
    box = '  { id = "on-start", center = [2.5, 5.0, 1.0], size = [1.0, 1.0, 2.0] },\n'
    bad.write_text(text.replace('  { id = "box-b"', box + '  { id = "box-b"'))
    run = RunProcess(str(bad), tmp_path, "--speed", "2", "-q", timeout=90)
    try:
        assert run.wait(110) == 1
        out = run.output()
        assert "the leader gave up: infeasible_start" in out and "agent 0 at (2.50, 5.00) is inside obstacle 'on-start'" in out, out[-3000:]
    finally:
        run.stop()


def test_an_infeasible_formation_is_refused_before_anything_starts_naming_it(tmp_path: Path) -> None:
    text = (ROOT / "scenarios" / "open_field.toml").read_text()
    bad = tmp_path / "tight.toml"
    bad.write_text(text.replace('allowed = ["line", "column", "wedge"]', 'allowed = ["line", "column", "wedge"]\nspacing = 0.3'))
    cmd = [sys.executable, "-m", "launcher.cli", "run", str(bad), "--out", str(tmp_path)]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert p.returncode == 2, p.stderr
    assert str(bad) in p.stderr and "formations" in p.stderr and "apart" in p.stderr, p.stderr
    assert not any(tmp_path.glob("*/logs"))
