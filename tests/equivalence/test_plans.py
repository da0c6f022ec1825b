"""Every scenario planned by both planners as the golden records planned it (a clockless deadline,
the scenario's seed) gives the recorded plan (RRT*'s recorded again since its rewiring changed,
golden.load_plan): the same status, formation sequence and switch
points, waypoints within 1e-6 m and a cost within 1e-9 relative. A plan that differs because a
tie broke otherwise (the search visits states in another order than the numpy search did, and a
cache hit there moved a state by rounding) is listed as a warning with the first waypoint at
which it departs and what differs there, and must still pass the final re-simulation (the reply is
its output) and FCL, and cost within 0.1 % of the recorded one. Node and edge counts are printed."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from formation.planning.summary import runs
from formation.shapes import shape_key
from tests.conftest import fcl_violations
from tests.equivalence import golden

CASES = [(s, a) for s in golden.SCENARIOS for a in golden.ALGORITHMS]


def switches(names: list[str], scales: list[float], leaders: np.ndarray) -> list[tuple[str, float, tuple[float, float]]]:
    """(shape, scale, leader position) at the start of each stretch of one shape and scale."""
    spans = runs([shape_key(n, s) for n, s in zip(names, scales, strict=True)])
    return [(names[i], round(scales[i], 6), (round(float(leaders[i, 0]), 6), round(float(leaders[i, 1]), 6))) for i, _ in spans]


def at(p: np.ndarray) -> str:
    return f"({float(p[0]):.3f}, {float(p[1]):.3f})"


def first_departure(r, g: dict[str, np.ndarray]) -> str:
    """Where a plan first departs from the recorded one, in words."""
    lead = np.array([w.leader for w in r.waypoints])
    offs = np.array([w.offsets for w in r.waypoints])
    fol = np.array([w.followers for w in r.waypoints]).reshape(len(r.waypoints), -1, 2)
    k = min(len(lead), len(g["wp_leader"]))
    for i in range(k):
        if np.abs(lead[i] - g["wp_leader"][i]).max() > 1e-6 or r.waypoints[i].formation != str(g["wp_formation"][i]):
            mine, theirs = f"{at(lead[i])} in {r.waypoints[i].formation}", f"{at(g['wp_leader'][i])} in {g['wp_formation'][i]}"
            return f"waypoint {i}: the leader at {mine} against {theirs}"
        if np.abs(offs[i] - g["wp_offsets"][i]).max() > 1e-9:
            swapped = [a for a in range(offs.shape[1]) if np.abs(offs[i, a] - g["wp_offsets"][i, a]).max() > 1e-9]
            return f"waypoint {i} at {at(lead[i])}: the slots of agents {swapped} are assigned otherwise ({r.waypoints[i].formation})"
        if np.abs(fol[i] - g["wp_followers"][i]).max() > 1e-6:
            return f"waypoint {i} at {at(lead[i])}: followers {np.abs(fol[i] - g['wp_followers'][i]).max():.1e} m apart"
    return f"{len(lead)} waypoints against {len(g['wp_leader'])}"


@pytest.mark.parametrize(("name", "algorithm"), CASES)
def test_each_plan_is_the_recorded_one_or_a_tie_broken_otherwise(name, algorithm):
    g = golden.load_plan(name, algorithm)
    sc = golden.load_scenario(name)
    r = golden.plan(sc, algorithm)
    print(
        f"{name} {algorithm}: {r.stats.nodes_expanded} nodes, {r.stats.edges_evaluated} edges"
        f" (recorded: {int(g['stats'][0])} nodes, {int(g['stats'][1])} edges)"
    )
    assert r.status == str(g["status"])
    if not r.ok:
        return
    want_cost = float(g["cost"][0])
    names, scales = [w.formation for w in r.waypoints], [w.scale for w in r.waypoints]
    lead = np.array([w.leader for w in r.waypoints])
    same = (
        len(r.waypoints) == len(g["wp_leader"])
        and switches(names, scales, lead) == switches(list(g["wp_formation"]), g["wp_scale"].tolist(), g["wp_leader"])
        and np.abs(lead - g["wp_leader"]).max() <= 1e-6
        and np.abs(np.array([w.followers for w in r.waypoints]).reshape(g["wp_followers"].shape) - g["wp_followers"]).max() <= 1e-6
        and abs(r.cost.total - want_cost) <= 1e-9 * want_cost
    )
    if same:
        return
    warnings.warn(
        f"{name} {algorithm}: a tie broke otherwise; {first_departure(r, g)}; cost {r.cost.total:.6f} against {want_cost:.6f}",
        stacklevel=1,
    )
    assert not fcl_violations(r, sc.model)
    assert abs(r.cost.total - want_cost) <= 1e-3 * want_cost
