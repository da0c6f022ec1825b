import re

import pytest

from formation.scenario import ScenarioError, loads
from tests.conftest import SCENARIOS, load

MINIMAL = """
[world]
bounds = [[0, 0], [20, 10]]
[team]
n = 4
[mission]
start = [2, 5]
goal = [18, 5]
"""


@pytest.mark.parametrize("path", sorted(SCENARIOS.glob("*.toml")), ids=lambda p: p.stem)
def test_every_shipped_scenario_parses(path):
    sc = load(path.stem)
    assert sc.n >= 2 and sc.library
    sc.problem()  # builds


def test_narrow_passage_has_the_papers_parameters():
    sc = load("narrow_passage")
    s, w = sc.model.safety, sc.weights
    assert (s.r_c, s.d_s, s.d_c, s.r_s, s.o_s) == (0.25, 0.5, 1.0, 20.0, 30.0)
    assert (w.formation, w.obstacle) == (0.88, 0.33)
    assert sc.n == 6 and sc.goal == (30.0, 20.0) and sc.start_formation == "circle"
    assert sc.world.robot.size == (0.435, 0.456, 0.32)
    assert all(b.size == (3.0, 3.0, 2.0) for b in sc.world.obstacles)


def test_forest_is_the_same_for_the_same_seed():
    a, b = load("forest"), load("forest")
    assert [o.center for o in a.world.obstacles] == [o.center for o in b.world.obstacles]
    assert len(a.world.obstacles) == 22


def test_defaults_fill_a_minimal_scenario():
    sc = loads(MINIMAL, "mini.toml")
    assert sc.name == "mini" and [f.name for f in sc.library] == ["circle", "rectangle", "column"]


@pytest.mark.parametrize(
    ("patch", "where", "reason"),
    [
        (("start = [2, 5]", "start = [2]"), "mission.start", "list of 2 numbers"),
        (("start = [2, 5]", ""), "mission.start", "is required (a list of 2 numbers)"),
        (("goal = [18, 5]", "goal = [30, 5]"), "mission.goal", "would not stand inside the world bounds [[0.0, 0.0], [20.0, 10.0]]"),
        (("start = [2, 5]", "start = [0.1, 5]"), "mission.start", "its centre must be within [0.2175, 19.7825]"),
        (("[team]", "[world.random_boxes]\ncount = 3\nyaw = 'false'\n[team]"), "world.random_boxes.yaw", "must be true or false"),
        (("[mission]", "[planner]\nseed = -5\n[mission]"), "planner.seed", "integer >= 0, got -5"),
        (
            ("[mission]", "[planner]\nseed = 4294967296\n[mission]"),
            "planner.seed",
            "must be at most 4294967295",
        ),  # what a plan request carries
        (("[mission]", "[planner.rrtstar]\nseed = 11\n[mission]"), "planner.rrtstar.seed", "the seed is set as planner.seed"),
        (("[mission]", "[planner.rrtstar]\nstop_at_first = 1\n[mission]"), "planner.rrtstar.stop_at_first", "must be true or false"),
        (("[mission]", "[weights]\nlength = 0\n[mission]"), "weights.length: ", "must be > 0 (it keeps the heuristic admissible)"),
        (("[mission]", "[control]\nmode = 'qp'\n[mission]"), "control.mode: ", "must be 'barrier' or 'cbf', got 'qp'"),
        (("[team]", "[world.random_boxes]\ncount = 3\nkeep_clear = 5\n[team]"), "world.random_boxes.keep_clear", "list of [x, y, r]"),
        (("[team]", "[world.random_boxes]\ncount = 3\nregion = [[5, 20], [12, 0]]\n[team]"), "world.random_boxes.region", "max >= min"),
        (("[world]", "[scenario]\ndescription = 5\n[world]"), "scenario.description", "must be a string"),
        (("n = 4", "n = 4\nrobot_size = [1.2, 1.2, 0.3]"), "safety.d_c", "d_c > the pair safety distance 1.697 m"),
        (("n = 4", "n = 4\nrobot_size = [0.8, 0.8, 0.3]"), "safety.d_c", "raise safety.d_c"),
        (("n = 4", "n = 1"), "team.n", "integer >= 2"),
        (
            (
                "[team]",
                "[[world.obstacles]]\nid = 'rock'\ncenter = [5, 5, 1]\nsize = [1, 1, 2]\n"
                "[[world.obstacles]]\nid = 'rock'\ncenter = [9, 5, 1]\nsize = [1, 1, 2]\n[team]",
            ),
            "world.obstacles[1].id",
            "'rock' is already the id of world.obstacles[0] (ids must differ)",
        ),
        (("[team]", "[team]\nrobot_size = [0.4, -1, 0.3]"), "team.robot_size", "> 0"),
        (("[mission]", "[formations]\nallowed = ['blob']\n[mission]"), "formations.allowed", "unknown formation 'blob'"),
        (
            ("[mission]", "[formations]\ndefine = [{name = 'x', offsets = [[0, 0], [1, 0]]}]\nallowed = ['x']\n[mission]"),
            "formations.define[0].offsets",
            "must list 4",
        ),
        (("[mission]", "[safety]\nd_s = 2.0\n[mission]"), "safety.d_c: ", "needs d_c > d_s, got d_c="),
        (
            ("[mission]", "[formations]\ndefine = [{name = 'column', shape = 'line'}]\n[mission]"),
            "formations.define[0].name",
            "'column' is the name of a library shape, and this one has shape 'line': give it a name of its own",
        ),
        (
            ("[mission]", "[formations]\ndefine = [{name = 'a', shape = 'line'}, {name = 'a', shape = 'column'}]\n[mission]"),
            "formations.define[1].name",
            "'a' is defined twice",
        ),
        (
            ("[mission]", "[formations]\ndefine = [{name = 'x', shape = 'line', offsets = [[0, 0], [1, 0], [2, 0], [3, 0]]}]\n[mission]"),
            "formations.define[0]",
            "give either offsets or shape (with spacing, yaw), not both: it has offsets and shape",
        ),
        (
            ("[mission]", "[formations]\ndefine = [{name = 'x', shape = 'line', yaw = 90}]\n[mission]"),
            "formations.define[0].yaw",
            "90 is more than 2π: yaw is in radians (90° would be 1.5708)",
        ),
        (("[mission]", "[planner]\nalgorithm = 'dijkstra'\n[mission]"), "planner.algorithm", "'astar' or 'rrtstar'"),
        (("[team]", "[world.random_boxes]\ncount = -3\n[team]"), "world.random_boxes.count", "integer"),
        (("[team]", "[bogus]\n[team]"), "bogus", "unknown section"),
        (
            ("bounds = [[0, 0], [20, 10]]", "bounds = [[0, 0], [20, 10]]\nobstacles = [{id = 'a', center = [1, 1, 1], size = [1, 1, 0]}]"),
            "world.obstacles[0].size",
            "> 0",
        ),
    ],
)
def test_bad_scenarios_name_the_file_the_field_and_the_reason(patch, where, reason):
    text = MINIMAL.replace(*patch)
    with pytest.raises(ScenarioError) as e:
        loads(text, "bad.toml")
    msg = str(e.value)
    assert msg.startswith("bad.toml: ") and where in msg and reason in msg, msg
    assert msg.count("bad.toml") == 1, msg  # named once, not again by a wrapped error


def test_rrt_stars_boolean_options_are_toml_booleans():
    sc = loads(MINIMAL.replace("[mission]", "[planner.rrtstar]\nstop_at_first = true\ninformed = false\n[mission]"), "s.toml")
    assert sc.planner.rrtstar.stop_at_first is True and sc.planner.rrtstar.informed is False


def test_the_scenarios_seed_is_rrt_stars():
    sc = loads(MINIMAL.replace("[mission]", "[planner]\nseed = 7\n[mission]"), "s.toml")
    assert sc.planner.seed == 7 and sc.planner.rrtstar.seed == 7


def test_invalid_toml_is_reported_with_the_file_name():
    with pytest.raises(ScenarioError, match=r"^broken.toml: not valid TOML"):
        loads("[world\nbounds = 3", "broken.toml")


@pytest.mark.parametrize(
    ("old", "new", "field", "message"),
    [
        ("n = 6", "n = 100000", "team.n", "must be at most 1000, got 100000"),
        ("resolution = 1.0", "resolution = 0.0001", "planner.resolution", "the limit is 4,000,000 cells"),
        ("eta = 2.0", "eta = 2.0\nguide_resolution = 0.001", "planner.rrtstar.guide_resolution", "cell guide grid"),
    ],
)
def test_a_team_or_a_grid_too_large_to_plan_is_refused_with_the_limit_not_an_out_of_memory_error(old, new, field, message):
    text = (SCENARIOS / "narrow_passage.toml").read_text()
    assert old in text
    with pytest.raises(ScenarioError, match=re.escape(message)) as e:
        loads(text.replace(old, new, 1), "np.toml")
    assert e.value.where == field


def test_a_scenario_name_too_long_for_the_obstacle_set_is_refused():
    with pytest.raises(ScenarioError, match=r"scenario.name: 129 characters, more than 128"):
        loads(MINIMAL.replace("[world]", "[scenario]\nname = '" + "x" * 129 + "'\n[world]"), "s.toml")
    with pytest.raises(ScenarioError, match=r"scenario.name \(the file's name, as none is given\): 130 characters"):
        loads(MINIMAL, "y" * 130 + ".toml")


def test_a_scenarios_digest_follows_its_content_not_its_layout():
    text = (SCENARIOS / "open_field.toml").read_text()
    sc = loads(text)
    assert re.fullmatch(r"[0-9a-f]{16}", sc.digest)
    relaid = "# a comment added in one copy\n" + text.replace("time_limit_s = 20.0", "time_limit_s = 20").replace(" = ", "   =   ")
    assert "time_limit_s   =   20\n" in relaid and loads(relaid).digest == sc.digest
    edited = text.replace("time_limit_s = 20.0", "time_limit_s = 20.5")
    assert edited != text and loads(edited).digest != sc.digest
