"""The benchmark's own instruments (bench/): they measure what they say and leave the planner as it was."""

from __future__ import annotations

import time
from collections import defaultdict

import numpy as np

import formation.planning.prediction as prediction
from bench.breakdown import PARTS, REBATCH, timed_parts
from formation.planning import Deadline, astar
from tests.conftest import load


def test_the_breakdown_times_the_controller_steps_inside_a_plan_and_restores_the_planner():
    sc = load("open_field")
    before = {name: getattr(obj, attr) for name, (obj, attr) in PARTS.items()}
    acc: dict[str, float] = defaultdict(float)
    with timed_parts(acc):
        t = time.perf_counter()
        res = astar.plan(sc.problem(), sc.planner.astar, Deadline(60, time.monotonic))
        whole = time.perf_counter() - t
    assert res.status == "ok"
    steps = acc["controller steps (search and final pass)"]
    assert 0.0 < steps < whole and 0.0 < acc["final pass (with its own steps)"] < whole
    assert {name: getattr(obj, attr) for name, (obj, attr) in PARTS.items()} == before
    assert prediction._Run._step is before["controller steps (search and final pass)"]


def test_the_breakdown_prints_each_plans_parts_and_their_medians_for_a_scenario(capsys):
    from bench.breakdown import main

    assert main(["--scenario", "open_field", "--repeats", "2"]) == 0
    lines = capsys.readouterr().out.splitlines()
    med = next(ln for ln in lines if ln.startswith("median: "))
    rows = [ln for ln in lines[: lines.index(med)] if ln.startswith("   ")]
    assert len(rows) == 2 and lines[1].startswith("open_field: whole plan")
    whole, steps, *_rest, ratio = med.removeprefix("median: ").split(" | ")
    assert 0.0 < float(steps) < float(whole) and ratio.endswith("x")
    floor = lines[lines.index(med) + 1 :]
    assert floor[0].startswith("steps of one plan: ") and floor[1].startswith("   as they ran: ")
    assert [ln.split(":")[0] for ln in floor[2:]] == [f"   re-batched by {k}" for k in REBATCH]


def test_the_floor_re_steps_the_plans_own_step_inputs_and_batching_them_changes_no_state_beyond_rounding():
    from bench.breakdown import kept_steps, rebatched

    sc = load("narrow_passage")
    inputs: list = []
    saved = prediction.step_checked
    with kept_steps(inputs):
        assert astar.plan(sc.problem(), sc.planner.astar, Deadline(60, time.monotonic)).status == "ok"
    assert prediction.step_checked is saved and len(inputs) > 100
    one: list = []
    rebatched(inputs, 0, one)
    joined: list = []
    rebatched(inputs, 16, joined)
    a, b = np.concatenate(one), np.concatenate(joined)
    assert a.shape == b.shape and a.shape[0] == sum(i[0].shape[0] for i in inputs)
    assert np.allclose(a, b, rtol=0.0, atol=1e-12)  # equal to rounding (sums in another order)


def test_the_close_in_figure_shows_the_routed_follower_reaching_the_team_and_the_straight_one_held(tmp_path):
    from bench.figures import close_in
    from formation.team import REJOIN_DISTANCE_M

    path, routed, held, x, team = close_in(tmp_path)
    assert path.stat().st_size > 10_000 and path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert float(np.min(np.linalg.norm(x[list(team)] - routed[-1], axis=1))) <= REJOIN_DISTANCE_M
    assert float(np.max(held[:, 0])) < 9.5  # held at the pocket's back wall (x 9.5..10.5)


def test_the_scaling_chart_is_drawn_from_the_measured_rows(tmp_path):
    from bench.run import scaling_chart

    path = tmp_path / "charts" / "scaling.png"
    scaling_chart([(6, 0.35, 0.10), (20, 0.49, 0.10), (50, 1.10, 0.10)], path, "test host")
    assert path.stat().st_size > 10_000 and path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_the_benchmark_refuses_a_chart_it_could_not_write_before_measuring_anything(tmp_path, capsys):
    import pytest

    from bench.run import main

    blocker = tmp_path / "file"
    blocker.write_text("")
    for argv, why in (
        (["--png", str(tmp_path)], "is a folder"),
        (["--png", str(blocker / "x.png")], "is a file"),
        (["--repeats", "0"], "at least 1"),
    ):
        with pytest.raises(SystemExit) as e:
            main(argv)
        assert e.value.code == 2
        err = capsys.readouterr()
        assert why in err.err and "planner benchmarks" not in err.out, (argv, err)
