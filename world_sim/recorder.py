"""The recorder process: turns the bus into one Rerun recording per run.

Obstacles as boxes (re-logged on every change), robots as boxes with trails, every plan's leader
path and the formation at each waypoint, formation switches, leader states and world events as text
entries, and time series of the formational error, the minimum pair distance, the minimum obstacle
clearance and the robots' speeds — on the simulation timeline `sim_time`. Other processes may log
into the same recording id. The file is flushed on SIGINT/SIGTERM.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from formation.control import min_pair_distance
from formation.costs import g_formation
from formation.geometry import World
from formation.planning.summary import switch_text, switches
from formation.scenario import Scenario
from formation.shapes import rms_radius, shape_color
from protocol.bus import Bus
from protocol.convert import check_reference, predicted_offsets, reference_arrays, to_box
from protocol.messages import LeaderStatus, ObstacleSet, Reference, WorldEvent, WorldState
from protocol.recording import VIEWER_PORT, close_recording, open_recording
from world_sim.recording import LEADER_COLOR, SAFETY_VIEW, agent_color, log_bounds, log_obstacles, log_series_names

log = logging.getLogger("formation.recorder")
TRAIL_S = 40.0  # simulated seconds of trail the viewer shows behind each robot
FILE_FLUSH_S = 2.0  # wall seconds between the recording's flushes when it goes to a file only
METRIC_PERIOD_S = 0.1  # simulated seconds between time-series samples
PREDICTED_COLOR = (80, 200, 200)  # the planner's predicted followers
OLD_PLAN_COLOR = (150, 150, 150)  # a plan the leader no longer follows
LOST_COLOR = (110, 110, 110)  # robots outside the team (lost followers, stopped where they are)


def run_blueprint() -> rrb.Blueprint:
    return rrb.Blueprint(
        rrb.Horizontal(
            # trails: one segment per robot per sample, accumulated by the viewer over the last TRAIL_S
            rrb.Spatial3DView(
                origin="/",
                name="world",
                overrides={
                    "/world/trails": rrb.VisibleTimeRanges(
                        rrb.VisibleTimeRange(
                            "sim_time",
                            start=rrb.TimeRangeBoundary.cursor_relative(seconds=-TRAIL_S),
                            end=rrb.TimeRangeBoundary.cursor_relative(),
                        )
                    )
                },
            ),
            rrb.Vertical(
                rrb.TimeSeriesView(origin="/metrics/formation", name="formational error g_f, worst slot error (m)"),
                rrb.TimeSeriesView(origin="/metrics/leader", name="the waypoint the leader heads to"),
                rrb.TimeSeriesView(origin="/metrics/safety", name=SAFETY_VIEW),
                rrb.TimeSeriesView(origin="/metrics/speed", name="speeds (m/s)"),
                rrb.TextLogView(origin="/log", name="events"),
            ),
            column_shares=[3, 2],
        ),
        rrb.TimePanel(timeline="sim_time", state="collapsed"),  # (an explicit panel is not collapsed by collapse_panels)
        collapse_panels=True,
    )


class Recorder:
    def __init__(self, bus: Bus, sc: Scenario, path: Path, recording_id: str, viewer: bool = False, viewer_port: int = VIEWER_PORT) -> None:
        self.bus, self.sc, self.path = bus, sc, path
        # to a file only, few large chunks (a kill loses at most FILE_FLUSH_S); with a live viewer
        # (started by `formation run --viewer`, or by hand) Rerun's default flush
        self.rec, self.viewer = open_recording(path, recording_id, run_blueprint(), FILE_FLUSH_S, viewer_port if viewer else None, log)
        self.world = sc.world
        self.tau: np.ndarray | None = None
        self.offsets: np.ndarray | None = None
        self.predicted: np.ndarray | None = None  # the current plan's predicted robots, leader-relative (W, N, 2)
        self.tau_predicted: np.ndarray | None = None  # ... at the waypoint the leader heads to
        self.team: tuple[int, ...] = tuple(range(sc.n))  # the current plan's agents
        self._formation = ""
        self.t = 0.0
        self._last_metric = -1e9
        self._last_sample: np.ndarray | None = None  # robot positions at the last trail sample
        self._lock = threading.Lock()
        self._status: tuple[str, str, int] | None = None
        self.states = 0
        self.plans = 0
        self.events = 0
        self._goal_reached = False  # after the goal, processes that stop are the run's end, not a fault
        self._plan_ids: set[str] = set()  # the plans recorded
        self._plan_base, self._plan_id = "", ""  # the entity path and id of the plan recorded last
        self._x: np.ndarray | None = None  # the robots at the last state
        self._look: tuple[object, ...] = ()  # the robots' colours and labels as last logged
        self._hits: list[tuple[list[float], str]] = []  # where robots were in collisions so far, and when
        self._obstacles_at: tuple[int, int] | None = None  # (epoch, revision) of the obstacle set recorded
        self.rec.set_time("sim_time", duration=0.0)
        log_bounds(self.rec, self.world)
        self._log_obstacles()
        self._log_constants()
        self.rec.log("log", rr.TextLog(f"run of scenario {sc.name!r}: {sc.description}", level="INFO"))
        k = bus.keys
        bus.subscribe_latest(k.state, WorldState, lambda _k, m: self._guarded(self._on_state, m))
        bus.subscribe(k.obstacle_set, ObstacleSet, lambda _k, m: self._guarded(self._on_obstacles, m))
        bus.subscribe(k.reference, Reference, lambda _k, m: self._guarded(self._on_reference, m))
        bus.subscribe(k.status, LeaderStatus, lambda _k, m: self._guarded(self._on_status, m))
        bus.subscribe(k.events, WorldEvent, lambda _k, m: self._guarded(self._on_event, m))
        # the recorder starts beside the agents and nobody waits for it: what was published before it
        # subscribed (the obstacle set, a plan) it asks for, in the background, so that start-up and
        # the live streams are not held up by the gets
        self.asked: list[threading.Thread] = []  # the gets running or just ended (tests join them)
        self._ask(k.obstacle_set, ObstacleSet, self._on_obstacles)

    def _ask(self, key: str, cls: type[ObstacleSet] | type[Reference], handler: Callable[[Any], None]) -> None:
        """Get key's latest in the background (`Bus.ask`: one get at a time, a later status asks
        again) and hand it to handler under the lock; the handlers drop what is older than what they have."""
        th = self.bus.ask(key, cls, lambda m: self._guarded(handler, m))
        if th is not None:
            self.asked = [t for t in self.asked if t.is_alive()] + [th]

    def _guarded(self, fn: object, msg: object) -> None:
        with self._lock:
            fn(msg)  # type: ignore[operator]

    def _at(self, t: float) -> None:
        self.rec.set_time("sim_time", duration=max(t, self.t))

    def _log_obstacles(self) -> None:
        first = {b.id: b for b in self.sc.world.obstacles}
        log_obstacles(self.rec, self.world, added=frozenset(b.id for b in self.world.obstacles if first.get(b.id) != b))

    def _log_constants(self) -> None:
        """What does not change during a run, once (static): re-sent with every state it made up
        half the recording. The trails' colours (one per agent), the series' names. (The robots'
        sizes go with their colours, on change: static, they drew the robots at the origin before
        the first state.)"""
        n = self.sc.n
        self.rec.log("world/trails", rr.LineStrips3D.from_fields(colors=[agent_color(i) for i in range(n)], radii=0.025), static=True)
        log_series_names(self.rec, "metrics")

    def _on_obstacles(self, s: ObstacleSet) -> None:
        if self._obstacles_at is not None and (s.epoch, s.revision) <= self._obstacles_at:
            return  # asked for and also delivered, or an answer overtaken by a newer set
        self._obstacles_at = (s.epoch, s.revision)
        self._at(self.t)
        self.world = World(self.sc.world.bounds, tuple(to_box(o) for o in s.obstacles), self.sc.world.robot)
        self._log_obstacles()

    def _on_state(self, ws: WorldState) -> None:
        self.states += 1
        self.t = ws.t
        self._goal_reached |= bool(ws.goal_reached)
        self.rec.set_time("sim_time", duration=ws.t)
        n = self.sc.n
        x = np.zeros((n, 2))
        v = np.zeros((n, 2))
        for a in ws.agents:
            if a.id < n:
                x[a.id], v[a.id] = a.p, a.vel
        self._x = x
        z = self.sc.world.robot.size[2] / 2
        col = shape_color(self._formation) if self.tau is not None else (160, 160, 160)
        team = set(self.team)
        look = (col, self.team)
        if look != self._look:  # sizes, colours and labels only when they change
            self._look = look
            self.rec.log(
                "world/robots",
                rr.Boxes3D.from_fields(
                    half_sizes=[[v / 2 for v in self.sc.world.robot.size]] * n,
                    fill_mode="solid",
                    colors=[LEADER_COLOR] + [col if i in team else LOST_COLOR for i in range(1, n)],
                    labels=["leader"] + [str(i) if i in team else f"{i} (not in the team)" for i in range(1, n)],
                ),
            )
        self.rec.log("world/robots", rr.Boxes3D.from_fields(centers=[[p[0], p[1], z] for p in x]))
        if ws.t - self._last_metric < METRIC_PERIOD_S:
            return
        self._last_metric = ws.t
        if self._last_sample is not None and self._last_sample.shape == x.shape:  # not across a change of team size
            # only the newest segment of each trail: re-logging whole trails made the recording and the
            # recorder's memory grow with the trail length at every sample
            segs = [[[a[0], a[1], 0.02], [b[0], b[1], 0.02]] for a, b in zip(self._last_sample, x, strict=True)]
            self.rec.log("world/trails", rr.LineStrips3D.from_fields(strips=segs))  # colours and radii: static
        self._last_sample = x
        if n > 1:
            self.rec.log("metrics/safety/min_pair_distance_m", rr.Scalars(min_pair_distance(x)))
            self.rec.log("metrics/safety/pair_safety_distance_m", rr.Scalars(self.sc.model.pair_min))
        if self.world.n_obstacles:
            self.rec.log("metrics/safety/min_obstacle_clearance_m", rr.Scalars(float(self.world.clearance(x).min())))
        if self.tau is not None and len(self.tau) == len(self.team):
            xt = x[list(self.team)]  # the formation error of the plan's team (lost robots are not in it)
            self.rec.log("metrics/formation/g_f", rr.Scalars(g_formation(xt, self.tau, rms_radius(self.tau))))
            # where each follower is heading now (its active slot, relative to the leader) and how far off it is
            slots = xt[0] + self.tau[1:]
            self.rec.log(
                "world/slots",
                rr.Points3D([[p[0], p[1], 0.03] for p in slots], colors=[col], radii=0.06, labels=[f"slot of {i}" for i in self.team[1:]]),
            )
            segs = [[[a[0], a[1], 0.03], [b[0], b[1], 0.03]] for a, b in zip(xt[1:], slots, strict=True)]
            self.rec.log("world/slot_errors", rr.LineStrips3D(segs, colors=[col], radii=0.015))
            self.rec.log("metrics/formation/worst_slot_error_m", rr.Scalars(float(np.max(np.linalg.norm(xt[1:] - slots, axis=1)))))
            if self.tau_predicted is not None and len(self.tau_predicted) == len(self.team) - 1:
                # where the plan predicted each follower at this waypoint (relative to the leader, like the slot)
                pred = xt[0] + self.tau_predicted
                pts = [[p[0], p[1], 0.035] for p in pred]
                labels = [f"{i} predicted" for i in self.team[1:]]
                self.rec.log("world/predicted", rr.Points3D(pts, colors=[PREDICTED_COLOR], radii=0.05, labels=labels))
        sp = np.linalg.norm(v, axis=1)
        self.rec.log("metrics/speed/leader", rr.Scalars(float(sp[0])))
        if n > 1:
            self.rec.log("metrics/speed/followers_max", rr.Scalars(float(sp[1:].max())))

    def _on_reference(self, ref: Reference) -> None:
        why = check_reference(ref, self.sc.n)
        if why:  # not this scenario's robots (its states would index past the team)
            return self.bus.drop(self.bus.keys.reference, why)
        if ref.plan_id in self._plan_ids:
            return  # asked for and also delivered
        self._plan_ids.add(ref.plan_id)
        self.plans += 1
        self._at(self.t)
        lead, offs = reference_arrays(ref)
        base = f"plans/{self.plans:03d}_{ref.plan_id}"
        replaced = ""
        if self._plan_base:
            # the plan before: its path greyed (kept, to see what changed), its slots and predictions
            # cleared (scrubbing back in time still shows them)
            replaced = f" (replaces {self._plan_id})"
            self.rec.log(f"{self._plan_base}/leader_path", rr.LineStrips3D.from_fields(colors=[OLD_PLAN_COLOR], radii=0.03))
            for part in ("slots", "predicted_followers"):
                self.rec.log(f"{self._plan_base}/{part}", rr.Clear(recursive=False))
        self._plan_base, self._plan_id = base, ref.plan_id
        self.rec.log(f"{base}/leader_path", rr.LineStrips3D([[[p[0], p[1], 0.05] for p in lead]], colors=[LEADER_COLOR], radii=0.05))
        slots = (lead[:, None, :] + offs).reshape(-1, 2)
        colors = [shape_color(w.formation) for w in ref.waypoints for _ in range(offs.shape[1])]
        self.rec.log(f"{base}/slots", rr.Points3D([[p[0], p[1], 0.01] for p in slots], colors=colors, radii=0.04))
        self.rec.log("plans/current", rr.LineStrips3D([[[p[0], p[1], 0.06] for p in lead]], colors=[(255, 200, 0)], radii=0.07))
        self.offsets = offs
        self.predicted = predicted_offsets(ref)
        if self.predicted is not None:
            # where the planner's prediction has each follower: one path per follower, to hold against its trail
            fol = lead[:, None, :] + self.predicted[:, 1:]  # (W, N-1, 2)
            paths = rr.LineStrips3D(
                [[[p[0], p[1], 0.04] for p in fol[:, i]] for i in range(fol.shape[1])],
                colors=[PREDICTED_COLOR],
                radii=0.02,
                labels=[f"{a} predicted" for a in ref.agents[1:]],
            )
            self.rec.log(f"{base}/predicted_followers", paths)
            self.rec.log("plans/current_predicted", paths)
        else:
            self.rec.log("plans/current_predicted", rr.Clear(recursive=False))
        if ref.agents != self.team:
            self.rec.log("log", rr.TextLog(f"team is now {list(ref.agents)} (was {list(self.team)})", level="WARN"))
            self.team = ref.agents
        self.rec.log(
            "log",
            rr.TextLog(
                f"new plan {ref.plan_id}{replaced}: {len(ref.waypoints)} waypoints (obstacle revision {ref.obstacle_revision})",
                level="INFO",
            ),
        )
        for a, b in switches(ref.waypoints):
            msg = f"plan {ref.plan_id} switches {switch_text(a, b)} (waypoint {b.first - 1})"
            self.rec.log("log", rr.TextLog(msg, level="INFO"))

    def _on_asked_reference(self, ref: Reference) -> None:
        """A plan asked for: recorded only while it is the one the leader says it follows (an answer
        overtaken by a newer plan is not recorded over it)."""
        if self._status is not None and ref.plan_id == self._status[1]:
            self._on_reference(ref)

    def _on_status(self, st: LeaderStatus) -> None:
        if self.offsets is not None:
            i = min(st.waypoint, len(self.offsets) - 1)
            self.tau = self.offsets[i]
            self.tau_predicted = None if self.predicted is None else self.predicted[i, 1:]
            if st.formation and self._formation and st.formation != self._formation:
                # what the team did, beside what each plan said it would
                self._at(st.t)
                at = f" at ({self._x[0, 0]:.2f}, {self._x[0, 1]:.2f})" if self._x is not None else ""
                self.rec.log(
                    "log",
                    rr.TextLog(
                        f"team switches {self._formation} -> {st.formation}{at} (leader heading to waypoint {st.waypoint})", level="INFO"
                    ),
                )
            self._formation = st.formation
        key = (st.state, st.plan_id, st.waypoint)
        if self._status is None or key[1:] != self._status[1:]:
            self._at(st.t)
            self.rec.log("metrics/leader/waypoint", rr.Scalars(float(st.waypoint)))
        if self._status is None or key[0] != self._status[0]:
            self._at(st.t)
            self.rec.log("log", rr.TextLog(f"leader {st.state}: {st.detail}" if st.detail else f"leader {st.state}", level="INFO"))
        self._status = key
        if st.plan_id and st.plan_id not in self._plan_ids:
            # the leader follows a plan this recorder never saw: it was published before the
            # recorder subscribed (the leader does not wait for a recorder)
            self._ask(self.bus.keys.reference, Reference, self._on_asked_reference)

    def _on_event(self, ev: WorldEvent) -> None:
        self.events += 1
        self._at(ev.t)
        self._goal_reached |= ev.kind == "goal_reached"
        detail = ev.detail
        if ev.kind == "collision":
            level = "ERROR"
        elif ev.kind == "agent_lost" and not self._goal_reached:
            level = "WARN"
        else:
            level = "INFO"
            if ev.kind == "agent_lost":
                detail += " (after the goal was reached: its process stopped)"
        who = f" {list(ev.agents)}" if ev.agents else ""
        self.rec.log("log", rr.TextLog(f"world {ev.kind}{who}: {detail}", level=level))
        if ev.kind == "collision" and self._x is not None:
            # marked in the scene too, where the robots were: every collision of the run so far
            z = self.sc.world.robot.size[2] + 0.1
            here = f"collision t = {ev.t:.1f} s"
            self._hits += [([float(self._x[a, 0]), float(self._x[a, 1]), z], here) for a in ev.agents if 0 <= a < len(self._x)]
            pts, labels = [h[0] for h in self._hits], [h[1] for h in self._hits]
            self.rec.log("world/collisions", rr.Points3D(pts, colors=[LEADER_COLOR], radii=0.15, labels=labels))

    def close(self) -> None:
        with self._lock:
            missed = close_recording(self.rec)
            if missed is not None:
                log.warning("the live viewer missed the end of the run (%s); the file %s is complete", missed, self.path)
        log.info("recording %s written: %d states, %d plans, %d events", self.path, self.states, self.plans, self.events)


def run(bus: Bus, sc: Scenario, path: Path, recording_id: str, viewer: bool = False) -> int:
    r = Recorder(bus, sc, path, recording_id, viewer)
    bus.mark_ready()
    log.info("recording %r to %s (recording id %s)", sc.name, path, recording_id)
    try:
        bus.stop.wait()
    finally:
        bus.close()
        r.close()
    return 0
