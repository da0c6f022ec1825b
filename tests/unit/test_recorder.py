"""What the recorder writes, read back with rerun's own reader (no bus: the handlers are fed directly)."""

from __future__ import annotations

import contextlib
import logging
import socket
import threading

import numpy as np
import rerun

from launcher.run_cmd import free_port
from protocol.bus import Bus
from protocol.keys import Keys
from protocol.messages import AgentState, LeaderStatus, Reference, RefWaypoint, WorldEvent, WorldState
from tests.conftest import load
from world_sim.recorder import Recorder


class _NoBus:
    """Subscriptions go nowhere; a get answers with what `latest` holds for its key, and what the
    recorder dispatches runs at once (the bus's dispatcher thread, in order). `ask` is the real one."""

    keys = Keys("rec-test")
    ask = Bus.ask
    _guard = Bus._guard

    def __init__(self, latest: dict[str, object] | None = None) -> None:
        self.latest = latest or {}
        self.gets: list[str] = []
        self.stop = threading.Event()
        self._ask_lock = threading.Lock()
        self._asking: dict[str, threading.Thread] = {}

    def drop(self, key: str, why: str) -> None:
        raise AssertionError(f"dropped on {key}: {why}")

    def subscribe(self, *_a: object) -> None:
        pass

    subscribe_latest = subscribe

    def get_one(self, key: str, _cls: object, timeout_s: float = 2.0) -> object:
        self.gets.append(key)
        return self.latest.get(key)

    def dispatch(self, _key: str, fn, args) -> None:
        fn(*args)


def _settle(rec: Recorder) -> None:
    for th in rec.asked:
        th.join(timeout=10)
        assert not th.is_alive(), "a recorder's get did not end"


def _column(rrd, entity: str, component: str) -> list:
    out = []
    for ch in rerun.chunk.RrdReader(rrd).store().stream().to_chunks():
        rb = ch.to_record_batch()
        if str(ch.entity_path) == entity and component in rb.schema.names:  # (a chunk of other components: none)
            out += [v for v in rb.column(component).to_pylist() if v is not None]
    return out


def test_the_recording_shows_each_followers_active_slot_and_the_waypoint_the_leader_heads_to(tmp_path):
    sc = load("single_file")
    rrd = tmp_path / "r.rrd"
    rec = Recorder(_NoBus(), sc, rrd, "rec-test")  # type: ignore[arg-type]
    f = sc.library[0]
    tau = tuple(tuple(map(float, o)) for o in f.offsets)
    ref = Reference("p-1", 0, tuple(range(sc.n)), (RefWaypoint((0.0, 0.0), f.name, tau), RefWaypoint((1.0, 0.0), f.name, tau)))
    rec._on_reference(ref)
    rec._on_status(LeaderStatus(0.0, "executing", "p-1", 0, f.name))
    rec._on_status(LeaderStatus(0.5, "executing", "p-1", 1, f.name))
    lead = np.array([3.0, 4.0])
    x = lead + np.asarray(f.offsets)
    x[1] += (0.3, -0.4)  # follower 1 is 0.5 m from its slot
    rec._on_state(WorldState(1.0, 50, tuple(AgentState(i, (float(p[0]), float(p[1])), (0.0, 0.0)) for i, p in enumerate(x))))
    rec.close()

    slots = np.array(_column(rrd, "/world/slots", "Points3D:positions")[-1])[:, :2]
    assert np.allclose(slots, lead + np.asarray(f.offsets)[1:], atol=1e-6)
    lines = _column(rrd, "/world/slot_errors", "LineStrips3D:strips")[-1]
    assert len(lines) == sc.n - 1 and np.allclose(np.array(lines[0])[:, :2], [x[1], slots[0]], atol=1e-6)
    worst = _column(rrd, "/metrics/formation/worst_slot_error_m", "Scalars:scalars")[-1]
    assert abs(float(np.ravel(worst)[0]) - 0.5) < 1e-6
    waypoints = [float(np.ravel(v)[0]) for v in _column(rrd, "/metrics/leader/waypoint", "Scalars:scalars")]
    assert waypoints == [0.0, 1.0]


def test_the_recording_shows_where_the_plan_predicted_each_follower(tmp_path):
    sc = load("single_file")
    rrd = tmp_path / "r.rrd"
    rec = Recorder(_NoBus(), sc, rrd, "rec-test")  # type: ignore[arg-type]
    f = sc.library[0]
    tau = np.asarray(f.offsets)
    slot = tuple(tuple(map(float, o)) for o in tau)
    # the prediction has every follower 0.2 m short of its slot at the first waypoint, in it at the second
    pred = [tau[1:] + np.array([0.0, -0.2]), tau[1:] + np.array([1.0, 0.0])]
    wps = tuple(RefWaypoint((float(i), 0.0), f.name, slot, 1.0, tuple(tuple(map(float, p)) for p in pred[i])) for i in range(2))
    rec._on_reference(Reference("p-1", 0, tuple(range(sc.n)), wps))
    rec._on_status(LeaderStatus(0.0, "executing", "p-1", 0, f.name))
    lead = np.array([3.0, 4.0])
    x = lead + tau
    rec._on_state(WorldState(1.0, 50, tuple(AgentState(i, (float(p[0]), float(p[1])), (0.0, 0.0)) for i, p in enumerate(x))))
    rec.close()

    paths = _column(rrd, "/plans/current_predicted", "LineStrips3D:strips")[-1]
    assert len(paths) == sc.n - 1  # one path per follower, through its predicted places
    assert np.allclose(np.array(paths[0])[:, :2], [pred[0][0], pred[1][0]], atol=1e-6)
    assert _column(rrd, "/plans/001_p-1/predicted_followers", "LineStrips3D:strips")
    here = np.array(_column(rrd, "/world/predicted", "Points3D:positions")[-1])[:, :2]
    assert np.allclose(here, lead + pred[0], atol=1e-6)  # relative to the leader, at the active waypoint


def _plan(sc, plan_id: str, x_end: float = 1.0) -> Reference:
    f = sc.library[0]
    tau = tuple(tuple(map(float, o)) for o in f.offsets)
    return Reference(plan_id, 0, tuple(range(sc.n)), (RefWaypoint((0.0, 0.0), f.name, tau), RefWaypoint((x_end, 0.0), f.name, tau)))


def test_a_recorder_that_comes_up_after_the_first_plan_asks_for_it_and_records_it_once(tmp_path):
    # The recorder starts beside the agents and the leader does not wait for it: under load the
    # first plan can be out before it subscribes (a CI run recorded a whole mission without its plan).
    # The leader's status names the plan it follows; the recorder asks the leader for it.
    sc = load("single_file")
    rrd = tmp_path / "r.rrd"
    ref = _plan(sc, "p-1")
    bus = _NoBus({Keys("rec-test").reference: ref})
    rec = Recorder(bus, sc, rrd, "rec-test")  # type: ignore[arg-type]
    _settle(rec)
    assert bus.gets == [bus.keys.obstacle_set]  # at start-up only the obstacle set is asked for
    rec._on_status(LeaderStatus(0.0, "executing", "p-1", 0, sc.library[0].name))
    _settle(rec)
    assert rec.plans == 1 and bus.gets[-1] == bus.keys.reference
    rec._on_reference(ref)  # the same plan by subscription
    rec._on_status(LeaderStatus(0.5, "executing", "p-1", 1, sc.library[0].name))
    _settle(rec)
    assert rec.plans == 1 and bus.gets.count(bus.keys.reference) == 1  # known now: not asked again
    rec.close()
    assert _column(rrd, "/plans/001_p-1/leader_path", "LineStrips3D:strips")
    assert not _column(rrd, "/plans/002_p-1/leader_path", "LineStrips3D:strips")


def test_an_answer_overtaken_by_a_newer_plan_is_not_recorded_over_it(tmp_path):
    sc = load("single_file")
    rrd = tmp_path / "r.rrd"
    old, new = _plan(sc, "p-1"), _plan(sc, "p-2", 2.0)
    bus = _NoBus({Keys("rec-test").reference: old})  # the leader's answer left before p-2
    rec = Recorder(bus, sc, rrd, "rec-test")  # type: ignore[arg-type]
    rec._on_reference(new)
    rec._on_status(LeaderStatus(0.0, "executing", "p-2", 0, sc.library[0].name))
    rec._on_status(LeaderStatus(0.1, "executing", "p-3", 0, sc.library[0].name))  # a plan not seen yet
    _settle(rec)
    assert rec.plans == 1  # p-1 came back while the leader follows p-3: not recorded
    rec.close()
    assert not _column(rrd, "/plans/002_p-1/leader_path", "LineStrips3D:strips")
    current = _column(rrd, "/plans/current", "LineStrips3D:strips")[-1]
    assert np.allclose(np.array(current[0])[-1][:2], [2.0, 0.0])


def _states(rec: Recorder, sc, k: int) -> None:
    f = sc.library[0]
    for t in range(k):
        x = np.array([1.0 + 0.1 * t, 2.0]) + np.asarray(f.offsets)
        rec._on_state(WorldState(0.1 * t, t, tuple(AgentState(i, (float(p[0]), float(p[1])), (0.0, 0.0)) for i, p in enumerate(x))))


def test_a_recorder_told_to_stream_to_a_viewer_that_is_not_there_records_the_whole_run_to_its_file(tmp_path, caplog):
    sc = load("single_file")
    rrd = tmp_path / "r.rrd"
    with caplog.at_level(logging.WARNING, logger="formation.recorder"):
        rec = Recorder(_NoBus(), sc, rrd, "rec-test", viewer=True, viewer_port=free_port())  # type: ignore[arg-type]
    assert not rec.viewer and "no Rerun viewer on 127.0.0.1:" in caplog.text
    _states(rec, sc, 20)
    rec.close()
    assert len(_column(rrd, "/world/robots", "Boxes3D:centers")) == 20


def test_a_viewer_that_goes_away_during_the_run_costs_the_file_nothing(tmp_path, caplog):
    """A listener that answers the first connection as an HTTP/2 server does (the recorder's look
    for a viewer), then accepts and closes every connection, stands in for a viewer that was there
    when the run began and is gone: the gRPC sink fails; the file has every state."""
    sc = load("single_file")
    rrd = tmp_path / "r.rrd"
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen()
    srv.settimeout(0.2)
    done = threading.Event()

    def refuse() -> None:
        answered = False
        while not done.is_set():
            with contextlib.suppress(OSError):
                conn = srv.accept()[0]
                if not answered:  # an HTTP/2 server's first frame: SETTINGS
                    conn.sendall(bytes([0, 0, 0, 4, 0, 0, 0, 0, 0]))
                    answered = True
                conn.close()

    th = threading.Thread(target=refuse, daemon=True)
    th.start()
    try:
        rec = Recorder(_NoBus(), sc, rrd, "rec-test", viewer=True, viewer_port=srv.getsockname()[1])  # type: ignore[arg-type]
        assert rec.viewer
        _states(rec, sc, 20)
        done.set()
        th.join(timeout=5)
        srv.close()
        with caplog.at_level(logging.WARNING, logger="formation.recorder"):
            rec.close()
    finally:
        done.set()
        srv.close()
    assert "the live viewer missed the end of the run" in caplog.text
    assert len(_column(rrd, "/world/robots", "Boxes3D:centers")) == 20


def test_processes_that_stop_after_the_goal_are_logged_as_the_runs_end_and_before_it_as_a_warning(tmp_path):
    sc = load("single_file")
    rrd = tmp_path / "r.rrd"
    rec = Recorder(_NoBus(), sc, rrd, "rec-test")  # type: ignore[arg-type]
    rec._on_event(WorldEvent(1.0, "agent_lost", (2,), "follower 2"))
    rec._on_event(WorldEvent(9.0, "goal_reached", (), ""))
    rec._on_event(WorldEvent(9.5, "agent_lost", (1,), "follower 1"))
    rec.close()
    texts = [t for v in _column(rrd, "/log", "TextLog:text") for t in v]
    levels = [lv for v in _column(rrd, "/log", "TextLog:level") for lv in v]
    lost = [(t, lv) for t, lv in zip(texts, levels, strict=True) if "agent_lost" in t]
    assert lost == [
        ("world agent_lost [2]: follower 2", "WARN"),
        ("world agent_lost [1]: follower 1 (after the goal was reached: its process stopped)", "INFO"),
    ]


def _chunks(rrd, entity: str) -> list:
    return [ch for ch in rerun.chunk.RrdReader(rrd).store().stream().to_chunks() if str(ch.entity_path) == entity]


def _texts(rrd) -> list[str]:
    return [t for row in _column(rrd, "/log", "TextLog:text") for t in (row if isinstance(row, list) else [row])]


def test_what_does_not_change_during_a_run_is_recorded_once_not_with_every_state(tmp_path):
    # the robots' sizes, fill mode, colours and labels went out with each of the 50 states a second
    # (half the recording); the trails' colours with every sample
    sc = load("single_file")
    rrd = tmp_path / "r.rrd"
    rec = Recorder(_NoBus(), sc, rrd, "rec-test")  # type: ignore[arg-type]
    _states(rec, sc, 30)
    rec.close()
    assert len(_column(rrd, "/world/robots", "Boxes3D:centers")) == 30
    assert len(_column(rrd, "/world/robots", "Boxes3D:half_sizes")) == 1  # static
    assert len(_column(rrd, "/world/robots", "Boxes3D:colors")) == 1  # the team's look did not change
    half = np.array(_column(rrd, "/world/robots", "Boxes3D:half_sizes")[0])
    assert half.shape == (sc.n, 3) and np.allclose(half[0], np.asarray(sc.world.robot.size) / 2)
    trails = _column(rrd, "/world/trails", "LineStrips3D:colors")
    assert len(trails) == 1 and len(set(trails[0])) == sc.n  # static, one colour per agent
    assert _column(rrd, "/world/trails", "LineStrips3D:strips")
    safety = [float(np.ravel(v)[0]) for v in _column(rrd, "/metrics/safety/pair_safety_distance_m", "Scalars:scalars")]
    assert safety and all(abs(v - sc.model.pair_min) < 1e-9 for v in safety)  # the threshold beside the distance
    assert _column(rrd, "/metrics/safety/pair_safety_distance_m", "SeriesLines:names")


def test_a_replaced_plan_is_greyed_and_the_teams_own_switches_are_logged(tmp_path):
    sc = load("narrow_passage")
    rrd = tmp_path / "r.rrd"
    rec = Recorder(_NoBus(), sc, rrd, "rec-test")  # type: ignore[arg-type]
    a, b = sc.library[0], sc.library[1]
    ta, tb = (tuple(tuple(map(float, o)) for o in f.offsets) for f in (a, b))
    wps = (RefWaypoint((0.0, 0.0), a.name, ta), RefWaypoint((1.0, 0.0), a.name, ta), RefWaypoint((1.5, 0.2), b.name, tb))
    rec._on_reference(Reference("p-1", 0, tuple(range(sc.n)), wps))
    rec._on_status(LeaderStatus(0.0, "executing", "p-1", 0, a.name))
    _states(rec, sc, 3)
    rec._on_status(LeaderStatus(0.3, "executing", "p-1", 2, b.name))
    rec._on_reference(_plan(sc, "p-2"))
    rec.close()
    texts = _texts(rrd)
    # the plan's switch at the last waypoint in the old shape (as the summary has it), not the next one
    assert f"plan p-1 switches {a.name} x1.00 -> {b.name} x1.00 at (1.00, 0.00) (waypoint 1)" in texts
    assert any(t.startswith(f"team switches {a.name} -> {b.name} at (1.20, 2.00)") for t in texts), texts
    assert any(t.startswith("new plan p-2 (replaces p-1)") for t in texts)
    colors = _column(rrd, "/plans/001_p-1/leader_path", "LineStrips3D:colors")
    assert len(colors) == 2 and colors[-1] != colors[0]  # red while followed, then grey
    assert len(_chunks(rrd, "/plans/001_p-1/slots")) >= 2  # logged, then cleared


def test_a_collision_is_marked_in_the_scene_where_the_robots_were_and_events_without_agents_name_none(tmp_path):
    sc = load("single_file")
    rrd = tmp_path / "r.rrd"
    rec = Recorder(_NoBus(), sc, rrd, "rec-test")  # type: ignore[arg-type]
    _states(rec, sc, 3)  # the last state: the team at x = 1.2
    rec._on_event(WorldEvent(0.2, "collision", (0, 1), "leader and follower 1 in contact"))
    rec._on_event(WorldEvent(0.3, "obstacle_added", (), "obstacle 'rock', revision 1"))
    rec.close()
    marks = np.array(_column(rrd, "/world/collisions", "Points3D:positions")[-1])
    x = np.array([1.2, 2.0]) + np.asarray(sc.library[0].offsets)
    assert marks.shape == (2, 3) and np.allclose(marks[:, :2], x[:2], atol=1e-6)
    assert "world obstacle_added: obstacle 'rock', revision 1" in _texts(rrd)
