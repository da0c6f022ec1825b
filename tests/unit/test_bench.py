"""The benchmark's own instruments (bench/): they measure what they say and leave the planner as it was."""

from __future__ import annotations

import time
from collections import defaultdict

import numpy as np

import formation.planning.astar as astar_module
from bench.breakdown import PARTS, REST, parts_of, timed_parts
from formation.planning import Deadline, astar
from tests.conftest import load


def test_the_breakdown_times_the_parts_of_a_plan_and_restores_the_planner():
    sc = load("open_field")
    before = {(id(obj), attr): getattr(obj, attr) for pairs in PARTS.values() for obj, attr in pairs}
    acc: dict[str, float] = defaultdict(float)
    with timed_parts(acc):
        t = time.perf_counter()
        res = astar.plan(sc.problem(), sc.planner.astar, Deadline(60, time.monotonic))
        whole = time.perf_counter() - t
    assert res.status == "ok"
    assert all(0.0 < acc[name] < whole for name in PARTS)
    assert sum(acc.values()) < whole
    assert {(id(obj), attr): getattr(obj, attr) for pairs in PARTS.values() for obj, attr in pairs} == before
    assert astar_module.predict is before[(id(astar_module), "predict")]
    parts = parts_of(sc.problem(), sc.planner.astar)
    assert parts[REST] > 0 and abs(sum(v for k, v in parts.items() if k != "whole") - parts["whole"]) < 1e-9


def test_the_breakdown_prints_each_part_for_both_searches_and_their_ratio(capsys):
    from bench.breakdown import main

    assert main(["--scenario", "open_field", "--repeats", "2"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[1].startswith("open_field: seconds, median of 2 plans")
    rows = {ln[3:33].strip(): ln[33:].split() for ln in lines[3:]}
    assert list(rows) == ["whole", *PARTS, REST]
    for f, g, ratio in rows.values():
        assert float(f) > 0 and float(g) > 0 and ratio.endswith("x")
    assert float(rows["whole"][0]) >= float(rows["edge predictions (compiled)"][0])


def test_the_close_in_figure_shows_the_routed_follower_reaching_the_team_and_the_straight_one_held(tmp_path):
    from bench.figures import close_in
    from formation.team import REJOIN_DISTANCE_M

    path, routed, held, x, team = close_in(tmp_path)
    assert path.stat().st_size > 10_000 and path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert float(np.min(np.linalg.norm(x[list(team)] - routed[-1], axis=1))) <= REJOIN_DISTANCE_M
    assert float(np.max(held[:, 0])) < 9.5  # held at the pocket's back wall (x 9.5..10.5)


def test_the_scaling_chart_is_drawn_from_the_measured_rows(tmp_path):
    from bench.run import ScalingRow, scaling_chart

    rows = [ScalingRow(6, 0.044, 0.030, 0.9, 0.35, 0.10, 2.0), ScalingRow(50, 0.09, 0.038, 2.6, 1.10, 0.10, 11.4)]
    for name, given in (("with-baseline", rows), ("without", [ScalingRow(*r[:4]) for r in rows])):
        path = tmp_path / "charts" / f"{name}.png"
        scaling_chart(given, path, "test host")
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
