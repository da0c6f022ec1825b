"""One contract every planner passes (Gymnasium-style checker, STYLE.md)."""

import dataclasses
import itertools

import numpy as np
import pytest

from formation.planning import Deadline, astar, rrtstar
from formation.planning.astar import AStarOptions
from formation.planning.rrtstar import RRTStarOptions
from tests.conftest import fcl_violations, load


def run(algorithm, problem, deadline=None, seed=0):
    if algorithm == "astar":
        return astar.plan(problem, AStarOptions(resolution=1.0), deadline)
    return rrtstar.plan(problem, RRTStarOptions(seed=seed, max_iterations=250), deadline)


PLANNERS = ["astar", "rrtstar"]


@pytest.fixture(scope="module")
def single_file():
    return load("single_file")


@pytest.fixture(scope="module")
def solved(single_file):
    return {a: run(a, single_file.problem()) for a in PLANNERS}


@pytest.mark.parametrize("algorithm", PLANNERS)
def test_plan_starts_at_the_start_and_reaches_the_goal(algorithm, solved, single_file):
    r = solved[algorithm]
    assert r.status == "ok", r.message
    first, last = r.waypoints[0], r.waypoints[-1]
    assert np.allclose(first.leader, single_file.start)
    assert first.formation == single_file.start_formation
    assert np.linalg.norm(np.subtract(last.leader, single_file.goal)) <= single_file.goal_tolerance
    assert r.stats.nodes_expanded > 0 and r.stats.edges_evaluated > 0


@pytest.mark.parametrize("algorithm", PLANNERS)
def test_every_waypoint_and_segment_is_collision_free_by_fcl(algorithm, solved, single_file):
    assert fcl_violations(solved[algorithm], single_file.model) == []


@pytest.mark.parametrize("algorithm", PLANNERS)
def test_predicted_robots_keep_the_safety_distance(algorithm, solved, single_file):
    d_s = single_file.model.safety.d_s
    for w in solved[algorithm].waypoints:
        x = w.positions()
        for i, j in itertools.combinations(range(len(x)), 2):
            assert np.linalg.norm(x[i] - x[j]) >= d_s


@pytest.mark.parametrize("algorithm", PLANNERS)
def test_offsets_are_a_permutation_of_the_named_formation(algorithm, solved, single_file):
    lib = {f.name: f for f in single_file.library}
    for w in solved[algorithm].waypoints:
        want = sorted(map(tuple, np.round(lib[w.formation].offsets * w.scale, 6)))
        assert sorted(map(tuple, np.round(w.offsets, 6))) == want
        assert np.allclose(w.offsets[0], 0.0)


@pytest.mark.parametrize("algorithm", PLANNERS)
def test_followers_standing_in_each_others_slots_keep_the_slots_they_stand_in(algorithm, single_file):
    f = next(g for g in single_file.library if g.name == single_file.start_formation)
    order = [0, *reversed(range(1, f.n))]  # follower 1 stands in the last slot, and so on
    x = np.asarray(single_file.start) + f.offsets[order]
    r = run(algorithm, single_file.problem(followers=x[1:]))
    assert r.status == "ok", r.message
    assert np.allclose(r.waypoints[0].offsets, f.offsets[order]), "the plan sends followers across the formation"


@pytest.mark.parametrize("algorithm", PLANNERS)
def test_same_seed_gives_the_same_plan(algorithm, solved, single_file):
    again = run(algorithm, single_file.problem())
    a, b = solved[algorithm], again
    assert len(a.waypoints) == len(b.waypoints)
    for u, v in zip(a.waypoints, b.waypoints, strict=True):
        assert u.formation == v.formation and np.allclose(u.positions(), v.positions())


class StepClock:
    """A fake clock: every read advances it, so deadlines are tested without wall time."""

    def __init__(self, step_s: float) -> None:
        self.t, self.step_s, self.reads = 0.0, step_s, 0

    def __call__(self) -> float:
        self.reads += 1
        self.t += self.step_s
        return self.t


@pytest.mark.parametrize("algorithm", PLANNERS)
def test_deadline_is_honoured(algorithm, narrow):
    clock = StepClock(0.01)
    r = run(algorithm, narrow.problem(), Deadline(0.1, clock))
    assert r.status == "timeout" and "time limit" in r.message
    assert clock.t <= 0.1 + 0.05  # stopped within a few checks of the limit
    assert not r.waypoints


def test_a_time_limit_without_a_clock_is_refused_not_silently_unlimited():
    with pytest.raises(ValueError, match=r"a time limit of 5 s needs a clock"):
        Deadline(5.0)
    assert Deadline().check() is None and Deadline().elapsed() == 0.0  # no limit: no clock needed
    assert Deadline(5.0, StepClock(1.0)).elapsed() == 1.0


@pytest.mark.parametrize("algorithm", PLANNERS)
def test_cancel_callback_stops_planning(algorithm, narrow):
    calls = {"n": 0}

    def cancel():
        calls["n"] += 1
        return calls["n"] > 5

    r = run(algorithm, narrow.problem(), Deadline(cancel=cancel))
    assert r.status == "cancelled"


@pytest.mark.parametrize("algorithm", PLANNERS)
def test_a_no_path_world_returns_no_path_before_searching(algorithm):
    sc = load("no_path")
    r = run(algorithm, sc.problem())
    assert r.status == "no_path" and "separate" in r.message
    assert r.stats.edges_evaluated == 0


@pytest.mark.parametrize("algorithm", PLANNERS)
def test_an_infeasible_start_is_reported(algorithm, single_file, narrow):
    r = run(algorithm, single_file.problem(start=(17.0, 12.0)))  # inside the upper block
    assert r.status == "infeasible_start" and "inside obstacle 'upper'" in r.message
    # a leader in a wall is named, not the follower of its circle that stands deepest in it
    r = run(algorithm, narrow.problem(start=(22.0, 15.0)))
    assert r.status == "infeasible_start" and "agent 0 at (22.00, 15.00) is inside obstacle 'wall-s3'" in r.message, r.message


@pytest.mark.parametrize("algorithm", PLANNERS)
def test_a_start_off_the_world_says_where_the_agent_is_and_what_the_bounds_are(algorithm, single_file):
    r = run(algorithm, single_file.problem(start=(-3.0, 8.0)))
    assert r.status == "infeasible_start"
    assert "agent 0 at (-3.00, 8.00) is outside the world bounds (0, 0) .. (" in r.message, r.message


@pytest.mark.parametrize("algorithm", PLANNERS)
def test_a_goal_inside_an_obstacle_is_reported(algorithm, single_file):
    problem = dataclasses.replace(single_file.problem(), goal=(17.0, 4.0))
    r = run(algorithm, problem)
    assert r.status == "infeasible_goal" and "goal" in r.message and "inside obstacle 'lower'" in r.message, r.message


def test_the_final_pass_asks_fcl_and_rejects_what_it_rejects(single_file, monkeypatch):
    import formation.planning.final_pass as common

    def wall(self, teams):  # FCL "sees" a wall at x = 20
        return next(((t, a) for t, team in enumerate(teams) for a, p in enumerate(team) if p[0] > 20.0), None)

    monkeypatch.setattr(common.FclWorld, "first_collision", wall)
    r = astar.plan(single_file.problem(), AStarOptions(resolution=1.0, resim_retries=0))
    assert r.status == "no_path" and "FCL rejects the plan" in r.message
