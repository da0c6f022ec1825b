"""The paper's Environment 1: a circle of six must squeeze through a passage to reach (30, 20)."""

import dataclasses

import numpy as np
import pytest

from formation.planning import astar, rrtstar
from formation.planning.summary import stretches
from tests.conftest import fcl_violations

PASSAGE_X = (19.5, 25.5)


@pytest.fixture(scope="module")
def plans(narrow):
    return {
        "astar": astar.plan(narrow.problem(), narrow.planner.astar),
        "rrtstar": rrtstar.plan(narrow.problem(), dataclasses.replace(narrow.planner.rrtstar, seed=1, max_iterations=300)),
    }


@pytest.mark.parametrize("algorithm", ["astar", "rrtstar"])
def test_team_reaches_the_goal_switching_to_a_narrower_shape_before_the_passage(algorithm, plans, narrow):
    r = plans[algorithm]
    assert r.status == "ok", r.message
    assert np.linalg.norm(np.subtract(r.waypoints[-1].leader, (30.0, 20.0))) <= narrow.goal_tolerance
    segs = stretches(r.waypoints)
    assert segs[0].formation == "circle"
    # a stretch is in the passage when the team (its centroid) is between the walls
    in_passage = [
        s
        for s in segs
        if any(PASSAGE_X[0] <= float(r.waypoints[k].positions()[:, 0].mean()) <= PASSAGE_X[1] for k in range(s.first, s.last + 1))
    ]
    assert in_passage and all(s.formation != "circle" for s in in_passage)
    circle_width = np.ptp(narrow.library[0].offsets[:, 1])
    for s in in_passage:
        w = r.waypoints[s.first]
        assert np.ptp(w.offsets[:, 1]) < circle_width  # narrower across the passage than the circle
    # the team's first switch is the one into the shape it crosses in, between x = 15 and x = 20
    assert in_passage[0] is segs[1]
    switch_x = segs[1].start[0]
    assert 15.0 <= switch_x <= 20.0


@pytest.mark.parametrize("algorithm", ["astar", "rrtstar"])
def test_the_passage_is_crossed_without_collision(algorithm, plans, narrow):
    assert fcl_violations(plans[algorithm], narrow.model) == []
