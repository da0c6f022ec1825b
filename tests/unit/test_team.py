"""Team membership in the core: formations rebuilt for a smaller team, lost robots as obstacles,
the formation a team stands in, and the agents' view of a team with robots outside it."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from agents.common import View
from formation.geometry import FclWorld
from formation.scenario import loads
from formation.shapes import make, validate
from formation.team import STRAY_PREFIX, closest_formation, robot_boxes, team_of, within_reach
from protocol.convert import check_reference
from protocol.messages import AgentState, ObstacleSet, Reference, RefWaypoint, WorldState
from tests.conftest import load

EXPLICIT = """
[world]
bounds = [[0, 0], [20, 10]]
[team]
n = 4
[formations]
define = [{name = "kite", offsets = [[0, 0], [-1.2, 0.8], [-1.2, -0.8], [-2.4, 0]]}]
allowed = ["kite", "column"]
[mission]
start = [2, 5]
goal = [18, 5]
"""


@pytest.mark.parametrize("m", [2, 3, 4, 5])
def test_for_team_rebuilds_every_formation_for_m_agents_and_keeps_them_valid(m: int) -> None:
    sc = load("narrow_passage")
    small = sc.for_team(m)
    assert small.n == m and {f.n for f in small.library} == {m}
    assert [f.name for f in small.library] == [f.name for f in sc.library]
    for f in small.library:
        validate(f, sc.model.safety, sc.world.robot)
    assert small.start_formation == sc.start_formation
    assert small.problem().n == m  # a plannable problem
    assert sc.for_team(sc.n) is sc


def test_for_team_keeps_the_first_rows_of_explicit_offsets_and_one_agent_is_alone() -> None:
    sc = loads(EXPLICIT, "kite.toml")
    three = sc.for_team(3)
    kite = next(f for f in three.library if f.name == "kite")
    assert np.allclose(kite.offsets, [[0, 0], [-1.2, 0.8], [-1.2, -0.8]])
    alone = sc.for_team(1)
    assert alone.n == 1 and len(alone.library) == 1
    with pytest.raises(ValueError, match="team of 5 agents"):
        sc.for_team(5)
    with pytest.raises(ValueError, match="team of 0 agents"):
        sc.for_team(0)


def test_for_team_says_why_when_no_formation_fits() -> None:
    sc = loads(EXPLICIT, "kite.toml")
    # the kite's first two slots are 1.44 m apart: too far apart for a short sensing radius r_s, so invalid
    tight = dataclasses.replace(sc, model=dataclasses.replace(sc.model, safety=dataclasses.replace(sc.model.safety, r_s=2.5)))
    tight = dataclasses.replace(tight, recipes=tuple(r for r in sc.recipes if r.name == "kite"))
    with pytest.raises(ValueError, match=r"no formation of scenario 'kite' is valid for 2 agents: .*kite"):
        tight.for_team(2)


def test_team_of_is_the_leader_and_the_live_followers_in_order() -> None:
    assert team_of(6, {5, 2, 9, 0, -1, 3}) == (0, 2, 3, 5)
    assert team_of(3, set()) == (0,)


def test_within_reach_leaves_out_followers_too_far_from_a_team_mate_and_says_from_whom() -> None:
    x = np.array([[10.0, 0.0], [9.0, 0.0], [0.0, 0.0], [-9.0, 0.0], [21.0, 0.0]])
    # within 19.5 m: 2 is 10 m from the leader, 3 is 19 m from it; 4 is 30 m from 3 and 21 m from 2
    assert within_reach((0, 1, 2, 3, 4), x, 19.5) == ((0, 1, 2, 3), [(4, 3, 30.0)])
    assert within_reach((0, 2, 4), x, 19.5) == ((0, 2), [(4, 2, 21.0)])
    assert within_reach((0, 1, 4), x, 19.5) == ((0, 1, 4), [])  # without 2, 4 is 12 m from 1
    assert within_reach((0,), x, 1.0) == ((0,), [])


def test_robot_boxes_stand_where_the_robots_are_and_collide_like_robots() -> None:
    sc = load("open_field")
    x = np.array([[1.0, 1.0], [4.0, 2.0], [7.0, 3.0]])
    boxes = robot_boxes([1, 2], x, sc.world.robot)
    assert [b.id for b in boxes] == [f"{STRAY_PREFIX}1", f"{STRAY_PREFIX}2"]
    assert boxes[0].center[:2] == (4.0, 2.0) and boxes[0].size == sc.world.robot.size
    from formation.geometry import World

    fcl = FclWorld(World(sc.world.bounds, boxes, sc.world.robot))
    assert fcl.collides(np.array([4.1, 2.1])) and not fcl.collides(np.array([1.0, 1.0]))


@settings(max_examples=40, deadline=None)
@given(st.sampled_from(["circle", "rectangle", "column", "wedge"]), st.floats(0.7, 1.0), st.floats(-0.05, 0.05), st.integers(0, 2**31))
def test_closest_formation_finds_the_formation_the_team_stands_in(shape: str, scale: float, noise: float, seed: int) -> None:
    sc = load("narrow_passage")
    m = sc.model
    lib = tuple(make(s, sc.n, 1.0) for s in ("circle", "rectangle", "column", "wedge"))
    truth = next(f for f in lib if f.name == shape)
    rng = np.random.default_rng(seed)
    perm = np.concatenate([[0], 1 + rng.permutation(sc.n - 1)])  # robots in any slot order
    x = np.array([10.0, 5.0]) + truth.offsets[perm] + rng.uniform(-abs(noise), abs(noise) + 1e-9, (sc.n, 2))
    got = closest_formation(lib, x, m.safety, sc.world.robot, min_scale=1.0)
    assert got.name == shape


def test_closest_formation_picks_a_squeezed_copy_when_the_team_stands_squeezed() -> None:
    sc = load("narrow_passage")
    rect = make("rectangle", sc.n, 1.0)
    x = np.array([3.0, 3.0]) + 0.8 * rect.offsets
    got = closest_formation((rect,), x, sc.model.safety, sc.world.robot, min_scale=0.7, count=4)
    assert got.name == "rectangle" and got.scale < 1.0


def _state(x: np.ndarray, tick: int, epoch: int = 1) -> WorldState:
    return WorldState(tick * 0.02, tick, tuple(AgentState(i, (float(p[0]), float(p[1])), (0.0, 0.0)) for i, p in enumerate(x)), 0.1, epoch)


def test_view_keeps_robots_outside_the_team_as_obstacles_and_follows_them_when_they_move() -> None:
    sc = load("open_field")
    v = View(sc)
    v.on_obstacle_set(ObstacleSet(0, (), ((0.0, 0.0), (40.0, 40.0))))
    x = np.array([[5.0, 5.0], [4.0, 6.0], [4.0, 4.0]])
    assert v.on_state(_state(x, 1))
    assert v.x is not None and v.x.shape == (3, 2) and not v.model.world.obstacles
    v.set_team((0, 2))
    assert v.x.shape == (2, 2) and np.allclose(v.x[1], [4.0, 4.0])
    assert [b.id for b in v.model.world.obstacles] == [f"{STRAY_PREFIX}1"]
    x2 = x.copy()
    x2[1] = [9.0, 9.0]
    assert v.on_state(_state(x2, 2))
    assert v.model.world.obstacles[0].center[:2] == (9.0, 9.0)
    assert list(v.obstacles) == []  # the obstacle set stays the world's


def test_view_takes_a_restarted_worlds_ticks_and_revisions_afresh() -> None:
    sc = load("open_field")
    v = View(sc)
    x = np.zeros((3, 2)) + np.arange(3)[:, None]
    assert v.on_state(_state(x, 100, epoch=1))
    assert not v.on_state(_state(x, 50, epoch=1))  # older tick, same world run
    assert v.on_state(_state(x, 50, epoch=2))  # the world restarted
    assert v.on_obstacle_set(ObstacleSet(7, (), ((0.0, 0.0), (1.0, 1.0)), epoch=1))
    assert not v.on_obstacle_set(ObstacleSet(3, (), ((0.0, 0.0), (1.0, 1.0)), epoch=1))
    assert v.on_obstacle_set(ObstacleSet(0, (), ((0.0, 0.0), (1.0, 1.0)), epoch=2))


def test_a_reference_for_part_of_the_team_is_usable_but_not_one_for_strangers() -> None:
    wp = RefWaypoint((0.0, 0.0), "f", ((0.0, 0.0), (1.0, 0.0)))
    assert check_reference(Reference("p", 0, (0, 4), (wp,)), 6) is None
    assert "ids 0..5" in (check_reference(Reference("p", 0, (0, 6), (wp,)), 6) or "")


class _Bus:
    """What `supervise` uses of a Bus: the stop event, the fleet's keys and the endpoints."""

    def __init__(self) -> None:
        import threading
        import types

        from protocol.keys import Keys

        self.stop = threading.Event()
        self.keys = Keys("sup-test")
        self.opts = types.SimpleNamespace(connect=("tcp/127.0.0.1:1",))


def test_an_agent_whose_scenario_has_another_number_of_robots_than_the_world_says_so_and_exits_2(caplog, monkeypatch) -> None:
    import logging

    import agents.common
    from agents.common import supervise

    v = View(load("open_field"))  # 3 robots
    assert not v.on_state(_state(np.zeros((6, 2)) + np.arange(6)[:, None], 1))  # the world has 6
    monkeypatch.setattr(agents.common, "MISMATCH_S", 0.0)
    log = logging.getLogger("formation.test-supervise")
    with caplog.at_level(logging.INFO, logger=log.name):
        assert supervise(_Bus(), v, log, lambda: "") == 2  # type: ignore[arg-type]
    assert "the world simulates 6 robots, but this process's scenario 'open_field' has 3" in caplog.text


def test_an_agent_says_when_no_world_state_comes_and_what_it_does_once_that_has_held(caplog, monkeypatch) -> None:
    import logging

    import agents.common
    from agents.common import supervise

    monkeypatch.setattr(agents.common, "NO_WORLD_S", 0.0)
    bus, looks = _Bus(), []

    def doing() -> str:
        looks.append(1)
        if len(looks) == 3:
            bus.stop.set()
        return "holding: no leader" if len(looks) >= 2 else "holding: leader idle"

    log = logging.getLogger("formation.test-supervise")
    with caplog.at_level(logging.INFO, logger=log.name):
        assert supervise(bus, View(load("open_field")), log, doing) == 0  # type: ignore[arg-type]
    lines = [r.getMessage() for r in caplog.records]
    assert lines[0].startswith("no world state for") and "(yet) on fleet 'sup-test' on tcp/127.0.0.1:1" in lines[0]
    assert sum("no world state" in m for m in lines) == 1  # not again within REMIND_S
    assert "holding: leader idle" not in lines  # held for one look only
    assert "holding: no leader" in lines


def test_an_agent_whose_scenario_has_other_bounds_than_the_worlds_obstacle_set_is_told_it_is_another_scenario() -> None:
    sc = load("open_field")
    v = View(sc)
    assert v.on_obstacle_set(ObstacleSet(0, (), sc.world.bounds)) and v.mismatch() is None
    v.on_obstacle_set(ObstacleSet(1, (), ((0.0, 9.5), (36.0, 29.5))))  # narrow_passage's world
    why = v.mismatch()
    assert why is not None and "the world's bounds are [[0.0, 9.5], [36.0, 29.5]], but" in why
    assert "scenario 'open_field' has [[0.0, 0.0], [16.0, 10.0]]" in why
    assert v.mismatch(held_s=60.0) is None  # not for long yet
    v.on_obstacle_set(ObstacleSet(1, (), sc.world.bounds))  # the world's own set, even of an older revision, says otherwise
    assert v.mismatch() is None


def test_an_agent_whose_scenario_file_differs_from_the_worlds_in_content_is_told_so() -> None:
    sc = load("open_field")
    v = View(sc)
    b = sc.world.bounds
    assert v.on_obstacle_set(ObstacleSet(0, (), b, 1, "open_field", sc.digest)) and v.mismatch() is None
    v.on_obstacle_set(ObstacleSet(1, (), b, 1, "open_field", "0123456789abcdef"))  # same bounds and robots, another d_s say
    why = v.mismatch()
    assert why is not None and "the world runs scenario 'open_field' from a file whose content differs" in why
    assert f"(digest 0123456789abcdef against {sc.digest}): start every process of a fleet with the same scenario file" in why
    v.on_obstacle_set(ObstacleSet(2, (), b, 1))  # a world that does not say (older, or a scenario built in code)
    assert v.mismatch() is None


def test_a_world_state_of_another_robot_count_among_the_worlds_own_ends_nothing() -> None:
    v = View(load("open_field"))  # 3 robots
    x = np.zeros((3, 2)) + np.arange(3)[:, None]
    assert v.on_state(_state(x, 1))
    assert not v.on_state(_state(np.zeros((6, 2)), 2))  # a lie, or another world on the fleet
    assert v.mismatch() is not None
    assert v.on_state(_state(x, 3)) and v.mismatch() is None
