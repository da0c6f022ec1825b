"""`formation obstacle` against a running world over real Zenoh: what it says and its exit code."""

from __future__ import annotations

import pytest

from launcher.cli import main
from tests.integration.conftest import known_to_router
from tests.integration.test_world import Running

pytestmark = pytest.mark.timeout(60)


def _cli(router: str, fleet: str, *words: str) -> list[str]:
    return ["obstacle", *words, "-e", router, "--fleet", fleet, "--wait", "5"]


def test_removing_an_obstacle_the_world_does_not_have_is_an_error_that_names_what_it_has(router, fleet, capsys):
    with Running(router, fleet) as w:
        known_to_router(router, fleet, w.bus.keys.obstacle_set)  # the world's, declared a moment ago
        assert main(_cli(router, fleet, "remove", "nosuch")) == 1
        err = capsys.readouterr().err
        assert "the world has no obstacle 'nosuch' (it has: box-a, box-b)" in err
        assert main(_cli(router, fleet, "remove", "box-a")) == 0
        assert "obstacle 'box-a' removed: the world is at revision 1 with 1 obstacles" in capsys.readouterr().out


def test_an_obstacle_put_again_is_moved_or_unchanged_and_one_put_on_robots_is_warned_of(router, fleet, capsys):
    with Running(router, fleet) as w:
        known_to_router(router, fleet, w.bus.keys.obstacle_set)
        assert main(_cli(router, fleet, "add", "rock", "--center", "12", "8")) == 0
        assert "obstacle 'rock' added" in capsys.readouterr().out
        assert main(_cli(router, fleet, "add", "rock", "--center", "13", "8")) == 0
        out = capsys.readouterr()
        assert "obstacle 'rock' moved" in out.out and "outside the world's bounds" not in out.err
        assert main(_cli(router, fleet, "add", "rock", "--center", "13", "8")) == 0
        assert "obstacle 'rock' is already there as given: nothing changed" in capsys.readouterr().out
        assert main(_cli(router, fleet, "add", "rock", "--center", "400", "30")) == 0
        assert "warning: the obstacle lies outside the world's bounds" in capsys.readouterr().err
        lead = w.sim.x[0]
        assert main(_cli(router, fleet, "add", "onteam", "--center", str(lead[0]), str(lead[1]), "--size", "0.5", "0.5")) == 0
        out = capsys.readouterr()
        assert "obstacle 'onteam' added" in out.out and "warning: the obstacle overlaps robots [0]" in out.err


def test_a_bad_obstacle_id_is_refused_before_anything_is_sent(capsys):
    assert main(["obstacle", "add", "bad id", "--center", "1", "2", "-e", "tcp/127.0.0.1:1"]) == 2
    assert "obstacle id 'bad id' is not usable in a key" in capsys.readouterr().err


def test_no_world_answering_is_said_without_waiting_for_the_whole_wait(router, fleet, capsys):
    assert main(_cli(router, fleet, "list")) == 1
    err = capsys.readouterr().err
    assert f"no world answered on fleet {fleet!r}; is a world running (on that fleet)?" in err and "within" not in err


def test_a_change_is_confirmed_by_a_newer_set_or_by_a_world_started_afresh_meanwhile():
    from launcher.obstacle_cmd import confirms
    from protocol.messages import Obstacle, ObstacleSet

    rock = Obstacle("rock", (1.0, 1.0, 1.0), (1.0, 1.0, 2.0))
    b = ((0.0, 0.0), (10.0, 10.0))

    def at(revision: int, obstacles: tuple, epoch: int = 1) -> ObstacleSet:
        return ObstacleSet(revision, obstacles, b, epoch)

    before = at(5, ())
    assert not confirms(before, at(5, (rock,)), "rock", "add")  # not newer
    assert confirms(before, at(6, (rock,)), "rock", "add")
    assert confirms(before, at(1, (rock,), epoch=2), "rock", "add")  # the world restarted, counting from 0
    assert not confirms(before, at(7, (rock,)), "rock", "remove")
    assert confirms(at(5, (rock,)), at(6, ()), "rock", "remove")


def test_what_putting_an_obstacle_did_is_said_from_the_one_it_replaced():
    from launcher.obstacle_cmd import change
    from protocol.messages import Obstacle

    rock = Obstacle("rock", (1.0, 1.0, 1.0), (1.0, 1.0, 2.0))
    assert change(None, rock) == "added"
    assert change(rock, rock) == "unchanged"
    assert change(rock, Obstacle("rock", (2.0, 1.0, 1.0), (1.0, 1.0, 2.0))) == "moved"
    assert change(rock, Obstacle("rock", (1.0, 1.0, 1.0), (1.0, 1.0, 2.0), 0.5)) == "changed"
    assert change(rock, Obstacle("rock", (2.0, 1.0, 1.0), (3.0, 1.0, 2.0))) == "moved and changed"


def test_a_command_on_a_fleet_nobody_runs_names_the_fleets_that_do(router, fleet, capsys):
    # the walkthrough's wrong --fleet: "nobody answered", and no hint that fleet 'xyz' was running
    with Running(router, "other" + fleet) as w:
        known_to_router(router, "other" + fleet, w.bus.keys.alive("world", 0), token=True)  # its world, a moment ago
        assert main(_cli(router, fleet, "list")) == 1
        assert f"(fleets running here: 'other{fleet}'; pass --fleet NAME)" in capsys.readouterr().err
        assert main(["health", "-e", router, "--fleet", fleet, "--wait", "2"]) == 1
        err = capsys.readouterr().err
        assert f"no process of fleet {fleet!r} answered" in err and f"(fleets running here: 'other{fleet}'" in err
