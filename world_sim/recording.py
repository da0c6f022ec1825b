"""Rerun logging of worlds and plans (rerun-sdk 0.41). Shared by `formation plan` and the recorder."""

from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from formation.control import Model, min_pair_distance
from formation.costs import g_formation
from formation.geometry import World
from formation.planning.problem import PlanResult
from formation.planning.summary import stretches, switch_text, switches, tree_by_formation
from formation.shapes import rms_radius, shape_color
from protocol.keys import RECORDING_APP
from protocol.recording import VIEWER_PORT, viewer_listening


def no_display() -> str | None:
    """Why a viewer window cannot open here (Linux without DISPLAY or WAYLAND_DISPLAY), or None."""
    if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        return "no display (neither DISPLAY nor WAYLAND_DISPLAY is set)"
    return None


VIEWER_START_S = 8.0  # for a spawned Rerun viewer to listen


MERGE_TIMEOUT_S = 120.0  # for `rerun rrd merge` of a run's recordings


def rerun_cli() -> str:
    """The Rerun executable itself: the binary the rerun-sdk wheel bundles (rerun_cli/rerun), not
    the venv's `rerun` script, which runs it as a child: a timeout or a kill would end the script
    and leave the binary running. RERUN_CLI_PATH overrides it (as it does the script's); else
    the script next to this interpreter, else `rerun` on PATH."""
    if os.environ.get("RERUN_CLI_PATH"):
        return os.environ["RERUN_CLI_PATH"]
    try:
        import rerun_cli as bundled

        binary = Path(bundled.__file__).with_name("rerun")
        if binary.exists():
            return str(binary)
    except ImportError:
        pass
    here = Path(sys.executable).with_name("rerun")
    return str(here) if here.exists() else "rerun"


def merge_into(into: Path, part: Path) -> str | None:
    """Merge recording `part` into `into` (`rerun rrd merge`, the result replacing `into` at once)
    and delete `part`; None when done, else why not (both files are then left as they were)."""
    tmp = into.with_name(into.name + ".merging")
    cmd = [rerun_cli(), "rrd", "merge", str(into), str(part), "-o", str(tmp)]
    try:
        done = subprocess.run(
            cmd, capture_output=True, text=True, timeout=MERGE_TIMEOUT_S, env=dict(os.environ, RERUN_TELEMETRY_ENABLED="false")
        )
        if done.returncode != 0 or not tmp.exists():
            last = (done.stderr.strip().splitlines() or ["no output"])[-1]
            return f"rerun rrd merge failed (exit {done.returncode}): {last}"
        os.replace(tmp, into)
    except (OSError, subprocess.TimeoutExpired) as e:
        return f"rerun rrd merge did not run: {e}"
    finally:
        tmp.unlink(missing_ok=True)  # (gone already when it replaced `into`)
    part.unlink(missing_ok=True)
    return None


def spawn_viewer(port: int = VIEWER_PORT) -> str | None:
    """Start a Rerun viewer listening on 127.0.0.1:port; None once it listens, else why not."""
    why = no_display()
    if why is not None:
        return why
    exe = rerun_cli()
    try:
        # spawn() needs an enabled recording to act on (without one it does nothing); it waits for the port
        rr.spawn(port=port, connect=False, recording=rr.RecordingStream(RECORDING_APP), executable_path=exe if exe != "rerun" else None)
    except Exception as e:
        return f"it did not start: {e}"
    if viewer_listening(port, VIEWER_START_S):
        return None
    return f"it did not listen on 127.0.0.1:{port} within {VIEWER_START_S:g} s"


LEADER_COLOR = (230, 60, 60)
ADDED_COLOR = (150, 110, 80)  # obstacles dropped into a running system (the scenario's are grey)
# one colour per follower, for the robots' trails (no red: that is the leader's)
_AGENT_PALETTE = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (148, 103, 189), (140, 86, 75), (227, 119, 194), (23, 190, 207)]


def agent_color(agent: int) -> tuple[int, int, int]:
    """The leader's red for agent 0, a colour of a small palette (repeating) for each follower."""
    return LEADER_COLOR if agent == 0 else _AGENT_PALETTE[(agent - 1) % len(_AGENT_PALETTE)]


SAFETY_SERIES = {  # the safety plot's series, in the run's and the plan's recordings alike: (name, colour)
    "safety/min_pair_distance_m": ("least distance between two robots' centres", (31, 119, 180)),
    "safety/pair_safety_distance_m": ("pair safety distance (the least allowed)", (214, 39, 40)),
    "safety/min_obstacle_clearance_m": ("least robot-obstacle clearance (box surfaces; 0 = contact)", (44, 160, 44)),
}


SAFETY_VIEW = "min pair distance (centres) / obstacle clearance (surfaces) (m)"


def log_series_names(rec: rr.RecordingStream, metrics: str) -> None:
    """The safety series' names and colours under `metrics` (static)."""
    for name, (label, color) in SAFETY_SERIES.items():
        rec.log(f"{metrics}/{name}", rr.SeriesLines(names=label, colors=[color]), static=True)


def plan_blueprint(prefix: str = "plan") -> rrb.Blueprint:
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(origin="/", name="world (top view: look down z)"),
            rrb.Vertical(
                rrb.TimeSeriesView(origin=f"/{prefix}/metrics/safety", name=SAFETY_VIEW),
                rrb.TimeSeriesView(origin=f"/{prefix}/metrics/formation", name="formational error g_f"),
                rrb.TextLogView(origin=f"/{prefix}/events", name="switches"),
                rrb.TextDocumentView(origin=f"/{prefix}/summary", name="summary"),
            ),
            column_shares=[3, 2],
        ),
        rrb.TimePanel(timeline="waypoint", state="collapsed"),
        collapse_panels=True,
    )


def log_world(rec: rr.RecordingStream, world: World, prefix: str = "world") -> None:
    """The bounds and the obstacles, static."""
    log_bounds(rec, world, prefix)
    log_obstacles(rec, world, prefix, static=True)


def log_bounds(rec: rr.RecordingStream, world: World, prefix: str = "world") -> None:
    """The bounds as a rectangle (static), in a z-up frame."""
    rec.log("/", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    (x0, y0), (x1, y1) = world.bounds
    rec.log(
        f"{prefix}/bounds",
        rr.LineStrips3D([[[x0, y0, 0], [x1, y0, 0], [x1, y1, 0], [x0, y1, 0], [x0, y0, 0]]], colors=[(90, 90, 90)], radii=0.03),
        static=True,
    )


def log_obstacles(
    rec: rr.RecordingStream, world: World, prefix: str = "world", static: bool = False, added: frozenset[str] = frozenset()
) -> None:
    """The obstacles as 3-D boxes, labelled with their ids; those in `added` (dropped into a running
    system) in a colour of their own. Static for a world that never changes; else logged again on
    every change (cleared when none are left)."""
    obs = world.obstacles
    if not obs:
        if not static:
            rec.log(f"{prefix}/obstacles", rr.Clear(recursive=False))
        return
    rec.log(
        f"{prefix}/obstacles",
        rr.Boxes3D(
            centers=[b.center for b in obs],
            sizes=[b.size for b in obs],
            rotation_axis_angles=[rr.RotationAxisAngle(axis=[0, 0, 1], radians=b.yaw) for b in obs],
            colors=[ADDED_COLOR if b.id in added else (120, 120, 120) for b in obs],
            fill_mode="solid",
            labels=[b.id for b in obs],
        ),
        static=static,
    )


def log_plan(rec: rr.RecordingStream, result: PlanResult, model: Model, prefix: str = "plan", summary: str = "") -> None:
    """The leader path, the formation at every waypoint (timeline `waypoint`), switch events,
    margins as time series, and the search tree / expanded states (static)."""
    z = model.world.robot.size[2] / 2
    for name, strips in tree_by_formation(result.tree).items():
        rec.log(f"{prefix}/search_tree/{name}", rr.LineStrips3D(strips, colors=[(*shape_color(name), 90)], radii=0.015), static=True)
    if summary:
        rec.log(f"{prefix}/summary", rr.TextDocument(summary, media_type="text/markdown"), static=True)
    wps = result.waypoints
    if not wps:
        return
    for st in stretches(wps):
        pts = [[*wps[k].leader, 0.05] for k in range(max(st.first - 1, 0), st.last + 1)]
        rec.log(
            f"{prefix}/leader_path/{st.first:04d}_{st.formation}",
            rr.LineStrips3D([pts], colors=[shape_color(st.formation)], radii=0.06, labels=[f"{st.formation} x{st.scale:.2f}"]),
            static=True,
        )
    half = [s / 2 for s in model.world.robot.size]
    log_series_names(rec, f"{prefix}/metrics")
    # logged at the switch point, the last waypoint in the old shape (as the summary has it)
    switch_at = {b.first - 1: switch_text(a, b) for a, b in switches(wps)}
    for k, w in enumerate(wps):
        rec.set_time("waypoint", sequence=k)
        x = w.positions()
        col = shape_color(w.formation)
        rec.log(
            f"{prefix}/team/robots",
            rr.Boxes3D(
                centers=[[p[0], p[1], z] for p in x],
                half_sizes=[half] * len(x),
                colors=[LEADER_COLOR] + [col] * (len(x) - 1),
                labels=["leader"] + [str(i) for i in range(1, len(x))],
                fill_mode="solid",
            ),
        )
        slots = np.asarray(w.leader) + w.offsets
        rec.log(f"{prefix}/team/slots", rr.Points3D([[p[0], p[1], 0.01] for p in slots], colors=[col], radii=0.05))
        # named as the run's recording names them (world_sim.recorder), for the two to compare
        clearance = float(model.world.clearance(x).min()) if model.world.n_obstacles else math.nan
        rec.log(f"{prefix}/metrics/safety/min_obstacle_clearance_m", rr.Scalars(clearance))
        if len(x) > 1:
            rec.log(f"{prefix}/metrics/safety/min_pair_distance_m", rr.Scalars(min_pair_distance(x)))
            rec.log(f"{prefix}/metrics/safety/pair_safety_distance_m", rr.Scalars(model.pair_min))
            rec.log(f"{prefix}/metrics/formation/g_f", rr.Scalars(g_formation(x, w.offsets, rms_radius(w.offsets))))
        if k in switch_at:
            rec.log(f"{prefix}/events", rr.TextLog(f"switch {switch_at[k]}", level="INFO"))
