"""A PNG like the paper's Fig. 3: obstacles, the leader path coloured by formation, and the team drawn
at the start, at every switch and at the goal."""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.artist import Artist
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Polygon, Rectangle

from formation.geometry import Box, World
from formation.planning.problem import PlanResult, Problem, Waypoint, initial_state
from formation.planning.summary import stretches
from formation.shapes import shape_color


def _rgb(name: str) -> tuple[float, float, float]:
    r, g, b = shape_color(name)
    return (r / 255, g / 255, b / 255)


def _axes(world: World) -> tuple[Figure, Axes]:
    """A figure sized to the world's bounds, drawn as a frame, at equal aspect."""
    (x0, y0), (x1, y1) = world.bounds
    w_in = 11.0
    h_in = max(4.0, min(11.0, w_in * (y1 - y0) / (x1 - x0) + 1.2))
    fig, ax = plt.subplots(figsize=(w_in, h_in), dpi=120)
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_aspect("equal")
    ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, lw=1.0, ec="0.4"))
    return fig, ax


LEADER = "#d62728"
TRACK_GAP_S = 1.0  # simulated seconds between the track's samples (every 0.25 s) drawn as a gap
LABEL_NEAR_M = 4.0  # switch points closer than this get their labels on opposite sides
LABEL_BOX = {"boxstyle": "round,pad=0.15", "fc": "white", "ec": "none", "alpha": 0.75}


def _finish(fig: Figure, ax: Axes, path: Path, title: str, goal: tuple[float, float], extra: list[Artist]) -> None:
    """Goal star, title, and one legend: the formations' path lines drawn with labels, then the
    markers' meanings (`extra`, plus goal and leader)."""
    ax.plot(*goal, marker="*", ms=14, color="gold", mec="k", zorder=8)
    ax.set_title(title, fontsize=10)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    handles, _ = ax.get_legend_handles_labels()
    keys = [
        *extra,
        Line2D([], [], ls="none", marker="s", ms=6, mfc=LEADER, mec="k", mew=0.5, label="leader (agent 0)"),
        Line2D([], [], ls="none", marker="*", ms=11, mfc="gold", mec="k", label="goal"),
    ]
    # beside the world, not on it: inside, it hid obstacles of some scenarios
    ax.legend(handles=[*handles, *keys], loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0, fontsize=7, framealpha=0.85)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    # exactly at path, whatever its suffix (without one, matplotlib would add ".png"); the bounding
    # box takes in the legend beside the world
    fig.savefig(path, format="png", bbox_inches="tight")
    plt.close(fig)


SETTLED_ERROR_M = 0.15  # worst slot error (m) at which a switch counts as settled in the figure
SWITCH_WINDOW_M = 4.0  # the team after a switch is drawn within this much leader path of it


def _switched(wps: Sequence[Waypoint], first: int, last: int) -> int:
    """The waypoint of a stretch (first..last) at which to draw the team after its switch: the first
    whose worst slot error is below SETTLED_ERROR_M (where the paper draws it), looked for only
    within SWITCH_WINDOW_M of leader path after the switch. A team still taking up its shape there
    (an RRT* plan's followers may trail all through a passage) is drawn where its error is least,
    so that the figure shows it near its switch, not beside the goal."""
    errors: list[tuple[float, int]] = []
    travelled = 0.0  # from the switch point (the waypoint before the stretch)
    for k in range(first, last + 1):
        if k > 0:
            travelled += float(np.linalg.norm(np.subtract(wps[k].leader, wps[k - 1].leader)))
        if travelled > SWITCH_WINDOW_M and errors:
            break
        w = wps[k]
        err = float(np.abs(w.positions() - (np.asarray(w.leader) + w.offsets)).max())
        if err < SETTLED_ERROR_M:
            return k
        errors.append((err, k))
    return min(errors)[1]


def plan_figure(result: PlanResult, problem: Problem, path: Path, title: str) -> None:
    """The plan like the paper's Fig. 3: the leader path coloured by formation, the team at the
    start, where each switch has settled and at the goal, each switch point marked and labelled,
    and the search tree faintly, coloured by the formation of each edge's end. A plan that failed
    (no waypoints) shows the team where the problem has it at the start, in its start formation's
    colour, with the slots it should stand in."""
    model, start, goal = problem.model, problem.start, problem.goal
    fig, ax = _axes(model.world)
    for box in model.world.obstacles:
        ax.add_patch(Polygon(box.corners_xy(), closed=True, fc="0.55", ec="0.3", lw=0.8, zorder=2))
    tree_forms: list[str] = []
    for a, b, name in result.tree:
        ax.plot([a[0], b[0]], [a[1], b[1]], color=(*_rgb(name), 0.35), lw=0.6, zorder=1)
        if name not in tree_forms:
            tree_forms.append(name)
    wps = result.waypoints
    sx, sy = model.world.robot.size[:2]
    shown: list[str] = []

    def draw_robots(x: np.ndarray, slots: np.ndarray, formation: str) -> None:
        col = _rgb(formation)
        for i, p in enumerate(x):
            ax.add_patch(Rectangle((p[0] - sx / 2, p[1] - sy / 2), sx, sy, fc=LEADER if i == 0 else col, ec="k", lw=0.5, zorder=5))
        ax.scatter(slots[:, 0], slots[:, 1], s=6, color=col, zorder=6)

    def draw_team(k: int) -> None:
        w = wps[k]
        draw_robots(w.positions(), np.asarray(w.leader) + w.offsets, w.formation)

    extra: list[Artist] = [Line2D([], [], ls="none", marker="o", ms=7, color="k", label="start")]
    if wps:
        segs = stretches(wps)
        for st in segs:
            pts = np.array([wps[k].leader for k in range(max(st.first - 1, 0), st.last + 1)])
            lab = st.formation if st.formation not in shown else None
            if lab:
                shown.append(st.formation)
            ax.plot(pts[:, 0], pts[:, 1], color=_rgb(st.formation), lw=2.4, zorder=4, label=lab)
        draw_team(0)
        top = problem.model.world.bounds[1][1]
        placed: list[tuple[tuple[float, float], bool]] = []  # switch points so far, and their labels above?
        for st in segs[1:]:
            draw_team(_switched(wps, st.first, st.last))
            at = st.start  # the switch point: where the summary puts it (the last waypoint in the old shape)
            ax.plot(*at, marker="D", ms=6, mfc="white", mec=_rgb(st.formation), mew=1.6, zorder=7)
            # the label above the point, unless a nearby switch's label is above or the world's top
            # edge is near: then below, unless a nearby one is below too
            near = {up for p, up in placed if math.dist(at, p) < LABEL_NEAR_M}
            above = (True not in near and at[1] < top - LABEL_NEAR_M / 2) or (False in near and True not in near)
            placed.append((at, above))
            ax.annotate(
                f"→ {st.formation} x{st.scale:.2f}",
                at,
                textcoords="offset points",
                xytext=(6, 8) if above else (6, -16),
                fontsize=8,
                color=_rgb(st.formation),
                zorder=9,
                bbox=LABEL_BOX,
            )
        draw_team(len(wps) - 1)
        if len(segs) > 1:
            extra.append(Line2D([], [], ls="none", marker="D", ms=6, mfc="white", mec="k", mew=1.4, label="switch point"))
    else:
        x0, f0, _ = initial_state(problem)
        draw_robots(x0, np.asarray(start, dtype=float) + f0.offsets, f0.name)
        shown.append(f0.name)
        extra.append(Line2D([], [], lw=6, color=_rgb(f0.name), label=f"{f0.name} (start formation; dots: its slots)"))
    ax.plot(*start, marker="o", ms=8, color="k", zorder=8)
    if result.tree:
        extra.append(Line2D([], [], color="0.6", lw=0.8, alpha=0.6, label="search tree (faint, coloured by formation)"))
        extra += [Line2D([], [], color=_rgb(f), lw=1.0, alpha=0.6, label=f"{f} (search tree only)") for f in tree_forms if f not in shown]
    _finish(fig, ax, path, title, goal, extra)


def run_figure(
    world: World,
    initial: World,
    plans: list[tuple[np.ndarray, list[str]]],
    track: list[tuple[float, np.ndarray, str]],
    path: Path,
    title: str,
    goal: tuple[float, float],
    added_at: dict[str, float] | None = None,
    removed: dict[str, tuple[Box, float | None]] | None = None,
    collisions: list[tuple[float, tuple[int, ...]]] | None = None,
    gap_s: float = TRACK_GAP_S,
) -> None:
    """A live run drawn after the fact: obstacles (ones added during the run outlined in red and
    labelled with the simulated time they came; ones removed during it hatched, with the time they
    went), every plan's leader path (earlier ones dashed),
    the robots' tracks, and the team at the start, at every formation change (in the colour of the
    shape it still stands in, labelled with the one it switches to), in the middle of each
    formation's stretch (in its colour) and at the end; each collision (time, agents) marks the
    robots involved where the track has them then. A gap of more than gap_s simulated seconds
    between samples is drawn dotted."""
    fig, ax = _axes(world)
    first = {b.id: b for b in initial.obstacles}
    added_any = False
    for box in world.obstacles:
        added = first.get(box.id) != box
        added_any |= added
        ax.add_patch(Polygon(box.corners_xy(), closed=True, fc="0.55", ec=LEADER if added else "0.3", lw=2.0 if added else 0.8, zorder=2))
        if added and added_at and box.id in added_at:
            low = box.corners_xy()[:, 1].min()
            ax.annotate(
                f"{box.id}, t = {added_at[box.id]:.0f} s",
                (box.center[0], low),
                textcoords="offset points",
                xytext=(0, -4),
                ha="center",
                va="top",
                fontsize=7,
                color=LEADER,
                zorder=9,
                bbox=LABEL_BOX,
            )
    team_key = Line2D([], [], ls="none", marker="s", ms=6, mfc="0.45", mec="0.25", label="team at start, change, mid-stretch, end")
    extra: list[Artist] = [team_key]
    for oid, (box, t) in sorted((removed or {}).items()):
        ax.add_patch(Polygon(box.corners_xy(), closed=True, fill=False, ec="0.45", hatch="///", ls="--", lw=0.8, zorder=2))
        put = f", put t = {added_at[oid]:.0f} s" if added_at and oid in added_at else ""
        when = f" t = {t:.0f} s" if t is not None else ""
        top = box.corners_xy()[:, 1].max()
        label = f"{oid}{put}, removed{when}"
        ax.annotate(
            label,
            (box.center[0], top),
            textcoords="offset points",
            xytext=(0, 4),
            ha="center",
            va="bottom",
            fontsize=7,
            color="0.3",
            zorder=9,
            bbox=LABEL_BOX,
        )
    if removed:
        extra.append(Rectangle((0, 0), 1, 1, fill=False, ec="0.45", hatch="///", ls="--", lw=0.8, label="obstacle removed during the run"))
    for k, (lead, forms) in enumerate(plans):
        last = k == len(plans) - 1
        if not last:
            ax.plot(lead[:, 0], lead[:, 1], ls="--", color="0.5", lw=1.0, zorder=3, label="earlier plan" if k == 0 else None)
            continue
        shown: set[str] = set()
        for i in range(1, len(lead)):
            f = forms[i]
            ax.plot(lead[i - 1 : i + 1, 0], lead[i - 1 : i + 1, 1], color=_rgb(f), lw=2.4, zorder=4, label=f if f not in shown else None)
            shown.add(f)
    if track:
        # the formation the team is in: the status's, carried over while it names none (holding)
        held: list[str] = []
        for _, _, f in track:
            held.append(f or (held[-1] if held else ""))
        track = [(t, x, f) for (t, x, _), f in zip(track, held, strict=True)]
        xs = np.array([x for _, x, _ in track])  # (T, N, 2)
        # where no state came for a while (the launcher's first one late, a link down) the robots'
        # way is not known: a dotted line across the gap, not a track
        times = np.array([t for t, _, _ in track])
        gap = np.diff(times) > gap_s
        for i in range(xs.shape[1]):
            color = LEADER if i == 0 else "0.25"
            seen = np.insert(xs[:, i], np.flatnonzero(gap) + 1, np.nan, axis=0)  # the track breaks at a gap ...
            ax.plot(seen[:, 0], seen[:, 1], color=color, lw=0.6, alpha=0.7, zorder=3)
            for k in np.flatnonzero(gap).tolist():  # ... and a dotted line spans it
                ax.plot(xs[k : k + 2, i, 0], xs[k : k + 2, i, 1], color=color, lw=0.6, ls=":", alpha=0.6, zorder=3)
        extra.append(Line2D([], [], color=LEADER, lw=0.8, label="leader's track"))
        extra.append(Line2D([], [], color="0.25", lw=0.8, label="followers' tracks"))
        planned = {f for _, forms in plans[-1:] for f in forms}  # in the legend already, with the last plan's path
        for f in dict.fromkeys(f for _, _, f in track if f):  # the team's shapes, as drawn
            if f not in planned:
                extra.append(Line2D([], [], ls="none", marker="s", ms=6, mfc=_rgb(f), mec="k", mew=0.5, label=f"team in {f}"))
        if gap.any():
            extra.append(Line2D([], [], color="0.25", lw=0.8, ls=":", label=f"no state for > {gap_s:g} s"))
        sx, sy = world.robot.size[:2]

        def team(k: int, f: str) -> None:
            col = _rgb(f) if f else (0.6, 0.6, 0.6)
            for i, p in enumerate(track[k][1]):
                ax.add_patch(Rectangle((p[0] - sx / 2, p[1] - sy / 2), sx, sy, fc=LEADER if i == 0 else col, ec="k", lw=0.5, zorder=5))

        changes = [k for k in range(1, len(track)) if track[k][2] != track[k - 1][2]]
        bounds = [0, *changes, len(track)]
        team(0, track[0][2])
        for a, b in itertools.pairwise(bounds):
            if a in changes and track[a - 1][2]:
                team(a, track[a - 1][2])  # the robots still stand in the shape they leave
                ax.annotate(
                    f"→ {track[a][2]}",
                    track[a][1][0],
                    textcoords="offset points",
                    xytext=(6, 8),
                    fontsize=8,
                    color=_rgb(track[a][2]),
                    zorder=9,
                    bbox=LABEL_BOX,
                )
            if b - a >= 8 and track[a][2]:  # a stretch of at least 2 s: the shape held, in its middle
                team((a + b) // 2, track[a][2])
        team(len(track) - 1, track[-1][2])
        for t, agents in collisions or []:
            k = int(np.argmin(np.abs(times - t)))  # the sample nearest the event
            hit = [track[k][1][a] for a in agents if 0 <= a < len(track[k][1])]
            if hit:
                pts = np.array(hit)
                ax.scatter(pts[:, 0], pts[:, 1], marker="X", s=120, color=LEADER, ec="k", lw=0.8, zorder=10)
        if collisions:
            extra.append(Line2D([], [], ls="none", marker="X", ms=9, mfc=LEADER, mec="k", label="collision (world ground truth)"))
    if added_any:
        extra.append(Line2D([], [], color=LEADER, lw=2.0, label="obstacle added during the run"))
    _finish(fig, ax, path, title, goal, extra)


def close_in_figure(
    world: World,
    x: np.ndarray,
    team: tuple[int, ...],
    tracks: list[tuple[str, np.ndarray, str]],
    route: np.ndarray | None,
    path: Path,
    title: str,
) -> None:
    """A follower outside the team closing in on it: obstacles, the team's robots (dark), the other
    robots outside it (light), each labelled track (label, (T, 2) positions, colour) ending in the
    robot where it stopped, and the first route it followed (dotted)."""
    fig, ax = _axes(world)
    for box in world.obstacles:
        ax.add_patch(Polygon(box.corners_xy(), closed=True, fc="0.55", ec="0.3", lw=0.8, zorder=2))
    sx, sy = world.robot.size[:2]
    for i, p in enumerate(x):
        fc = "0.25" if i in team else "0.8"
        ax.add_patch(Rectangle((p[0] - sx / 2, p[1] - sy / 2), sx, sy, fc=fc, ec="k", lw=0.5, zorder=5))
    if route is not None:
        ax.plot(route[:, 0], route[:, 1], ls=":", color="0.2", lw=1.2, zorder=3, label="its route (first made)")
    for label, track, color in tracks:
        ax.plot(track[:, 0], track[:, 1], color=color, lw=2.0, zorder=4, label=label)
        end = track[-1]
        ax.add_patch(Rectangle((end[0] - sx / 2, end[1] - sy / 2), sx, sy, fc=color, ec="k", lw=0.5, zorder=6))
    ax.plot(*tracks[0][1][0], marker="o", ms=7, color="k", zorder=7)
    ax.set_title(title, fontsize=10)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, format="png")  # exactly at path, whatever its suffix (without one, matplotlib would add ".png")
    plt.close(fig)
