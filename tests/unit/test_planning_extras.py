"""Weighted A*, the no-path proof, progress reporting, the heuristic's bounds, RRT*'s retraction."""

import dataclasses
import itertools
import math
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from formation.control import Model
from formation.costs import edge_cost
from formation.geometry import Box, World
from formation.params import ControlParams
from formation.planning import Deadline, astar, rrtstar
from formation.planning.astar import AStarOptions
from formation.planning.cost_to_go import _LAMBDAS, TeamShapes, _least_follower_clearance, _phi, leader_cost_to_go, leader_guide_path
from formation.planning.final_pass import segment_safe
from formation.planning.prediction import simulate_edge
from formation.planning.problem import formation_fits, leader_can_reach
from formation.planning.rrtstar import retract
from formation.scenario import loads
from tests.conftest import SCENARIOS, load


def test_weighted_astar_stays_within_its_bound():
    sc = load("single_file")
    exact = astar.plan(sc.problem(), AStarOptions(resolution=1.0))
    fast = astar.plan(sc.problem(), AStarOptions(resolution=1.0, heuristic_weight=1.5))
    assert exact.ok and fast.ok
    assert fast.cost.total <= 1.5 * exact.cost.total + 1e-9
    assert fast.stats.nodes_expanded <= exact.stats.nodes_expanded


def test_the_straight_segment_check_sees_every_pair_that_comes_too_close():
    # segment_safe checks only the pairs that start within reach of the footprint diagonal; compare
    # with every pair at every sample on crowded random teams moving through each other
    model = Model(World(((0, 0), (40, 40)), ()))
    diag = model.world.robot.diagonal
    rejected = 0
    for seed in range(150):
        rng = np.random.default_rng(seed)
        n = int(rng.integers(2, 9))
        xa = rng.uniform(10, 14, (n, 2))
        xb = xa + rng.uniform(-1.5, 1.5, (n, 2))
        m = max(1, math.ceil(float(np.max(np.linalg.norm(xb - xa, axis=1))) / 0.05))
        x = xa[None] + (xb - xa)[None] * (np.arange(m + 1) / m)[:, None, None]
        d = np.linalg.norm(x[:, :, None] - x[:, None], axis=-1) + np.eye(n) * 1e9
        assert segment_safe(xa, xb, model) == bool(d.min() >= diag), seed
        rejected += int(d.min() < diag)
    assert 20 < rejected < 150  # both outcomes occur


def test_expanding_nodes_in_groups_finds_the_same_optimum():
    # Grouped expansion closes some nodes before they are the queue's minimum; re-opening must keep
    # the search exact: the same search cost as one node at a time in f order. (On this map, without
    # re-opening the grouped search returns a path costing 102.86 instead of 101.62.)
    sc = load("zigzag")
    one = astar.plan(sc.problem(), AStarOptions(resolution=1.0, expand_batch=1, batch=12, batch_window=0.0))
    grouped = astar.plan(sc.problem(), AStarOptions(resolution=1.0, expand_batch=64, batch=200, batch_window=1.0))
    assert one.ok and grouped.ok
    assert grouped.stats.first_solution_cost is not None and one.stats.first_solution_cost is not None
    assert math.isclose(grouped.stats.first_solution_cost, one.stats.first_solution_cost, rel_tol=1e-9)
    assert grouped.stats.nodes_expanded > one.stats.nodes_expanded  # the groups did expand early


def test_the_search_window_must_be_a_finite_non_negative_number():
    for bad in (-0.1, math.inf, math.nan):
        with pytest.raises(ValueError, match="batch_window must be finite and >= 0"):
            AStarOptions(batch_window=bad)


@given(
    boxes=st.lists(st.tuples(st.floats(2, 18), st.floats(1, 9), st.floats(0.3, 3), st.floats(0.3, 3), st.floats(0, math.pi)), max_size=8),
    y=st.floats(1.0, 9.0),
    dt=st.sampled_from([0.1, 0.4]),  # 0.4: c_s above the grid's slack, the other branch of the test
)
@settings(max_examples=60, deadline=None)
def test_the_no_path_proof_never_rejects_a_reachable_goal(boxes, y, dt):
    obstacles = tuple(Box(f"b{i}", (x, yy, 1.0), (sx, sy, 2.0), yaw) for i, (x, yy, sx, sy, yaw) in enumerate(boxes))
    model = Model(World(((0, 0), (20, 10)), obstacles), control=ControlParams(dt=dt))
    start, goal = np.array([1.0, y]), np.array([19.0, y])
    line = np.linspace(start, goal, 400)
    if model.world.clearance(line, cap=1.0).min() > model.clear.c_s and model.world.in_bounds(line).all():
        assert leader_can_reach(model, start, goal, 0.5)  # a free straight line exists


def test_the_no_path_proof_sees_a_closed_wall():
    for dt in (0.1, 0.4):
        model = Model(World(((0, 0), (20, 10)), (Box("wall", (10, 5, 1), (1, 10, 2)),)), control=ControlParams(dt=dt))
        assert not leader_can_reach(model, np.array([2.0, 5.0]), np.array([18.0, 5.0]), 0.5)


def test_progress_is_reported_while_planning():
    sc = load("narrow_passage")
    seen = []
    r = astar.plan(sc.problem(), dataclasses.replace(sc.planner.astar, progress_every=20), progress=seen.append)
    assert r.ok and len(seen) >= 5
    assert [p.nodes for p in seen] == sorted(p.nodes for p in seen)
    assert all(p.algorithm == "astar" for p in seen)


def test_a_team_jammed_at_a_passage_backs_off_re_forms_and_goes_through():
    """The CI failure of 2026-12-16: follower 4 overtook follower 2 at the passage's mouth and the
    two stood in each other's way. From there every edge ahead stalls; the way out is to back off
    a cell, swap the two slots and re-form. A* used to close the start cell's states with the
    jammed team (switching in place) and exhausted 1230 states without a path."""
    sc = load("narrow_passage")
    m = sc.model
    w = m.world
    world = World(w.bounds, (*w.obstacles, Box("while-no-planner", (12.0, 20.0, 1.0), (1.0, 1.0, 2.0), 0.0)), w.robot)
    x = np.array([[20.35, 19.98], [19.24, 19.98], [19.02, 18.56], [18.25, 20.0], [19.76, 19.13], [18.14, 19.02]])
    problem = dataclasses.replace(sc.problem((20.35, 19.98), x[1:]), model=Model(world, m.safety, m.control), start_formation="rectangle")
    r = astar.plan(problem, AStarOptions(resolution=1.0, max_nodes=600))
    assert r.status == "ok", r.message
    lead = np.array([wp.leader for wp in r.waypoints])
    assert lead[:, 0].min() < 20.35 - 0.3, "the plan does not back off"  # to the lattice point (20, 20) at least
    # the slots nearest the robots: follower 4, now ahead of follower 2, takes the lower row's front
    # slot and follower 2 the one behind it
    first = np.asarray(r.waypoints[0].offsets)
    assert np.allclose(first[4], (0.0, -1.0)) and np.allclose(first[2], (-1.0, -1.0)), first
    assert all(np.allclose(wp.offsets, first) for wp in r.waypoints), "the plan switched shape"


def test_a_replan_from_off_the_lattice_still_threads_the_passage():
    """The CI failure of 2026-12-16 (evening): follower 2 was killed and restarted, and the team of
    six replanned from where it stood, the leader 0.37 m above the passage's centre line. A* laid its
    lattice through the start, so no cell led through the passage: every request ran out of time
    (no_path after 1197 states, given the time). The lattice goes through the goal; the start joins it."""
    sc = load("narrow_passage")
    x = np.array([[5.14, 20.37], [4.3, 21.0], [4.12, 19.13], [3.1, 21.12], [3.41, 19.24], [3.64, 20.23]])
    r = astar.plan(sc.problem((5.14, 20.37), x[1:]), AStarOptions(resolution=1.0, max_nodes=600))
    assert r.status == "ok", r.message
    lead = np.array([wp.leader for wp in r.waypoints])
    assert np.allclose(lead[0], (5.14, 20.37))
    inside = lead[(lead[:, 0] > 15.0) & (lead[:, 0] < 20.0)]
    assert len(inside) and np.allclose(inside[:, 1], 20.0), "the leader does not take the passage on the goal's lattice line"
    assert np.linalg.norm(lead[-1] - np.asarray(sc.goal)) <= sc.goal_tolerance


def test_the_final_pass_runs_ahead_from_the_search_states_and_redoes_an_edge_whose_start_is_off(monkeypatch):
    """resimulate runs every edge at once from the search's states; the result is the strictly
    sequential re-simulation's (here exactly, single_file has no cache-rounded junction), also when
    a search state is wrong: the edge after it is run again from the true state."""
    from formation.planning import final_pass as common

    sc = load("single_file")
    seen = []
    real = common.resimulate

    def keep(x0, path, model, weights, spacing=0.3):
        seen.append((x0, path, model, weights))
        return real(x0, path, model, weights, spacing)

    monkeypatch.setattr(common, "resimulate", keep)
    assert astar.plan(sc.problem(), AStarOptions(resolution=1.0)).ok
    x0, path, model, weights = seen[-1]
    sequential = real(x0, [dataclasses.replace(p, x=None, c_o=None) for p in path], model, weights)
    k = len(path) // 2
    wrong = list(path)
    wrong[k] = dataclasses.replace(path[k], x=np.asarray(path[k].x) + 0.01)
    for variant in (path, wrong):
        ok, _, wps, cost, _ = real(x0, variant, model, weights)
        assert ok and sequential[0]
        assert len(wps) == len(sequential[2])
        assert max(float(np.abs(a.followers - b.followers).max()) for a, b in zip(wps, sequential[2], strict=True)) < 1e-9
        assert math.isclose(cost.total, sequential[3].total, rel_tol=1e-12)


@given(st.floats(0.05, 1.0), st.floats(0.0, 1.0), st.floats(-10.0, 10.0), st.sampled_from(_LAMBDAS))
def test_the_clearance_budget_term_is_below_every_edges_obstacle_cost(a_q, frac, m, lam):
    # a e^{-a m} >= min(phi(a_q), phi(1)) - lam m for every a in [a_q, 1] and every m
    a = a_q + frac * (1.0 - a_q)
    psi = min(float(_phi(np.array([a_q]), lam)[0]), float(_phi(np.ones(1), lam)[0]))
    assert a * math.exp(-a * m) >= psi - lam * m - 1e-12


def test_the_heuristic_never_exceeds_the_cost_of_a_path_the_controller_really_drives():
    # the leader's guide path driven by the controller, in one shape that fits all the way: at every
    # node the clearance-budget bound must stay below the cost of the rest of that path
    for name, shape in (("single_file", "column"), ("narrow_passage", "rectangle")):
        sc = load(name)
        p = sc.problem()
        model, w = p.model, p.weights
        variants = p.variants(1)
        f = next(v for v in variants if v.name == shape)
        start, goal, res = np.asarray(p.start, float), np.asarray(p.goal, float), sc.planner.astar.resolution
        offsets = tuple(v.offsets for v in variants)
        h = leader_cost_to_go(model, start, goal, res, p.goal_tolerance, w, TeamShapes(offsets, offsets, model.control.stall_tol))
        assert h.slopes, "the clearance budget applies in these worlds"
        guide = leader_guide_path(model, start, goal, p.goal_tolerance, w, res)
        x = start + f.offsets
        c = model.world.clearance(x)
        states, costs = [c], []
        for a, b in itertools.pairwise(guide):
            out = simulate_edge(x, b, f.offsets, model, c_start=c)
            assert out.ok, (name, out.reason)
            costs.append(edge_cost(float(np.linalg.norm(b - a)), out.x, f.offsets, f.beta, out.c_o, c, model.safety.o_s, False, w).total)
            x, c = out.x, out.c_o
            states.append(c)
        assert float(np.linalg.norm(guide[-1] - goal)) <= p.goal_tolerance
        remaining = [*np.cumsum(costs[::-1])[::-1].tolist(), 0.0]
        for pk, ck, rest in zip(guide, states, remaining, strict=True):
            cell = (round((pk[0] - start[0]) / res), round((pk[1] - start[1]) / res))
            assert h.budget_bound(cell, h.mean_clearance(ck)) <= rest + 1e-9, (name, cell)
        # and it is the tighter bound here: at the start it exceeds the leader-only grid bound
        assert h.budget_bound((0, 0), h.mean_clearance(states[0])) > h.base((0, 0)) + 1.0


@given(st.integers(0, 10_000), st.sampled_from([0.5, 1.0]))
@settings(max_examples=25, deadline=None)
def test_the_least_follower_clearance_bound_is_above_the_slots_true_clearance(seed, res):
    # the heuristic's a comes from an upper bound of the least follower clearance: it must never be
    # below the true least clearance over the slots (plus the stall tolerance it adds)
    rng = np.random.default_rng(seed)
    boxes = [Box(f"b{i}", (*rng.uniform(2, 18, 2), 1.0), (*rng.uniform(0.5, 3, 2), 2.0), float(rng.uniform(0, 3))) for i in range(5)]
    world = World(((0.0, 0.0), (20.0, 12.0)), tuple(boxes))
    offsets = np.vstack([[0.0, 0.0], rng.uniform(-3, 3, (int(rng.integers(1, 8)), 2))])
    start = np.array([1.0, 1.0])
    gx, gy = np.meshgrid(np.arange(0, int(19 / res)), np.arange(0, int(11 / res)), indexing="ij")
    pts = start + res * np.stack([gx.ravel(), gy.ravel()], axis=1)
    cl = world.clearance(pts).reshape(gx.shape)
    ub = _least_follower_clearance(cl, offsets, res, 0.75)
    true = world.clearance((pts[:, None, :] + offsets[None, 1:]).reshape(-1, 2)).reshape(len(pts), -1).min(axis=1)
    assert np.all(ub.ravel() - 0.75 >= true - 1e-9)
    assert np.isfinite(ub).mean() > 0.5  # most cells have their slots on the grid: the bound says something


@given(st.floats(0.0, 1.0), st.floats(0.0, 1.0), st.floats(0.1, 3.0))
def test_the_base_bound_takes_the_least_obstacle_term_over_every_possible_a(a_q, frac, length):
    # a e^{-a L} is unimodal in a: over [a_q, 1] it is least at an end (for a L > 1 it falls with a)
    a = a_q + frac * (1.0 - a_q)
    assert a * math.exp(-a * length) >= min(a_q * math.exp(-a_q * length), math.exp(-length)) - 1e-12


def test_a_retraction_pulls_a_sample_into_the_middle_of_a_passage_it_missed():
    # the paper's passage (y in [18.5, 20.5]): the squeezed rectangle fits with its leader's y in
    # [19.78, 20.22]; a sample at y = 20.45 is moved across (the normal is the y axis) to the shift
    # where the rectangle's least clearance is largest, y = 20.0
    sc = load("narrow_passage")
    m, lib = sc.model, {f.name: f for f in sc.library}
    rect, circle = lib["rectangle"], lib["circle"]
    q = np.array([22.5, 20.45])
    assert not formation_fits(q, rect, m)
    moved = retract(q, np.array([0.0, 1.0]), [circle, rect], m, width=0.6, step=0.05)
    assert moved is not None
    p, k = moved
    assert k == 1  # the circle fits nowhere on the segment: the next formation in order
    assert formation_fits(p, rect, m) and p[0] == q[0]
    assert abs(p[1] - 20.0) < 0.026
    # too far out for the window: nothing fits; in free space a formation that fits stays put
    assert retract(np.array([22.5, 21.5]), np.array([0.0, 1.0]), [rect], m, width=0.6, step=0.05) is None
    free = np.array([5.0, 20.0])
    moved = retract(free, np.array([0.0, 1.0]), [circle], m, width=0.6, step=0.05)
    assert moved is not None and np.array_equal(moved[0], free) and moved[1] == 0


@given(x=st.floats(1.0, 35.0), y=st.floats(10.0, 29.0), ang=st.floats(0.0, 2 * math.pi))
@settings(max_examples=60, deadline=None)
def test_a_retracted_sample_is_where_its_formation_fits(x, y, ang):
    sc = load("narrow_passage")
    m = sc.model
    moved = retract(np.array([x, y]), np.array([math.cos(ang), math.sin(ang)]), sc.library, m, width=0.6, step=0.05)
    if moved is not None:
        p, k = moved
        assert formation_fits(p, sc.library[k], m)
        assert np.linalg.norm(p - (x, y)) <= 0.6 + 1e-9
        assert all(not formation_fits(p2, f, m) for f in sc.library[:k] for p2 in _shifts((x, y), ang))

        # ... at the shift with the most room (clearance counted up to c_c) among those where it fits
        def room(q: np.ndarray) -> float:
            return float(m.world.clearance(q[None] + sc.library[k].offsets, cap=m.clear.c_c).min())

        assert all(room(p) >= room(p2) - 1e-9 for p2 in _shifts((x, y), ang) if formation_fits(p2, sc.library[k], m))


def _shifts(p: tuple[float, float], ang: float) -> list[np.ndarray]:
    return [np.asarray(p) + s * np.array([math.cos(ang), math.sin(ang)]) for s in np.arange(-0.6, 0.6 + 1e-9, 0.05)]


def test_rrtstar_enters_the_narrow_passage_for_every_seed():
    """Seed 4 used to draw 600 samples without entering the passage: every failed switch in place
    at the mouth added another copy of the same node, and each copy took five failed extensions
    before it was retired. Seeds 0 and 2 took 172 and 245 samples with the guide samples spread
    along the whole guide (now 30-84)."""
    sc = load("narrow_passage")
    for seed in range(5):
        r = rrtstar.plan(sc.problem(), dataclasses.replace(sc.planner.rrtstar, seed=seed, stop_at_first=True))
        assert r.status == "ok", (seed, r.message)
        assert r.stats.iterations < 150, (seed, r.stats.iterations)


def test_rrtstar_refines_its_first_solution_for_refine_s_then_answers():
    sc = load("narrow_passage")
    ticks = [0.0]

    def clock() -> float:  # 1 ms a look: the plan's time is its number of looks, not the machine's speed
        ticks[0] += 0.001
        return ticks[0]

    def plan(**kw):
        return rrtstar.plan(sc.problem(), dataclasses.replace(sc.planner.rrtstar, seed=1, **kw), Deadline(1e6, clock))

    first = plan(stop_at_first=True)
    at_once = plan(refine_s=0.0)
    assert at_once.status == first.status == "ok" and at_once.stats.iterations == first.stats.iterations
    assert at_once.cost.total == first.cost.total
    some = plan(refine_s=0.5)
    assert first.stats.iterations < some.stats.iterations < sc.planner.rrtstar.max_iterations
    assert some.stats.first_solution_s is not None and some.stats.time_s >= some.stats.first_solution_s + 0.5
    assert some.cost.total <= first.cost.total
    with pytest.raises(ValueError, match="refine_s must be >= 0 seconds"):
        rrtstar.RRTStarOptions(refine_s=-1.0)


def test_a_time_limit_that_runs_out_while_the_heuristics_grid_is_built_ends_the_plan_there():
    """A fine grid over the paper's world takes seconds to prepare: the deadline is looked at between
    the preparation's phases, so the plan ends as a timeout instead of running on to its end."""
    calls = []

    def clock() -> float:
        calls.append(None)
        return 0.0 if len(calls) < 3 else 100.0  # the limit runs out after the first looks

    sc = load("narrow_passage")
    r = astar.plan(sc.problem(), dataclasses.replace(sc.planner.astar, resolution=0.25), Deadline(1.0, clock))
    assert r.status == "timeout" and "while the heuristic's grid was built" in r.message
    assert r.stats.nodes_expanded == 0


def test_a_team_that_no_shape_lets_through_is_told_why_and_a_turned_single_file_passes():
    """single_file turned by 90 degrees: the corridor runs along y, so 'column' (single file along x)
    cannot pass and A* says why; 'line' (single file along y) passes."""
    t = (SCENARIOS / "single_file.toml").read_text()
    for old, new in (
        ("[[0.0, 0.0], [34.0, 16.0]]", "[[0.0, 0.0], [16.0, 34.0]]"),
        ("center = [17.0, 12.3, 1.0], size = [10.0, 7.4, 2.0]", "center = [12.3, 17.0, 1.0], size = [7.4, 10.0, 2.0]"),
        ("center = [17.0, 3.7, 1.0], size = [10.0, 7.4, 2.0]", "center = [3.7, 17.0, 1.0], size = [7.4, 10.0, 2.0]"),
        ("start = [4.0, 8.0]", "start = [8.0, 4.0]"),
        ("goal = [30.0, 8.0]", "goal = [8.0, 30.0]"),
    ):
        assert old in t
        t = t.replace(old, new)
    blocked = loads(t, "north.toml")
    r = astar.plan(blocked.problem(), blocked.planner.astar, Deadline(60.0, time.monotonic))
    assert r.status == "no_path" and "'column' is single file along x and 'line' along y" in r.message, r.message
    turned = loads(t.replace('"circle", "rectangle", "column"', '"circle", "rectangle", "line"'), "north.toml")
    r = astar.plan(turned.problem(), turned.planner.astar, Deadline(60.0, time.monotonic))
    assert r.ok and "line" in {w.formation for w in r.waypoints}


def test_the_final_pass_takes_out_a_short_detour_through_a_third_shape_when_that_costs_less(monkeypatch):
    """rrtstar.fewer_switches: a plan whose stretch in one shape is broken by two nodes in another
    (as random sampling leaves them) gets its own shape back there: two switches fewer, cheaper;
    a plan with no short stretch between two others is left as it is."""
    from formation.planning import final_pass as common
    from formation.planning.prediction import assign_slots

    sc = load("single_file")
    seen = []
    real = common.resimulate

    def keep(x0, path, model, weights, spacing=0.3):
        seen.append((x0, path))
        return real(x0, path, model, weights, spacing)

    monkeypatch.setattr(common, "resimulate", keep)
    problem = sc.problem()
    assert astar.plan(problem, AStarOptions(resolution=1.0)).ok
    monkeypatch.setattr(common, "resimulate", real)
    x0, path = seen[-1]
    path = path if path[-1].x is not None else path[:-1]  # without the exact-goal tail verify_path adds
    goal = np.asarray(problem.goal)
    ok, _, wps, cost, _ = common.verify_path(x0, path, goal, problem.model, problem.weights)
    assert ok and cost.switches == 1  # circle, then column through the passage
    clock = time.monotonic
    same = rrtstar.fewer_switches(x0, path, goal, problem, wps, cost, 3.0, Deadline(60.0, clock))
    assert same[1] == cost and same[2] == 0  # nothing to try

    k = 3  # two nodes early in the circle's stretch (in the open) become a column's
    column = problem.formation("column")
    tau = assign_slots(np.asarray(path[k - 1].p) + path[k - 1].offsets, column.offsets)
    detour = [
        *path[:k],
        *(dataclasses.replace(p, name="column", scale=1.0, offsets=tau, beta=column.beta, x=None, c_o=None) for p in path[k : k + 2]),
        *path[k + 2 :],
    ]
    assert detour[k - 1].name == "circle" and detour[k + 2].name == "circle"
    ok, _, dwps, dcost, _ = common.verify_path(x0, detour, goal, problem.model, problem.weights)
    assert ok and dcost.switches == 3 and dcost.total > cost.total

    fwps, fcost, tried = rrtstar.fewer_switches(x0, detour, goal, problem, dwps, dcost, 3.0, Deadline(60.0, clock))
    assert fcost.switches == 1 and fcost.total < dcost.total and tried >= 1
    assert [w.formation for w in fwps[: len(wps) // 2]] == [w.formation for w in wps[: len(wps) // 2]]
    assert fcost.total == pytest.approx(cost.total, rel=1e-9)  # the plan the search had found
    # off: max_len 0 leaves the detour; a deadline already past stops before any re-simulation
    assert rrtstar.fewer_switches(x0, detour, goal, problem, dwps, dcost, 0.0, Deadline(60.0, clock))[2] == 0
    ticks = iter(range(100))
    assert rrtstar.fewer_switches(x0, detour, goal, problem, dwps, dcost, 3.0, Deadline(0.5, lambda: float(next(ticks))))[2] == 0
    # its own budget (a leader's refine_s): none when a re-simulation, as long as expected, would overrun it
    assert rrtstar.fewer_switches(x0, detour, goal, problem, dwps, dcost, 3.0, Deadline(60.0, clock), until_s=0.0)[2] == 0
    assert rrtstar.fewer_switches(x0, detour, goal, problem, dwps, dcost, 3.0, Deadline(60.0, clock), expect_s=61.0)[2] == 0


@pytest.mark.parametrize("name", ["narrow_passage", "zigzag"])
def test_every_rrt_star_node_is_what_a_fresh_prediction_of_its_path_gives(name):
    # After a rewire the rewired node's descendants were predicted from its old state; they are
    # marked and predicted again when used. Walking the grown tree from the root, every live node
    # (brought up to date where marked) must be exactly what predicting its path afresh gives: its
    # robots, clearances and cost-to-come.
    from formation.costs import EdgeCost
    from formation.planning.prediction import predict
    from formation.planning.rrtstar import Tree

    sc = load(name)
    opts = dataclasses.replace(sc.planner.rrtstar, prune_switches=0.0)
    tree = Tree(sc.problem(), opts, Deadline(), None)
    tree.grow()
    nodes = tree.nodes
    assert tree.rewired > 5  # the tree was rewired: descendants were marked
    marked = sum(nd.dirty and not nd.dead for nd in nodes)
    order, checked = [0], 0
    while order:
        i = order.pop()
        for j in sorted(nodes[i].children):
            if not tree.refresh(j):
                continue
            nd, parent = nodes[j], nodes[i]
            out = predict(sc.model, parent.x[None], nd.p[None], nd.tau[None], parent.c_o[None], np.array([tree.variants[nd.v].beta]))
            assert out.ok[0], j
            e = EdgeCost.of(
                float(np.linalg.norm(nd.p - parent.p)),
                float(out.g[0, 0]),
                float(out.g[0, 1]),
                tree.keys[nd.v] != tree.keys[parent.v],
                sc.weights,
            )
            assert np.array_equal(nd.x, out.x[0]) and np.array_equal(nd.c_o, out.c_o[0]), j
            assert math.isclose(nd.g, parent.g + e.total, rel_tol=1e-12), (j, nd.g, parent.g + e.total)
            checked += 1
            order.append(j)
    assert checked > 100 and marked > 0, (checked, marked)
