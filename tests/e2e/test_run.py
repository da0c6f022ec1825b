"""`formation run` end to end: every role its own OS process on localhost, observed from outside."""

from __future__ import annotations

import re

import pytest

from formation.control import min_pair_distance
from formation.geometry import Box, World
from formation.mission import plan_conflict
from formation.planning.summary import switches
from protocol.convert import reference_arrays
from protocol.messages import Obstacle
from tests.conftest import load
from tests.e2e.harness import ROOT, Observer, RunProcess


def _switches(ref):
    return [(a.formation, b.formation, b.start) for a, b in switches(ref.waypoints)]


@pytest.mark.timeout(300)
def test_narrow_passage_end_to_end(tmp_path):
    sc = load("narrow_passage")
    run = RunProcess("narrow_passage", tmp_path, "--speed", "6", "--lockstep", "-q", timeout=220)
    obs = Observer(run.endpoint, run.fleet)
    try:
        code = run.wait(260)
        out = run.output()
        assert code == 0, out[-3000:]
        assert "goal reached with no collision" in out
        # the launcher saw the switch in the references it received, and so did we when we were in time
        assert re.search(r"circle x1\.00 -> rectangle x1\.00 at \((1[5-9]|20)\.\d, ", out), out
        if obs.seen.references:
            sw = _switches(obs.seen.references[-1])
            assert sw and all(15.0 <= p[0] <= 20.0 for _, _, p in sw)
            assert all(len(w.followers) == sc.n - 1 for w in obs.seen.references[-1].waypoints)  # the plan's prediction travels along
        kinds = [e.kind for e in obs.seen.events]
        assert "goal_reached" in kinds and not obs.seen.collisions()
        # ground truth from world state: every pair kept the safety distance
        assert len(obs.seen.states) > 100
        worst = min(min_pair_distance(x) for _, x in obs.seen.states)
        assert worst >= sc.model.pair_min
    finally:
        obs.close()
        run.stop()
    # the recording reads back with rerun's own reader and has the entities a user looks for
    import rerun

    paths = {str(p) for p in rerun.chunk.RrdReader(run.rrd).store().schema().entity_paths()}
    for want in (
        "/world/robots",
        "/world/obstacles",
        "/world/trails",
        "/metrics/formation/g_f",
        "/metrics/formation/worst_slot_error_m",
        "/metrics/leader/waypoint",
        "/metrics/safety/min_pair_distance_m",
        "/world/slots",
        "/world/slot_errors",
        "/world/predicted",
        "/plans/current_predicted",
        "/log",
        "/log/planner",  # the planner's searches, merged in at the end
    ):
        assert want in paths, sorted(paths)
    assert any(p.startswith("/plans/") for p in paths)
    assert any(p.startswith("/planner/search_tree/") for p in paths)
    assert not list(run.rrd.parent.glob("*/planner-*.rrd"))  # merged, not left beside it


@pytest.mark.timeout(300)
def test_an_obstacle_on_the_path_mid_run_is_replanned_around_by_every_follower(tmp_path):
    sc = load("narrow_passage")
    run = RunProcess("narrow_passage", tmp_path, "--speed", "3", "--lockstep", "-q", timeout=240)
    obs = Observer(run.endpoint, run.fleet)
    try:
        first = obs.wait_for(lambda s: s.references[0] if s.references else None, 90, "the first plan")
        obs.wait_for(lambda s: s.states and s.states[-1][1][0, 0] > 6.0, 60, "the leader under way")
        box = Obstacle("dropped", (12.0, 20.0, 1.0), (1.0, 1.0, 2.0))
        obs.bus.put(obs.bus.keys.obstacle(box.id), box)
        new = obs.wait_for(lambda s: next((r for r in s.references if r.obstacle_revision >= 1), None), 60, "a new plan after the obstacle")
        assert new.plan_id != first.plan_id
        got = obs.wait_for(
            lambda s: all(s.cmd_plan.get(k, ("",))[0] == new.plan_id for k in range(1, sc.n)) and s.cmd_plan,
            30,
            "every follower on the new plan",
        )
        assert got
        # the new plan keeps every slot at least the planner's hard clearance c_s from the obstacle
        lead, offs = reference_arrays(new)
        w = World(sc.world.bounds, (Box(box.id, box.center, box.size),), sc.world.robot)  # type: ignore[arg-type]
        c = sc.model.clear
        assert plan_conflict(lead, offs, 1, lead[0] + offs[0], w, sc.model, margin=c.c_s - c.c_c) is None
        code = run.wait(240)
        assert code == 0, run.output()[-3000:]
        kinds = [e.kind for e in obs.seen.events]
        assert "obstacle_added" in kinds and not obs.seen.collisions()
        # and nobody touched it (world state after the drop, robots' boxes vs the new box)
        t_drop = next(e.t for e in obs.seen.events if e.kind == "obstacle_added")
        after = [x for t, x in obs.seen.states if t >= t_drop]
        assert after and min(float(w.clearance(x).min()) for x in after) > 0.0
    finally:
        obs.close()
        run.stop()


@pytest.mark.timeout(200)
def test_two_runs_side_by_side_do_not_interfere(tmp_path):
    a = RunProcess("open_field", tmp_path, "--speed", "4", "--lockstep", "-q", timeout=150)
    b = RunProcess("open_field", tmp_path, "--speed", "4", "--lockstep", "-q", timeout=150)
    assert a.endpoint != b.endpoint and a.fleet != b.fleet
    oa = Observer(a.endpoint, a.fleet)
    try:
        leak: list[str] = []
        oa.bus.session.declare_subscriber("formation/**", lambda s: None if a.fleet in str(s.key_expr) else leak.append(str(s.key_expr)))
        assert a.wait(180) == 0, a.output()[-2000:]
        assert b.wait(180) == 0, b.output()[-2000:]
        assert "goal reached with no collision" in a.output() and "goal reached with no collision" in b.output()
        assert leak == []
        assert oa.seen.states and all(len(x) == 3 for _, x in oa.seen.states)
    finally:
        oa.close()
        a.stop()
        b.stop()


def _processes_with(text: str) -> list[int]:
    from pathlib import Path

    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                if text in (d / "cmdline").read_bytes().decode(errors="replace"):
                    out.append(int(d.name))
            except OSError:
                continue
    return out


@pytest.mark.timeout(150)
def test_ctrl_c_tears_every_child_down_and_the_recording_is_flushed(tmp_path):
    import signal

    run = RunProcess("open_field", tmp_path, "--speed", "0.5", "-q", timeout=120)
    obs = Observer(run.endpoint, run.fleet)
    try:
        obs.wait_for(lambda s: any(st.state == "executing" for st in s.statuses), 90, "the leader executing")
        obs.wait_recording()
        assert len(_processes_with(run.fleet)) >= 7  # launcher + router, world, planner, recorder, leader, 2 followers
        run.proc.send_signal(signal.SIGINT)
        code = run.wait(60)
        assert code == 130 and "interrupted" in run.output()
        assert _processes_with(run.fleet) == []
    finally:
        obs.close()
        run.stop()
    import rerun

    paths = {str(p) for p in rerun.chunk.RrdReader(run.rrd).store().schema().entity_paths()}
    assert "/world/robots" in paths and "/metrics/safety/min_pair_distance_m" in paths


@pytest.mark.timeout(120)
def test_a_mission_without_a_path_fails_with_the_planners_reason(tmp_path):
    run = RunProcess("no_path", tmp_path, "--speed", "2", "-q", timeout=90)
    try:
        assert run.wait(110) == 1
        out = run.output()
        assert "the leader gave up: no_path" in out and "separate the start from the goal" in out
        # the planner kept the failed requests, and the summary says how to replay one offline
        kept = sorted(tmp_path.glob("*/failed-requests/*.msgpack"))
        assert kept and f"formation plan --request {kept[0]}" in out, out[-1500:]
    finally:
        run.stop()


def test_a_bad_scenario_is_refused_before_anything_starts(tmp_path):
    import subprocess
    import sys

    bad = tmp_path / "bad.toml"
    bad.write_text('[world]\nbounds = [[0, 0], [10, 10]]\n[team]\nn = "six"\n')
    p = subprocess.run(
        [sys.executable, "-m", "launcher.cli", "run", str(bad), "--out", str(tmp_path)], capture_output=True, text=True, timeout=60
    )
    assert p.returncode == 2 and "team.n" in p.stderr and str(bad) in p.stderr
    assert not any(tmp_path.glob("*/logs"))  # no process was started


@pytest.mark.timeout(90)
def test_a_port_another_program_listens_on_is_refused_by_the_run_and_by_a_router(tmp_path):
    """`formation run --endpoint` on a taken port stops before anything starts (before, its router
    failed while the other processes joined whatever listened there); a router started by hand on
    it exits 1 with the reason."""
    import os
    import socket
    import subprocess
    import sys

    with socket.socket() as taken:  # another program holds the endpoint's port
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        # the last --endpoint wins over the harness's own free port
        run = RunProcess("open_field", tmp_path, "-q", "--endpoint", f"tcp/127.0.0.1:{port}", timeout=60)
        try:
            assert run.wait(30) == 2
            out = run.output()
            assert f"port {port} is in use" in out and "pick another port" in out, out[-1500:]
        finally:
            run.stop()
        cmd = [sys.executable, "-m", "launcher.cli", "router", "--listen", f"tcp/127.0.0.1:{port}"]
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=30, cwd=ROOT, env=dict(os.environ, PYTHONPATH=str(ROOT)))
        assert r.returncode == 1, r.stderr
        assert "cannot listen on" in r.stderr and "is another router or program on that port?" in r.stderr, r.stderr
