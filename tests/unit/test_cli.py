"""`formation plan` end to end (in-process): summary, files, exit codes, and the recording read back."""

import dataclasses
import io

import numpy as np
import pytest
import rerun.chunk

from launcher import plan_cmd
from launcher.cli import build_parser
from tests.conftest import SCENARIOS, load


def plan(*args):
    out, err = io.StringIO(), io.StringIO()
    code = plan_cmd.main(build_parser().parse_args(["plan", *args]), out, err)
    return code, out.getvalue(), err.getvalue()


def test_a_seed_given_to_a_star_is_said_to_have_no_effect():
    code, _, err = plan(str(SCENARIOS / "open_field.toml"), "--seed", "5", "--no-files")
    assert code == 0 and "--seed has no effect on A* (it is deterministic)" in err
    code, _, err = plan(str(SCENARIOS / "open_field.toml"), "--seed", "5", "--no-files", "--algorithm", "rrtstar", "--time-limit", "1")
    assert code == 0 and "--seed" not in err


def test_plan_prints_a_summary_and_writes_the_figure_and_the_recording(tmp_path):
    code, out, _ = plan(str(SCENARIOS / "single_file.toml"), "--out", str(tmp_path))
    assert code == 0
    assert "status      ok" in out and "switch      circle x1.00 -> column x1.00" in out
    png, rrd = tmp_path / "single_file-astar.png", tmp_path / "single_file-astar.rrd"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    paths = set(rerun.chunk.RrdReader(rrd).store().schema().entity_paths())
    for want in (
        "/world/obstacles",
        "/world/bounds",
        "/plan/team/robots",
        "/plan/metrics/safety/min_obstacle_clearance_m",  # named as in the run's recording
        "/plan/metrics/safety/min_pair_distance_m",
        "/plan/metrics/safety/pair_safety_distance_m",
        "/plan/metrics/formation/g_f",
        "/plan/events",
        "/plan/summary",
    ):
        assert want in paths, sorted(paths)
    assert any(p.startswith("/plan/search_tree/") for p in paths)
    assert any(p.startswith("/plan/leader_path/") for p in paths)
    # the recording's switch is the summary's, at the same point
    said = next(line.split("switch      ", 1)[1] for line in out.splitlines() if line.startswith("switch      "))
    events = [
        t
        for ch in rerun.chunk.RrdReader(rrd).store().stream().to_chunks()
        if str(ch.entity_path) == "/plan/events"
        for row in ch.to_record_batch().column("TextLog:text").to_pylist()
        for t in row
    ]
    assert events == [f"switch {said}"]


def test_no_path_says_so_and_exits_1(tmp_path):
    code, out, _ = plan(str(SCENARIOS / "no_path.toml"), "--no-files")
    assert code == 1 and "no_path" in out and "separate the start from the goal" in out


@pytest.mark.parametrize(("content", "message"), [(None, "no such file"), ("[team]\nn = 3\n[world]\nbounds = 1\n", "world.bounds")])
def test_a_bad_scenario_is_a_clear_error_and_exit_2(tmp_path, content, message):
    path = tmp_path / "bad.toml"
    if content is not None:
        path.write_text(content)
    code, out, err = plan(str(path), "--no-files")
    assert code == 2 and out == ""
    assert err.startswith(f"formation plan: error: {path}") and message in err


def _kept_request(tmp_path, name: str, rid: str):
    """A request file as the planner keeps it (`--keep-failed`): the encoded PlanRequest."""
    from protocol.codec import encode
    from protocol.convert import plan_request, to_obstacle
    from tests.conftest import load

    sc = load(name)
    req = plan_request(sc, rid, tuple(to_obstacle(b) for b in sc.world.obstacles), sc.start, None)
    path = tmp_path / f"{rid}.msgpack"
    path.write_bytes(encode(req))
    return path


def test_the_summary_says_when_a_star_leaves_the_scenarios_min_scale_unused(tmp_path):
    sc = load("forest")  # min_scale 0.8
    assert sc.min_scale < 1 and sc.planner.astar.scales == 1
    note = "scale 1 only: planner.scales = 1 leaves min_scale 0.8 to RRT*"
    code, out, _ = plan(str(SCENARIOS / "forest.toml"), "--algorithm", "astar", "--no-files")
    assert code == 0 and f"planner     astar (resolution {sc.planner.astar.resolution} m; {note})" in out
    levels = tmp_path / "levels.toml"
    levels.write_text((SCENARIOS / "forest.toml").read_text().replace("[planner]\n", "[planner]\nscales = 2\n", 1))
    code, out, _ = plan(str(levels), "--algorithm", "astar", "--no-files")
    assert code == 0 and "planner     astar (resolution" in out and "scale 1 only" not in out
    code, out, _ = plan(str(SCENARIOS / "single_file.toml"), "--no-files")  # min_scale 1: nothing to say
    assert code == 0 and "scale 1 only" not in out


def test_the_plan_figure_puts_the_labels_of_nearby_switches_on_opposite_sides(tmp_path, monkeypatch):
    from matplotlib.text import Annotation

    from formation.planning.problem import PlanResult, Waypoint
    from launcher import figure

    problem = load("open_field").problem()  # three robots on a 16 x 10 m field
    shapes = ["wedge"] * 3 + ["line"] * 2 + ["column"] * 3 + ["wedge"] * 3 + ["line"] * 2
    wps = []
    for k, name in enumerate(shapes):
        offsets = problem.formation(name).offsets
        leader = (2.5 + k, 5.0 if k < 9 else 9.5)  # the last switch near the world's top edge
        wps.append(Waypoint(leader, name, 1.0, offsets, np.asarray(leader) + offsets[1:]))
    labels: list[tuple[str, tuple[float, float]]] = []
    finish = figure._finish

    def keep(fig, ax, *a):
        labels.extend((t.get_text(), t.xyann) for t in ax.texts if isinstance(t, Annotation))
        finish(fig, ax, *a)

    monkeypatch.setattr(figure, "_finish", keep)
    figure.plan_figure(PlanResult("ok", "astar", "", tuple(wps)), problem, tmp_path / "p.png", "t")
    # switches at x = 4.5 (-> line), 6.5 (-> column, 2 m on: below), 9.5 (3 m on, after one below:
    # above) and (12.5, 9.5), 0.5 m from the world's top edge (below)
    assert [(text, off[1] > 0) for text, off in labels] == [
        ("→ line x1.00", True),
        ("→ column x1.00", False),
        ("→ wedge x1.00", True),
        ("→ line x1.00", False),
    ]


def test_the_figure_of_a_failed_plan_shows_the_team_at_its_start_and_is_written_at_the_path_given(tmp_path, monkeypatch):
    from matplotlib.patches import Rectangle

    from formation.planning.problem import PlanResult
    from launcher import figure
    from tests.conftest import load

    problem = load("narrow_passage").problem(followers=[[1.0 + k, 12.0] for k in range(5)])  # out of formation
    drawn: list[tuple[float, float]] = []
    finish = figure._finish

    def keep(fig, ax, *a):
        robots = [r for r in ax.patches if isinstance(r, Rectangle) and r.get_width() == problem.model.world.robot.size[0]]
        drawn.extend((r.get_x() + r.get_width() / 2, r.get_y() + r.get_height() / 2) for r in robots)
        finish(fig, ax, *a)

    monkeypatch.setattr(figure, "_finish", keep)
    figure.plan_figure(PlanResult("no_path", "", "walled in"), problem, tmp_path / "failed", "t")
    assert np.allclose(drawn, [problem.start, *problem.start_followers])  # the leader and its five followers
    assert (tmp_path / "failed").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and not (tmp_path / "failed.png").exists()


def test_the_plan_figure_draws_a_switched_team_where_it_settles_or_near_its_switch_when_it_trails():
    from formation.planning.problem import Waypoint
    from launcher.figure import SWITCH_WINDOW_M, _switched

    offsets = np.array([[0.0, 0.0], [-1.0, 0.0]])

    def team(xs, errors):  # the leader at (x, 0), its follower that far behind its slot
        return [Waypoint((x, 0.0), "line", 1.0, offsets, np.array([[x - 1.0 - e, 0.0]])) for x, e in zip(xs, errors, strict=True)]

    xs = [float(x) for x in range(12)]
    settling = team(xs, [0.9, 0.5, 0.1, 0.0, *[0.0] * 8])
    assert _switched(settling, 0, 11) == 2  # the first waypoint with the slot error under 0.15 m
    # followers that trail all along (an RRT* plan through a passage): drawn where the error is
    # least within the window after the switch, not at the first settled waypoint by the goal
    trailing = team(xs, [0.9, 0.6, 0.4, 0.5, 0.7, 0.8, 0.8, 0.8, 0.8, 0.8, 0.1, 0.0])
    k = _switched(trailing, 0, 11)
    assert k == 2 and xs[k] - xs[0] <= SWITCH_WINDOW_M
    assert _switched(trailing, 5, 11) == 5  # a stretch's window starts at its own first waypoint


def test_a_kept_plan_request_is_replayed_offline_with_its_summary_and_files(tmp_path):
    path = _kept_request(tmp_path, "single_file", "fleet-7-3")
    code, out, _ = plan("--request", str(path), "--out", str(tmp_path))
    assert code == 0
    assert out.startswith("fleet-7-3: a kept plan request: N = 5, from (4.00, 8.00) as circle")
    assert "switch      circle x1.00 -> column x1.00" in out
    assert (tmp_path / "fleet-7-3-astar.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "/plan/summary" in {str(p) for p in rerun.chunk.RrdReader(tmp_path / "fleet-7-3-astar.rrd").store().schema().entity_paths()}
    code, out, _ = plan("--request", str(_kept_request(tmp_path, "no_path", "np-1")), "--no-files")
    assert code == 1 and "no_path" in out


@pytest.mark.parametrize(
    ("content", "args", "message"),
    [
        (b"\xc1garbage", (), "not a plan request"),
        (None, (), "no such file"),
        (b"", ("--algorithm", "rrtstar"), "--algorithm does not go with --request"),
        (b"", (str(SCENARIOS / "single_file.toml"),), "one of the two"),
    ],
)
def test_a_bad_request_file_or_a_mixed_command_line_is_a_clear_error_and_exit_2(tmp_path, content, args, message):
    path = tmp_path / "kept.msgpack"
    if content is not None:
        path.write_bytes(content)
    code, out, err = plan("--request", str(path), "--no-files", *args)
    assert code == 2 and out == "" and err.startswith("formation plan: error: ") and message in err, err


def test_a_role_that_does_not_exit_after_being_told_to_stop_says_where_it_hangs_and_exits(capfd):
    import logging
    import threading

    from launcher.roles import exit_watchdog
    from protocol.exits import EXIT_FAIL

    stop, exits = threading.Event(), []
    hung = threading.Event()
    blocker = threading.Thread(target=hung.wait, args=(30,), name="stuck-in-a-put", daemon=True)
    blocker.start()
    th = exit_watchdog(stop, 0.2, logging.getLogger("formation.test"), exits.append)
    assert exits == []  # nothing while the role runs
    stop.set()
    th.join(timeout=10)
    hung.set()
    assert not th.is_alive() and exits == [EXIT_FAIL]
    err = capfd.readouterr().err
    assert "Thread 0x" in err and 'threading.py", line' in err, err[-2000:]  # every thread's stack


def test_the_progress_line_says_why_the_leader_holds_and_nothing_more_while_it_executes():
    from launcher.run_cmd import DETAIL_CHARS, Watch, progress_line
    from protocol.messages import LeaderStatus

    up = {("world", "0"), ("leader", "0")}
    w = Watch(alive={("world", "0")}, t=3.0)
    assert progress_line(w, up).endswith("starting: 1/2 processes up")
    w.alive.add(("leader", "0"))
    w.status = LeaderStatus(12.5, "holding", "p1", 7, "circle", "waiting for follower 3 to close in (7.2 m from the team)", 0.4)
    line = progress_line(w, up)
    assert "leader holding" in line and line.endswith("(waiting for follower 3 to close in (7.2 m from the team))")
    w.status = LeaderStatus(13.0, "executing", "p1", 8, "circle", "plan p1", 0.3)
    assert "plan p1" not in progress_line(w, up) and progress_line(w, up).endswith("collisions 0")
    w.status = LeaderStatus(14.0, "holding", "p1", 8, "circle", "replan: " + "x" * 200, 0.3)
    why = progress_line(w, up).split("  (", 1)[1]
    assert len(why) == DETAIL_CHARS + 1 and why.endswith("…)")
    w.status = LeaderStatus(15.0, "executing", "p1", 14, "circle", "plan p1", 0.3)
    w.alive.discard(("leader", "0"))  # killed: its last status says executing
    line = progress_line(w, up)
    assert "leader lost" in line and "executing" not in line.split("  (")[0]
    assert line.endswith("(no leader process: its last status was executing; the followers hold)")


def test_the_progress_line_on_a_terminal_is_cut_and_padded_to_its_width(monkeypatch):
    # redrawn in place with "\r": a line longer than the terminal wraps and leaves a line behind at
    # every redraw, and one shorter than the last must cover what the last left
    import os
    import shutil
    import types

    from launcher.run_cmd import Run, Watch
    from protocol.messages import LeaderStatus

    class Tty(io.StringIO):
        def isatty(self) -> bool:
            return True

    monkeypatch.setattr(shutil, "get_terminal_size", lambda fallback=(80, 24): os.terminal_size((100, 30)))
    w = Watch(alive={("world", "0")}, t=3.0)
    w.status = LeaderStatus(12.5, "holding", "p1", 7, "circle", "x" * 72, 0.4)
    run = types.SimpleNamespace(watch=w, expected=lambda: {("world", "0")})
    out = Tty()
    Run.progress(run, out)  # type: ignore[arg-type]
    w.status = LeaderStatus(13.0, "executing", "p1", 8, "circle", "plan p1", 0.3)
    Run.progress(run, out, final=True)  # type: ignore[arg-type]
    lines = out.getvalue().split("\r")[1:]
    assert [len(x.rstrip("\n")) for x in lines] == [99, 99]
    assert lines[1].rstrip().endswith("collisions 0") and lines[1].endswith("\n")


@pytest.mark.parametrize("seed", ["-1", str(2**32)])
def test_a_seed_a_plan_request_cannot_carry_is_refused_with_its_range(seed):
    # a negative seed was a numpy traceback (exit 1) with RRT*, and accepted with A*
    for algorithm in ("rrtstar", "astar"):
        code, out, err = plan(str(SCENARIOS / "open_field.toml"), "--no-files", "--algorithm", algorithm, "--seed", seed)
        assert code == 2 and f"--seed must be in 0..{2**32 - 1}" in err and out == "" and "Traceback" not in err


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--png", "/proc/no/x.png"], "--png /proc/no/x.png: cannot write there"),
        (["--rrd", "{tmp}"], "is a folder, not a file"),
        (["--png", str(SCENARIOS / "open_field.toml") + "/sub/x.png"], "open_field.toml is a file, not a folder"),
        (["--no-files", "--png", "{tmp}/x.png"], "--no-files does not go with --png or --rrd"),
    ],
)
def test_an_output_path_that_cannot_be_written_is_refused_before_planning(tmp_path, args, message):
    code, out, err = plan(str(SCENARIOS / "open_field.toml"), *(a.format(tmp=tmp_path) for a in args))
    assert code == 2 and message in err and out == ""  # no summary: nothing was planned


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--fleet", "a/b"], "fleet name 'a/b' is not usable in a key"),
        (["--endpoint", "banana"], "endpoint 'banana' is not of the form <protocol>/<address>"),
        (["--endpoint", "tcp/127.0.0.1"], "the address must be host:port"),
        (["--rrd", "/proc/no/x.rrd"], "--rrd /proc/no/x.rrd: cannot write there"),
        (["--replan-period", "-1"], "--replan-period must be >= 0"),
        (["--speed", "inf"], "--speed must be a finite number > 0"),  # (it ran, 30 times slower than at x4)
        (["--speed", "0"], "--speed must be a finite number > 0"),
        (["--timeout", "-5"], "--timeout must be > 0 seconds, got -5"),
    ],
)
def test_run_refuses_bad_flags_before_it_starts_anything(tmp_path, capsys, args, message):
    from launcher.cli import main

    assert main(["run", str(SCENARIOS / "open_field.toml"), "--out", str(tmp_path / "runs"), *args]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "runs").exists()  # no run folder, no process


def test_a_viewer_already_listening_is_streamed_to_and_without_one_or_a_display_the_file_is_said(tmp_path, monkeypatch):
    import socket

    import rerun

    from launcher.run_cmd import free_port, start_viewer

    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    port = free_port()
    rec = rerun.RecordingStream("viewer-stand-in")
    rerun.serve_grpc(grpc_port=port, recording=rec)  # Rerun's own gRPC server, as a viewer runs it
    try:
        assert start_viewer(tmp_path / "r.rrd", port) == (True, f"streaming the run to the Rerun viewer on 127.0.0.1:{port}")
    finally:
        rec.disconnect()
    with socket.socket() as srv:  # something else on the port: accepts and says nothing
        srv.bind(("127.0.0.1", 0))
        srv.listen()
        other = srv.getsockname()[1]
        ok, note = start_viewer(tmp_path / "r.rrd", other)
        assert not ok and f"something else listens on 127.0.0.1:{other}" in note
    ok, note = start_viewer(tmp_path / "r.rrd", other)
    assert not ok and "no display" in note and f"open it afterwards with `rerun {tmp_path / 'r.rrd'}`" in note


def test_zenoh_errors_lose_their_rust_source_locations():
    from protocol.config import zenoh_message

    raw = "Json5Err(bad) at /root/.cargo/git/checkouts/zenoh-cc237f2570fab813/3a7a2b4/commons/zenoh-config/src/lib.rs:388."
    assert zenoh_message(RuntimeError(raw)) == "Json5Err(bad)."


def test_the_run_figures_track_begins_where_the_world_starts_the_team_not_at_the_first_state_seen(tmp_path):
    from launcher.cli import build_parser
    from launcher.run_cmd import Run

    path = str(SCENARIOS / "narrow_passage.toml")
    sc = load("narrow_passage")
    run = Run(build_parser().parse_args(["run", path, "--out", str(tmp_path)]), sc, path)
    t, x, shape = run.watch.track[0]
    circle = next(f for f in sc.library if f.name == sc.start_formation)
    assert (t, shape) == (0.0, "circle") and np.allclose(x, np.array([4.0, 20.0]) + circle.offsets)


@pytest.mark.parametrize(
    ("argv", "usage"),
    [
        (["plan", "x.toml", "--bogus"], "usage: formation plan"),
        (["obstacle", "add", "x", "--center", "1", "2", "--bogus"], "usage: formation obstacle add"),
    ],
)
def test_an_unknown_flag_is_reported_with_the_subcommands_own_usage(capsys, argv, usage):
    from launcher.cli import main

    with pytest.raises(SystemExit) as e:
        main(argv)
    err = capsys.readouterr().err
    assert e.value.code == 2 and err.startswith(usage) and "unrecognized arguments: --bogus" in err


def test_health_reports_what_each_process_dropped_and_skipped_per_key():
    from launcher.health_cmd import report
    from protocol.messages import Health

    h = Health("follower", "2", 4242, 12.5, {"k/cmd": 3}, {"k/state": 40, "k/status": 2}, True)
    lines = report([h], "f")
    assert lines[0] == "1 processes of fleet 'f':" and "pid 4242" in lines[1] and "dropped 3     skipped 42" in lines[1]
    assert lines[2:] == ["      dropped      3 on k/cmd", "      skipped     40 on k/state", "      skipped      2 on k/status"]


def test_health_says_which_roles_are_missing_what_the_leader_does_and_when_it_has_given_up():
    from launcher.health_cmd import Seen, diagnose
    from protocol.messages import AgentState, Health, LeaderStatus, WorldState

    def h(role: str, ident: str = "0") -> Health:
        return Health(role, ident, 1, 1.0, {}, {}, True)

    robots = tuple(AgentState(i, (float(i), 0.0), (0.0, 0.0)) for i in range(4))
    world = WorldState(12.0, 600, robots, collisions=0)
    everyone = [h("world"), h("planner"), h("leader"), h("recorder"), *(h("follower", str(k)) for k in (1, 2, 3))]
    say, wrong = diagnose(everyone, Seen(world, LeaderStatus(12.0, "executing", "p-1", 5, "circle")))
    assert wrong == []
    assert say == ["world: t = 12.0 s, 4 robots, 0 collisions, goal not reached yet", "leader: executing on plan p-1, waypoint 5 in circle"]

    failed = LeaderStatus(12.0, "failed", "", 0, "", "no_path: the wall")
    some = [h("world"), h("leader"), h("follower", "2")]
    say, wrong = diagnose(some, Seen(dataclasses.replace(world, collisions=2), failed))
    assert wrong == [
        "no planner is running: the leader cannot plan or replan (it retries with backoff)",
        "follower(s) [1, 3] not running (the world has 4 robots: followers 1..3)",
        "the world has counted 2 collision(s) since the start",
        "the leader has given up: no_path: the wall",
    ]
    assert say[-1] == "no recorder is running: this run is not being recorded"
    _, wrong = diagnose([h("follower", "1")], Seen())
    assert wrong[:2] == ["no world is running: nothing moves, and no agent gets a world state", "no leader is running: the followers hold"]


def test_health_names_two_processes_of_one_role_and_the_worlds_scenario():
    from launcher.health_cmd import Seen, diagnose
    from protocol.messages import Health, ObstacleSet

    def h(role: str, ident: str = "0", pid: int = 1) -> Health:
        return Health(role, ident, pid, 1.0, {}, {}, True)

    got = [h("world"), h("leader", pid=7), h("leader", pid=8), h("follower", "1", 9), h("follower", "1", 10)]
    got += [h("planner", pid=3), h("planner", pid=4)]
    oset = ObstacleSet(3, (), ((0.0, 0.0), (16.0, 10.0)), 1, "open_field", "a105257ae0ef14eb")
    say, wrong = diagnose(got, Seen(obstacles=oset))
    assert wrong[:2] == [
        "2 processes run as follower 1 (pids 9, 10): one is allowed; stop the others",
        "2 processes run as leader (pids 7, 8): one is allowed; stop the others",
    ]  # several planners may serve a fleet
    assert say[0] == "world: scenario 'open_field' (digest a105257ae0ef14eb), 0 obstacles (revision 3)"


def test_an_existing_output_file_is_opened_for_writing_unchanged_and_an_unusable_out_folder_is_refused(tmp_path, capsys):
    from launcher.cli import main
    from launcher.tool import check_writable

    old = tmp_path / "old.png"
    old.write_bytes(b"keep me")
    assert check_writable(old, "--png") == old and old.read_bytes() == b"keep me"
    assert not list(tmp_path.glob(".write-check-*"))  # no stray file left
    afile = tmp_path / "afile"
    afile.write_text("")
    assert main(["run", str(SCENARIOS / "open_field.toml"), "--out", str(afile / "runs")]) == 2
    assert f"--out {afile / 'runs'}: cannot write there" in capsys.readouterr().err


def test_a_refused_command_leaves_no_folder_its_checks_made(tmp_path, capsys):
    from launcher.cli import main

    scenario = str(SCENARIOS / "open_field.toml")
    new = tmp_path / "new" / "deeper"
    code, out, err = plan(scenario, "--png", str(new / "x.png"), "--rrd", "/proc/no/x.rrd")
    assert code == 2 and "--rrd /proc/no/x.rrd: cannot write there" in err and out == ""
    assert not (tmp_path / "new").exists()  # made for --png, removed when --rrd was refused
    afile = tmp_path / "afile"
    afile.write_text("")
    assert main(["run", scenario, "--png", str(new / "run.png"), "--out", str(afile / "runs")]) == 2
    assert "cannot write there" in capsys.readouterr().err and not (tmp_path / "new").exists()
    kept = tmp_path / "kept"
    kept.mkdir()
    code, _, _ = plan(scenario, "--png", str(kept / "x.png"), "--rrd", "/proc/no/x.rrd")
    assert code == 2 and kept.is_dir()  # a folder that was there before stays
    code, _, _ = plan(scenario, "--png", str(new / "x.png"), "--rrd", str(new / "x.rrd"))
    assert code == 0 and (new / "x.png").is_file() and (new / "x.rrd").is_file()  # accepted: made and written
    from launcher.tool import check_writable, unmake

    made: list = []
    pre = tmp_path / "pre"
    pre.mkdir()
    check_writable(tmp_path / "gone" / ".." / "pre" / "x.png", "--png", made)  # a path that only passes by 'gone'
    unmake(made)
    assert pre.is_dir() and not (tmp_path / "gone").exists()  # only what the check made is removed


def test_a_text_file_is_told_from_a_snapshot_even_when_a_character_is_cut_at_the_end_of_the_look(tmp_path):
    import msgpack

    from world_sim.world import _looks_like_text

    toml = tmp_path / "s.toml"
    toml.write_bytes(b"# " + b"x" * 252 + "é = 1\n".encode())  # 'é' spans bytes 254 and 255 (the look ends at 256)
    cut = tmp_path / "cut.toml"
    cut.write_bytes(b"# " + b"x" * 253 + "é = 1\n".encode())  # 'é' spans bytes 255 and 256: cut by the look
    snap = tmp_path / "w.msgpack"
    snap.write_bytes(msgpack.packb({"state": {"t": 1.5, "x": [0.25, 1.0]}, "scenario": "s"}, use_bin_type=True))
    assert _looks_like_text(toml) and _looks_like_text(cut) and not _looks_like_text(snap)


def test_the_run_summary_says_when_there_was_nothing_to_measure():
    from launcher.run_cmd import Watch, distances

    w = Watch()
    assert distances(w, 0.63) == "  no world state was seen: no distances to report"
    w.min_pair = 0.9
    assert distances(w, 0.63) == "  min pair distance 0.900 m (safety 0.630 m); min obstacle clearance none (no obstacles)"
    w.min_clear = 0.25
    assert distances(w, 0.63).endswith("min obstacle clearance 0.250 m")


def test_the_run_figure_draws_a_changing_team_in_the_shape_it_stands_in_and_says_when_an_obstacle_came(tmp_path, monkeypatch):
    import launcher.figure as figure
    from formation.geometry import Box, World

    figs = []
    monkeypatch.setattr(figure.plt, "close", figs.append)
    base = World(((0.0, 0.0), (40.0, 10.0)), (), load("open_field").world.robot)
    rock = Box("rock", (20.0, 8.0, 1.0), (1.0, 1.0, 2.0))
    now = World(base.bounds, (rock,), base.robot)
    offs = np.array([[0.0, 0.0], [-1.0, 0.0]])
    track = [(0.25 * k, np.array([1.0 + 0.25 * k, 5.0]) + offs, "wide" if k < 40 else "narrow") for k in range(80)]
    plans = [(np.array([[1.0, 5.0], [30.0, 5.0]]), ["wide", "narrow"])]
    stone = Box("stone", (12.0, 2.0, 1.0), (1.0, 1.0, 2.0))  # put and taken away again
    figure.run_figure(
        now, base, plans, track, tmp_path / "run.png", "t", (30.0, 5.0), {"rock": 12.0, "stone": 15.0}, {"stone": (stone, 20.4)}
    )
    assert (tmp_path / "run.png").stat().st_size > 0
    ax = figs[0].axes[0]
    at_change = track[40][1][1]  # the follower when the formation changes
    faces = [
        p.get_facecolor()[:3] for p in ax.patches if np.allclose(np.asarray(p.get_xy()) + np.asarray(base.robot.size[:2]) / 2, at_change)
    ]
    assert faces and np.allclose(faces[0], figure._rgb("wide"))  # still standing in the shape it leaves
    texts = [t.get_text() for t in ax.texts]
    assert "rock, t = 12 s" in texts and "→ narrow" in texts and "stone, put t = 15 s, removed t = 20 s" in texts
    legend = [t.get_text() for t in ax.get_legend().get_texts()]
    assert "obstacle added during the run" in legend and "obstacle removed during the run" in legend
    dashed = [p for p in ax.patches if p.get_linestyle() == "--"]
    assert len(dashed) == 1 and np.allclose(dashed[0].get_xy()[:4], stone.corners_xy())


def test_the_run_figure_marks_a_collision_where_the_robots_were_and_names_every_shape_the_team_took(tmp_path, monkeypatch):
    import launcher.figure as figure
    from formation.geometry import World

    figs = []
    monkeypatch.setattr(figure.plt, "close", figs.append)
    world = World(((0.0, 0.0), (40.0, 10.0)), (), load("open_field").world.robot)
    offs = np.array([[0.0, 0.0], [-1.0, 0.0]])
    track = [(0.25 * k, np.array([1.0 + 0.25 * k, 5.0]) + offs, "wide" if k < 40 else "narrow") for k in range(80)]
    plans = [(np.array([[1.0, 5.0], [30.0, 5.0]]), ["narrow", "narrow"])]  # the last plan knows one shape
    figure.run_figure(world, world, plans, track, tmp_path / "run.png", "t", (30.0, 5.0), collisions=[(10.0, (1,))])
    ax = figs[0].axes[0]
    marks = [c.get_offsets() for c in ax.collections if len(c.get_offsets()) == 1]
    assert any(np.allclose(m[0], track[40][1][1]) for m in marks)  # follower 1 where it was at t = 10 s
    legend = [t.get_text() for t in ax.get_legend().get_texts()]
    assert "collision (world ground truth)" in legend and "team in wide" in legend and "leader's track" in legend


def test_the_run_figure_draws_a_time_without_states_dotted_not_as_a_track(tmp_path, monkeypatch):
    import launcher.figure as figure
    from formation.geometry import World

    figs = []
    monkeypatch.setattr(figure.plt, "close", figs.append)
    world = World(((0.0, 0.0), (40.0, 10.0)), (), load("open_field").world.robot)
    offs = np.array([[0.0, 0.0], [-1.0, 0.0]])
    # the start, then nothing until t = 5 s (the first state seen late), then every 0.25 s
    times = [0.0, *(5.0 + 0.25 * k for k in range(20))]
    track = [(t, np.array([1.0 + t, 5.0]) + offs, "wide") for t in times]
    figure.run_figure(world, world, [], track, tmp_path / "run.png", "t", (30.0, 5.0))
    ax = figs[0].axes[0]
    dotted = [ln for ln in ax.lines if ln.get_linestyle() == ":"]
    assert len(dotted) == 2  # one per robot, across the gap only
    assert np.allclose(dotted[0].get_xydata(), [track[0][1][0], track[1][1][0]])
    solid = [ln.get_xydata() for ln in ax.lines if ln.get_linestyle() == "-" and len(ln.get_xydata()) == len(track) + 1]
    assert len(solid) == 2  # the start, a break, then every state seen
    assert all(np.isnan(xy[1]).all() and not np.isnan(np.delete(xy, 1, axis=0)).any() for xy in solid)
    legend = [t.get_text() for t in ax.get_legend().get_texts()]
    assert "no state for > 1 s" in legend


@pytest.mark.parametrize(
    ("ident", "message"),
    [
        (None, "a follower needs its agent id: pass --id K (1..5"),
        ("0", "--id must be in 1..5 for scenario 'narrow_passage' (N = 6), got 0"),
        ("6", "--id must be in 1..5 for scenario 'narrow_passage' (N = 6), got 6"),
    ],
)
def test_a_follower_without_an_id_or_with_one_outside_the_team_is_told_which(capsys, monkeypatch, ident, message):
    from launcher.cli import main

    monkeypatch.delenv("FORMATION_ID", raising=False)
    argv = ["follower", "--scenario", str(SCENARIOS / "narrow_passage.toml"), *(["--id", ident] if ident else [])]
    assert main(argv) == 2
    assert message in capsys.readouterr().err


def test_run_refuses_an_endpoint_whose_port_another_program_listens_on_before_it_starts_anything(tmp_path, capsys):
    """Before, the run's router failed on it, but its other processes had joined whatever listened
    there (another run's router): the summary then reported that other system's plan."""
    import socket

    from launcher.cli import main

    with socket.socket() as other:
        other.bind(("127.0.0.1", 0))
        other.listen()
        port = other.getsockname()[1]
        code = main(["run", str(SCENARIOS / "open_field.toml"), "--out", str(tmp_path / "runs"), "--endpoint", f"tcp/127.0.0.1:{port}"])
    assert code == 2
    assert f"--endpoint tcp/127.0.0.1:{port}: port {port} is in use" in capsys.readouterr().err
    assert not (tmp_path / "runs").exists()


def test_the_run_summary_tells_the_leaders_failed_requests_from_another_clients(tmp_path):
    from launcher.run_cmd import _failed_lines

    assert _failed_lines(tmp_path / "none", "default") == []
    for name in ("default-0a1b-1", "default-0a1b-2"):
        (tmp_path / f"{name}.msgpack").write_bytes(b"")
    assert "2 plan request(s) failed, kept in" in _failed_lines(tmp_path, "default")[0]
    (tmp_path / "r1.msgpack").write_bytes(b"")  # a request an outside tool sent
    line = _failed_lines(tmp_path, "default")[0]
    assert "3 plan request(s) failed (2 the leader's, 1 another client's), kept in" in line


def test_a_planner_recording_without_the_runs_recording_id_is_refused(capsys, monkeypatch, tmp_path):
    from launcher.cli import main

    monkeypatch.delenv("FORMATION_RUN_ID", raising=False)
    assert main(["planner", "--rrd-dir", str(tmp_path)]) == 2
    assert "--rrd-dir needs --run-id" in capsys.readouterr().err
    assert main(["planner", "--viewer"]) == 2  # a live view of the searches joins the run's recording too
    assert "--viewer needs --run-id" in capsys.readouterr().err


def _recording(path, entity):
    import rerun

    rec = rerun.RecordingStream("formation", recording_id="run-1")
    rec.save(path)
    rec.log(entity, rerun.TextLog("hello"))
    rec.flush(timeout_sec=5.0)
    rec.disconnect()


def test_every_planner_processs_searches_are_merged_into_the_runs_recording(tmp_path):
    import rerun

    from launcher.cli import build_parser
    from launcher.run_cmd import Run

    path = str(SCENARIOS / "open_field.toml")
    run = Run(build_parser().parse_args(["run", path, "--out", str(tmp_path)]), load("open_field"), path)
    run.run_dir.mkdir(parents=True, exist_ok=True)  # (made by Run for its logs)
    parts = [run.run_dir / "planner-11.rrd", run.run_dir / "planner-12.rrd"]  # a planner restarted once
    for k, part in enumerate(parts):
        _recording(part, f"log/planner/{k}")
    run.merge_recordings()  # the run's own recording was not written (a run stopped early)
    assert all(part.exists() for part in parts) and "the run's recording" in run.notes[0]
    run.notes.clear()
    _recording(run.rrd, "log")
    run.merge_recordings()
    assert run.notes == [] and not any(part.exists() for part in parts)
    paths = {str(p) for p in rerun.chunk.RrdReader(run.rrd).store().schema().entity_paths()}
    assert {"/log", "/log/planner/0", "/log/planner/1"} <= paths


def test_recordings_are_merged_into_one_file_or_both_are_left_with_the_reason(tmp_path):
    import rerun

    from world_sim.recording import merge_into

    recording = _recording

    run, part = tmp_path / "run.rrd", tmp_path / "planner.rrd"
    recording(run, "log")
    recording(part, "log/planner")
    assert merge_into(run, part) is None and not part.exists()
    paths = {str(p) for p in rerun.chunk.RrdReader(run).store().schema().entity_paths()}
    assert {"/log", "/log/planner"} <= paths
    part.write_bytes(b"not a recording")
    before = run.read_bytes()
    why = merge_into(run, part)
    assert why is not None and why.startswith("rerun rrd merge failed") and run.read_bytes() == before and part.exists()
    assert not (tmp_path / "run.rrd.merging").exists()
