"""Executing a plan with the runtime's own logic (Tracker, follower_command, integrate) in a pure
closed loop: the same decisions the leader and follower processes make, without the bus."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from formation.control import min_pair_distance
from formation.geometry import Box, FclWorld, World
from formation.mission import (
    CLOSE_IN_LOOKAHEAD_M,
    CloseIn,
    Pacing,
    Tracker,
    collisions,
    follower_command,
    grid_route,
    integrate,
    near_path,
    nearest_on_path,
    obstacles_on_robots,
    plan_conflict,
    point_on_path,
    resume_index,
    safe_command,
)
from formation.params import Robot
from formation.planning import Deadline, astar
from formation.team import REJOIN_DISTANCE_M, robot_boxes
from tests.conftest import load


@pytest.fixture(scope="module")
def narrow_plan():
    sc = load("narrow_passage")
    res = astar.plan(sc.problem(), sc.planner.astar, Deadline())
    assert res.ok
    return sc, res


def closed_loop(sc, res, dt=0.02, max_ticks=20_000, predicted=False):
    lead = np.array([w.leader for w in res.waypoints])
    offs = np.array([w.offsets for w in res.waypoints])
    model = sc.model
    pred = np.array([w.positions() for w in res.waypoints]) - lead[:, None] if predicted else None
    tr = Tracker(lead, offs, model, predicted=pred)
    x = res.waypoints[0].positions().copy()
    fw = FclWorld(model.world)
    hits, min_pair, states = [], np.inf, []
    for _tick in range(max_ticks):
        step = tr.step(x, dt)
        if step.state == "reached":
            return x, hits, min_pair, states, tr
        u = np.zeros_like(x)
        u[0] = safe_command(0, step.u, x, model, dt)
        for k in range(1, x.shape[0]):
            u[k] = follower_command(k, x, tr.tau, model, dt)
        x, _ = integrate(x, u, model.control.v_max, dt)
        hits += collisions(x, fw)
        min_pair = min(min_pair, min_pair_distance(x))
        states.append((tr.index, x.copy()))
    raise AssertionError(f"not reached after {max_ticks} ticks; waypoint {tr.index}/{len(lead) - 1}, state {step.state}")


@pytest.mark.parametrize("predicted", [False, True], ids=["slots", "slots-or-prediction"])
def test_the_runtime_loop_executes_the_paper_plan_safely(narrow_plan, predicted):
    sc, res = narrow_plan
    x, hits, min_pair, states, _tr = closed_loop(sc, res, predicted=predicted)
    assert np.linalg.norm(x[0] - np.asarray(sc.goal)) <= sc.goal_tolerance
    assert hits == []  # FCL ground truth: no robot box touches an obstacle or another robot
    assert min_pair >= sc.model.pair_min  # the pair safety distance holds under simultaneous moves
    # the team really switched: while the leader crossed the wall (x in 19.5..25.5) the active slots were the rectangle's
    names = [res.waypoints[i].formation for i, xs in states if 19.5 <= xs[0, 0] <= 25.5]
    assert names and set(names) == {"rectangle"}


def test_the_leader_waits_for_followers_at_a_switch(narrow_plan):
    sc, res = narrow_plan
    lead = np.array([w.leader for w in res.waypoints])
    offs = np.array([w.offsets for w in res.waypoints])
    tr = Tracker(lead, offs, sc.model)
    i = next(k for k in range(len(offs) - 1) if not np.allclose(offs[k], offs[k + 1]))
    tr.index = i
    x = lead[i] + offs[i]
    x[1:] += np.array([0.0, 0.3])  # the team at the switch waypoint, not yet settled in the old shape
    s = tr.step(x, 0.02)
    assert s.state == "waiting" and np.allclose(s.u, 0) and tr.index == i
    x = lead[i] + offs[i]  # settled: the switch edge begins towards the new slots, where the team must settle again
    s = tr.step(x, 0.02)
    assert tr.index == i + 1 and s.state == ("waiting" if np.allclose(lead[i], lead[i + 1]) else "executing")
    assert s.error == pytest.approx(float(np.max(np.linalg.norm(offs[i, 1:] - offs[i + 1, 1:], axis=1))))


def test_pacing_slows_the_leader_as_followers_fall_behind(narrow_plan):
    sc, res = narrow_plan
    lead = np.array([w.leader for w in res.waypoints])
    offs = np.array([w.offsets for w in res.waypoints])
    speeds = []
    for lag in (0.0, 0.5, 2.0):
        tr = Tracker(lead, offs, sc.model, start_index=3)
        x = lead[1] + offs[3]
        x[1:] -= np.array([lag, 0.0])
        speeds.append(float(np.linalg.norm(tr.step(x, 0.02).u)))
    assert speeds[0] == pytest.approx(sc.model.control.v_leader)
    assert speeds[0] > speeds[1] > 0 and speeds[2] == 0


def test_a_follower_where_the_plan_predicted_it_does_not_hold_the_leader_at_a_waypoint(narrow_plan):
    """Mid-edge, a slot may lie in a wall: the prediction has the follower blocked short of it and the
    leader going on. With the predicted places the leader passes such a waypoint as the prediction
    did; by slots alone it would stop there and wait for a follower that cannot come."""
    sc, res = narrow_plan
    lead = np.array([w.leader for w in res.waypoints])
    offs = np.array([w.offsets for w in res.waypoints])
    i = 30
    assert np.allclose(offs[i - 1], offs[i]) and np.allclose(offs[i], offs[i + 1])  # no switch here: may be passed
    pred = np.repeat(offs[i][None], len(offs), axis=0)
    pred[i, 1] += np.array([-0.3, 0.5])  # follower 1 predicted 0.58 m short of its slot
    x = lead[i] + pred[i]
    by_slots = Tracker(lead, offs, sc.model, start_index=i)
    s = by_slots.step(x, 0.02)
    assert s.state == "waiting" and by_slots.index == i and s.error == pytest.approx(np.hypot(0.3, 0.5))
    by_plan = Tracker(lead, offs, sc.model, start_index=i, predicted=pred)
    s = by_plan.step(x, 0.02)
    assert s.state == "executing" and by_plan.index == i + 1 and float(np.linalg.norm(s.u)) > 0
    with pytest.raises(ValueError, match="predicted must be shaped like offsets"):
        Tracker(lead, offs, sc.model, predicted=pred[:, :2])


def test_a_follower_pinned_far_behind_stops_the_leader_on_the_way_and_is_reported_stuck(narrow_plan):
    """The leader held on the way (slot error beyond stop_error) by a follower that makes no progress
    is stuck after stuck_s, as when waiting at a waypoint; a follower still closing in is waited for."""
    sc, res = narrow_plan
    lead = np.array([w.leader for w in res.waypoints])
    offs = np.array([w.offsets for w in res.waypoints])
    dt = 0.02
    ticks = int(Pacing().stuck_s / dt) + 2
    for closing in (False, True):
        tr = Tracker(lead, offs, sc.model, start_index=3)
        x = lead[1] + offs[3]
        x[3] -= np.array([5.0, 0.0])  # 5 m behind its slot: the leader may not move
        states = []
        for _ in range(ticks):
            s = tr.step(x, dt)
            assert np.allclose(s.u, 0) and tr.index == 3
            states.append(s.state)
            if closing:
                x[3] += np.array([0.01, 0.0])  # 3 m closer over the run, still beyond stop_error
        if closing:
            assert set(states) == {"executing"}
        else:
            assert states[-1] == "stuck" and states.index("stuck") == pytest.approx(Pacing().stuck_s / dt, abs=2)


def test_a_plan_made_while_the_team_moved_on_is_joined_where_the_team_is_or_refused_as_stale(narrow_plan):
    _sc, res = narrow_plan
    lead = np.array([w.leader for w in res.waypoints])
    offs = np.array([w.offsets for w in res.waypoints])
    p = Pacing()
    asked = lead[0] + offs[0]
    assert resume_index(lead, offs, asked, asked, p) == 1  # the team has not moved: the plan is from here
    # the team went on 2.1 m along the route while the plan was computed: joined where the leader is
    now = lead[0] + np.array([2.1, 0.0]) + offs[0]
    k = resume_index(lead, offs, now, asked, p)
    assert k is not None and lead[k - 1, 0] <= now[0, 0] <= lead[k, 0]
    # beside the plan (3 m off it): stale
    assert resume_index(lead, offs, now + np.array([0.0, 3.0]), asked, p) is None
    # the plan was made to wait for follower 3, 8 m back, and the others went 10 m on meanwhile: the
    # plan's waypoint where the leader now is has follower 3 18 m from its slot, not 8: stale
    asked_join = asked.copy()
    asked_join[3] -= np.array([8.0, 0.0])
    now_join = lead[0] + np.array([10.0, 0.0]) + offs[0]
    now_join[3] = asked_join[3]
    assert resume_index(lead, offs, now_join, asked_join, p) is None
    # ... while the team that waited for it where the plan begins is not
    assert resume_index(lead, offs, asked_join + np.array([0.3, 0.0]), asked_join, p) is not None
    # a plan that does not begin where the team was asked from is stale, even with the team standing
    aside = asked + np.array([0.0, 3.0])
    assert resume_index(lead, offs, aside, aside, p) is None


def test_safe_command_backs_off_before_a_neighbour():
    sc = load("open_field")
    model = sc.model
    x = np.array([[5.0, 5.0], [5.0 + model.pair_min + 0.001, 5.0], [3.0, 5.0]])
    u = safe_command(1, np.array([-1.0, 0.0]), x, model, 0.02)
    assert float(np.linalg.norm(u)) < 0.1  # halved until the step no longer crosses the pair distance
    assert float(np.linalg.norm(x[1] + u * 0.02 - x[0])) >= model.pair_min or np.allclose(u, 0)
    assert np.allclose(safe_command(1, np.array([1.0, 0.0]), x, model, 0.02), [1.0, 0.0])  # moving away is fine


def test_a_new_obstacle_on_the_path_conflicts_and_one_far_away_does_not(narrow_plan):
    sc, res = narrow_plan
    lead = np.array([w.leader for w in res.waypoints])
    offs = np.array([w.offsets for w in res.waypoints])
    x0 = res.waypoints[0].positions()
    robot = sc.world.robot
    aside, new = Box("aside", (12.0, 28.0, 1.0), (1.0, 1.0, 2.0)), Box("new", (12.0, 20.0, 1.0), (1.0, 1.0, 2.0))
    on_path = World(sc.world.bounds, (aside, new), robot)
    far = World(sc.world.bounds, (Box("new", (5.0, 12.0, 1.0), (1.0, 1.0, 2.0)),), robot)
    why = plan_conflict(lead, offs, 1, x0, on_path, sc.model)
    assert why is not None and "overlaps obstacle 'new' at (12.00, 20.00) by" in why, why
    assert plan_conflict(lead, offs, 1, x0, far, sc.model) is None
    # behind the team it no longer matters
    assert plan_conflict(lead, offs, len(lead) - 1, lead[-1] + offs[-1], on_path, sc.model) is None
    assert near_path(lead, 1, np.array([12.0, 21.0]), 1.5) and not near_path(lead, 1, np.array([5.0, 12.0]), 1.5)


def test_integrate_saturates_speed_and_ignores_non_finite_commands():
    x = np.zeros((2, 2))
    xn, u = integrate(x, np.array([[3.0, 4.0], [np.nan, 1.0]]), 1.0, 0.1)
    assert np.allclose(u[0], [0.6, 0.8]) and np.allclose(u[1], [0.0, 1.0]) and np.allclose(xn, u * 0.1)


def test_late_and_sparse_commands_stay_safe_under_the_worlds_time_to_live(narrow_plan):
    """The real-time failure mode under load, with the world's semantics (world_sim.world): agents
    act on a state 3 ticks old, answer only every other tick, and a command is applied only while
    the state it answers is younger than the TTL (5 ticks). The team still reaches the goal with no
    box touching another or an obstacle (FCL) and every pair above d_s."""
    sc, res = narrow_plan
    dt, ttl_ticks, lag, every = 0.02, 5, 3, 2
    lead = np.array([w.leader for w in res.waypoints])
    offs = np.array([w.offsets for w in res.waypoints])
    model = sc.model
    tr = Tracker(lead, offs, model)
    x = res.waypoints[0].positions().copy()
    fw = FclWorld(model.world)
    history = [x.copy()] * (lag + 1)
    cmds = np.zeros_like(x)
    answered = -(10**9)
    hits: list = []
    min_pair = np.inf
    for tick in range(12_000):
        if tick % every == 0:
            old = history[-1 - lag]
            step = tr.step(old, dt * every)
            if step.state == "reached":
                break
            cmds[0] = safe_command(0, step.u, old, model, ttl_ticks * dt)
            for k in range(1, len(x)):
                cmds[k] = follower_command(k, old, tr.tau, model, ttl_ticks * dt)
            answered = tick - lag
        u = cmds if tick - answered < ttl_ticks else np.zeros_like(cmds)
        x, _ = integrate(x, u, model.control.v_max, dt)
        history.append(x.copy())
        hits += collisions(x, fw)
        min_pair = min(min_pair, min_pair_distance(x))
    else:
        raise AssertionError("the goal was not reached")
    assert hits == []
    assert min_pair >= model.safety.d_s


def test_a_safe_command_is_the_controllers_back_off_of_one_robot_with_the_others_held():
    from hypothesis import given
    from hypothesis import strategies as st

    from tests.oracle import oracle_model
    from tests.oracle.control import unsafe_agents

    sc = load("open_field")
    model = sc.model
    om = oracle_model(model)
    dt = model.control.dt

    @given(st.integers(0, 10_000), st.floats(0.05, 2.0))
    def check(seed, spread):
        rng = np.random.default_rng(seed)
        x = np.array([6.0, 5.8]) + rng.normal(0.0, spread, (3, 2))
        for k in range(3):
            u = rng.normal(0.0, 0.6, 2)
            got = safe_command(k, u, x, model, dt)
            # halved (up to max_backoff times) until the step is safe by the full check, else zero
            want = np.zeros(2)
            for h in range(model.control.max_backoff + 1):
                xn = x.copy()
                xn[k] = x[k] + (u * 0.5**h) * dt
                if not unsafe_agents(xn, x, om)[k]:
                    want = u * 0.5**h
                    break
            assert np.allclose(got, want, rtol=0, atol=1e-12), (seed, k)

    check()


def test_obstacles_on_robots_names_each_obstacle_with_the_robots_it_overlaps() -> None:
    boxes = (Box("a", (2.0, 2.0, 1.0), (1.0, 1.0, 2.0)), Box("b", (8.0, 8.0, 1.0), (1.0, 1.0, 2.0)))
    world = World(((0.0, 0.0), (10.0, 10.0)), boxes, Robot())
    x = np.array([[2.0, 2.0], [2.6, 2.0], [5.0, 5.0]])  # robot 1's box reaches into a; nobody near b
    assert obstacles_on_robots(x, world) == [("a", [0, 1])]
    assert obstacles_on_robots(np.array([[5.0, 5.0]]), world) == []


def test_the_nearest_point_of_a_path_and_the_point_at_an_arc_length_agree_with_dense_sampling():
    rng = np.random.default_rng(2)
    path = np.array([[0.0, 0.0], [4.0, 0.0], [4.0, 3.0], [4.0, 3.0], [9.0, 5.0]])  # a repeated point too
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    dense_s = np.linspace(0.0, seg.sum(), 20001)
    dense = np.array([point_on_path(path, float(t)) for t in dense_s[::20]])
    for _ in range(50):
        p = rng.uniform(-2, 11, 2)
        s = nearest_on_path(path, p)
        best = float(np.min(np.linalg.norm(dense - p, axis=1)))
        assert float(np.linalg.norm(point_on_path(path, s) - p)) <= best + 1e-9
    assert np.allclose(point_on_path(path, -1.0), path[0]) and np.allclose(point_on_path(path, 1e9), path[-1])
    assert np.allclose(point_on_path(path, 5.5), [4.0, 1.5])
    assert nearest_on_path(path[:1], np.array([3.0, 3.0])) == 0.0


def _close_in(model, x, agent, team, straight=False, max_ticks=6000, dt=0.02):
    """Move robot `agent` alone (the team stands) with CloseIn until it stops; returns its track,
    the FCL hits and the least pair distance."""
    fw, closing = FclWorld(model.world), CloseIn(agent)
    x = x.copy()
    track, hits, min_pair = [x[agent].copy()], [], np.inf
    for _ in range(max_ticks):
        if straight:  # for comparison: straight at the leader, made safe the same way
            d = x[team[0]] - x[agent]
            u = safe_command(agent, model.control.v_max * d / np.linalg.norm(d), x, model, dt)
        else:
            u = closing.command(x, team, model, dt)
        if float(np.linalg.norm(u)) < 1e-9:
            break
        x[agent] = x[agent] + u * dt
        track.append(x[agent].copy())
        hits += collisions(x, fw)
        min_pair = min(min_pair, min_pair_distance(x))
    return np.array(track), hits, min_pair


def _gap(x, team, p):
    return float(np.min(np.linalg.norm(x[list(team)] - p, axis=1)))


def test_a_follower_outside_the_team_closes_in_through_the_passage(narrow_plan):
    # The team stands at the goal, past the wall; the follower is back at the start, 25 m behind and
    # above the passage's line, so heading straight at the leader it runs into the wall and stops.
    # Along its route it comes through the passage to a team mate, safely, and stops there.
    sc, res = narrow_plan
    x = res.waypoints[-1].positions().copy()
    stray = 3
    x[stray] = (5.0, 23.0)
    team = tuple(i for i in range(sc.n) if i != stray)
    track, hits, min_pair = _close_in(sc.model, x, stray, team)
    x[stray] = track[-1]
    assert _gap(x, team, x[stray]) <= REJOIN_DISTANCE_M, f"stopped {_gap(x, team, x[stray]):.1f} m from the team at {track[-1]}"
    assert hits == [] and min_pair >= sc.model.pair_min
    assert float(np.max(track[:, 0])) > 22.0  # into the wall's x range (19.5..25.5): in the passage
    assert np.allclose(CloseIn(stray).command(x, team, sc.model, 0.02), 0.0)  # and it stays

    x[stray] = (5.0, 23.0)
    straight, hits, _ = _close_in(sc.model, x, stray, team, straight=True)
    assert hits == [] and float(np.max(straight[:, 0])) < 19.5  # held before the wall


def _cup_model(sc, extra=()):
    """A cup open to the west (back wall at x = 10) in a 40 x 20 m world: a robot inside it at
    (8, 10) and a team at x = 20 on the other side of its back wall."""
    boxes = (
        Box("back", (10.0, 10.0, 1.0), (1.0, 7.0, 2.0)),
        Box("north", (7.75, 13.0, 1.0), (5.5, 1.0, 2.0)),
        Box("south", (7.75, 7.0, 1.0), (5.5, 1.0, 2.0)),
        *extra,
    )
    return dataclasses.replace(sc.model, world=World(((0.0, 0.0), (40.0, 20.0)), boxes, sc.model.world.robot))


def _team_at(sc, stray, centre):
    x = np.array(centre) + 1.5 * np.stack([np.cos(np.arange(sc.n)), np.sin(np.arange(sc.n))], axis=1)
    x[stray] = (8.0, 10.0)
    return x, tuple(i for i in range(sc.n) if i != stray)


def test_a_follower_in_a_pocket_facing_away_from_the_team_goes_round_to_it(narrow_plan):
    # Straight at the team (and so along any path of the team's, which starts beyond the back wall)
    # the robot is held at the cup's back wall; its route leads out of the open side and round.
    sc, _ = narrow_plan
    model, stray = _cup_model(sc), 3
    x, team = _team_at(sc, stray, (20.0, 10.0))
    track, hits, min_pair = _close_in(model, x, stray, team)
    assert hits == [] and min_pair >= model.pair_min
    assert _gap(x, team, track[-1]) <= REJOIN_DISTANCE_M, f"stopped {_gap(x, team, track[-1]):.1f} m from the team at {track[-1]}"
    assert float(np.min(track[:, 0])) < 5.0  # out through the open side
    straight, hits, _ = _close_in(model, x, stray, team, straight=True)
    assert hits == [] and float(np.max(straight[:, 0])) < 9.5 and _gap(x, team, straight[-1]) > 9.0


def test_the_route_is_made_again_when_an_obstacle_appears_on_it_or_the_team_moves_away(narrow_plan):
    sc, _ = narrow_plan
    model, stray = _cup_model(sc), 3
    x, team = _team_at(sc, stray, (20.0, 10.0))
    closing = CloseIn(stray)
    closing.command(x, team, model, 0.02)
    first = closing.route
    assert first is not None
    north = float(np.max(first[:, 1])) > 13.5  # round one side of the cup (y 6.5..13.5) ...
    assert north or float(np.min(first[:, 1])) < 6.5
    # ... until a wall appears there: the new world's route goes round the other side
    wall = Box("new", (7.0, 16.5 if north else 3.5, 1.0), (12.0, 6.0, 2.0))
    walled = _cup_model(sc, (wall,))
    closing.command(x, team, walled, 0.02)
    assert closing.route is not None
    assert float(np.max(closing.route[:, 1])) <= 13.5 if north else float(np.min(closing.route[:, 1])) >= 6.5
    assert float(np.min(walled.world.clearance(closing.route[1:]))) >= walled.clear.c_c
    # the team moving 0.5 m leaves the route alone; 2 m away, the route follows it
    kept = closing.route
    x[list(team)] += (0.0, -0.5)
    closing.command(x, team, walled, 0.02)
    assert closing.route is kept
    x[list(team)] += (0.0, -1.5)
    closing.command(x, team, walled, 0.02)
    assert closing.route is not kept and _gap(x, team, closing.route[-1]) <= REJOIN_DISTANCE_M - 0.5 + 1e-9


def test_the_route_goes_round_a_lost_robot_standing_on_it(narrow_plan):
    sc, _ = narrow_plan
    model, stray = _cup_model(sc), 3
    x, team = _team_at(sc, stray, (20.0, 10.0))
    lost = 4  # follower 4 is out of the team, its robot far away ...
    team = tuple(i for i in team if i != lost)
    x[lost] = (35.0, 18.0)
    closing = CloseIn(stray)
    closing.command(x, team, model, 0.02)
    free_route = closing.route
    assert free_route is not None
    x[lost] = free_route[len(free_route) // 2]  # ... until it stops (lost) half-way along the route
    closing.command(x, team, model, 0.02)
    assert closing.route is not None
    body = World(model.world.bounds, robot_boxes([lost], x, model.world.robot), model.world.robot)
    gap = float(np.min(body.clearance(closing.route[1:])))
    assert gap >= model.clear.c_c, f"the route passes {gap:.2f} m from the lost robot"


def test_a_follower_at_its_routes_end_but_not_yet_near_the_team_goes_on(narrow_plan):
    # the route ends ROUTE_END_M from where a team mate stood; the team stepped back 0.9 m since
    # (less than would make the route stale), so its end is beyond REJOIN_DISTANCE_M of everyone
    sc, _ = narrow_plan
    model, stray = _cup_model(sc), 3
    x, team = _team_at(sc, stray, (20.0, 10.0))
    x[stray] = (14.0, 10.0)
    closing = CloseIn(stray)
    closing.command(x, team, model, 0.02)
    assert closing.route is not None
    x[stray] = closing.route[-1]
    x[list(team)] += (0.9, 0.0)
    assert _gap(x, team, x[stray]) > REJOIN_DISTANCE_M
    u = closing.command(x, team, model, 0.02)
    assert float(np.linalg.norm(u)) > 0.5 * model.control.v_max and float(u[0]) > 0.0  # towards the team


def test_a_follower_going_round_a_corner_of_its_route_does_not_head_into_the_box(narrow_plan):
    # A route hugging a box at 6 cm, east along its north face and south down its east face. From
    # 0.1 m before the corner the point CLOSE_IN_LOOKAHEAD_M ahead lies on the east face, and the
    # straight way there cuts through the box: heading for it, the safe command would hold the robot
    # for good (a review found that for one robot in 30 in random worlds). It heads for a nearer
    # point instead and gets round, never closer than c_s.
    sc, _ = narrow_plan
    robot = sc.model.world.robot
    model = dataclasses.replace(sc.model, world=World(((0.0, 0.0), (20.0, 20.0)), (Box("b", (10.0, 10.0, 1.0), (2.0, 2.0, 2.0)),), robot))
    hx, hy = 1.0 + robot.size[0] / 2 + 0.06, 1.0 + robot.size[1] / 2 + 0.06  # centres 6 cm clear of the box
    route = np.array([[7.0, 10.0 + hy], [10.0 + hx, 10.0 + hy], [10.0 + hx, 5.0]])
    x = np.array([[10.0 + hx, 1.0], [10.0 + hx - 0.1, 10.0 + hy]])  # the mate far south; robot 1 before the corner
    world, c_s = model.world, model.clear.c_s
    cut = point_on_path(route, nearest_on_path(route, x[1]) + CLOSE_IN_LOOKAHEAD_M)
    assert float(world.clearance(np.linspace(x[1], cut, 50)).min()) < 0.0  # the straight way into the box
    closing = CloseIn(1)
    closing.command(x, (0,), model, 0.1)
    closing.route = route  # as if its own grid had come out this way
    low = np.inf
    for _ in range(200):  # whole steps of dt, each made safe for where it ends
        u = closing.command(x, (0,), model, 0.1)
        x[1] = x[1] + u * 0.1
        low = min(low, float(world.clearance(x[1:2])[0]))
        if x[1, 1] < 8.0:
            break
    assert x[1, 1] < 8.0, f"held at {x[1]} (|u| = {np.linalg.norm(u):.2f})"
    assert low >= c_s - 1e-9


def test_a_follower_without_a_route_looks_again_once_it_has_moved(narrow_plan):
    # An obstacle landed on the robot: no grid point round it is open, so no route. Heading straight
    # at the team it gets out; from 2 m away a route exists and is made (before, only the team or
    # the world changing would make one).
    sc, _ = narrow_plan
    boxes = (Box("rock", (5.0, 10.0, 1.0), (2.0, 2.0, 2.0)), Box("wall", (10.0, 10.0, 1.0), (1.0, 12.0, 2.0)))
    model = dataclasses.replace(sc.model, world=World(((0.0, 0.0), (20.0, 20.0)), boxes, sc.model.world.robot))
    x = np.array([[15.0, 10.0], [5.0, 10.0]])
    closing = CloseIn(1)
    closing.command(x, (0,), model, 0.1)
    assert closing.route is None
    x[1] = (5.0, 12.0)
    closing.command(x, (0,), model, 0.1)
    assert closing.route is not None and float(np.max(closing.route[:, 1])) > 16.0  # round the wall's end


def test_a_grid_route_keeps_its_clearance_moves_by_grid_steps_and_ends_near_a_target(narrow_plan):
    sc, _ = narrow_plan
    world = sc.model.world
    rng = np.random.default_rng(5)
    lo, hi = world.centre_box()
    starts = 0
    while starts < 8:
        p, near = rng.uniform(lo, hi), rng.uniform(lo, hi, (3, 2))
        if float(world.clearance(p[None])[0]) < 0.0 or float(world.clearance(near).min()) < 1.0:
            continue
        starts += 1
        r = grid_route(world, p, near, 1.0, sc.model.clear.c_c)
        assert r is not None and np.allclose(r[0], p)  # every open place of this world connects
        steps = np.linalg.norm(np.diff(r, axis=0), axis=1)
        assert np.all((np.isclose(steps, 0.25)) | np.isclose(steps, 0.25 * np.sqrt(2)))
        assert float(np.min(world.clearance(r[1:]))) >= sc.model.clear.c_c and bool(np.all(world.in_bounds(r[1:])))
        assert float(np.min(np.linalg.norm(near - r[-1], axis=1))) <= 1.0
    # a robot walled in all round has no route
    ring = tuple(
        Box(f"r{k}", c, s)
        for k, (c, s) in enumerate([((5, 18, 1), (6, 1, 2)), ((5, 12, 1), (6, 1, 2)), ((2, 15, 1), (1, 6, 2)), ((8, 15, 1), (1, 6, 2))])
    )
    closed = World(world.bounds, ring, world.robot)
    assert grid_route(closed, np.array([5.0, 15.0]), np.array([[20.0, 15.0]]), 1.0, sc.model.clear.c_s) is None
