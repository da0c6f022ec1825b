"""Read a plan back: its formation stretches, switch points and safety margins (for reports and tests)."""

from __future__ import annotations

import itertools
from collections.abc import Hashable, Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from formation.control import Model, min_pair_distance
from formation.costs import formational_error
from formation.planning.problem import Waypoint
from formation.shapes import shape_key


@dataclass(frozen=True)
class Stretch:
    """A maximal run of waypoints in one formation (name, scale)."""

    formation: str
    scale: float
    first: int  # waypoint indices, inclusive
    last: int
    start: tuple[float, float]
    end: tuple[float, float]
    length: float  # leader path length (m)


class Stop(Protocol):
    """What a stretch is read from: a planned Waypoint, or a waypoint of a Reference on the wire."""

    @property
    def leader(self) -> tuple[float, ...]: ...
    @property
    def formation(self) -> str: ...
    @property
    def scale(self) -> float: ...


def runs(keys: Sequence[Hashable]) -> list[tuple[int, int]]:
    """(first, last) index of each run of equal consecutive keys, in order."""
    out = []
    i = 0
    while i < len(keys):
        j = i
        while j + 1 < len(keys) and keys[j + 1] == keys[i]:
            j += 1
        out.append((i, j))
        i = j + 1
    return out


def stretches(waypoints: Sequence[Stop]) -> list[Stretch]:
    out: list[Stretch] = []
    for i, j in runs([shape_key(w.formation, w.scale) for w in waypoints]):
        # the stretch's leader path runs from the switch point (the previous stretch's end) to its last waypoint
        k0 = i - 1 if i > 0 else i
        pts = np.array([w.leader for w in waypoints[k0 : j + 1]])
        length = float(np.sum(np.linalg.norm(np.diff(pts, axis=0), axis=1))) if len(pts) > 1 else 0.0
        a, b = waypoints[k0].leader, waypoints[j].leader
        w = waypoints[i]
        out.append(Stretch(w.formation, w.scale, i, j, (float(a[0]), float(a[1])), (float(b[0]), float(b[1])), length))
    return out


def switches(waypoints: Sequence[Stop]) -> list[tuple[Stretch, Stretch]]:
    """The plan's formation switches as (stretch left, stretch entered); the switch point is the
    entered stretch's start (the last waypoint in the old shape, where the new one is taken up)."""
    return list(itertools.pairwise(stretches(waypoints)))


def switch_text(a: Stretch, b: Stretch, digits: int = 2) -> str:
    """'circle x1.00 -> rectangle x1.00 at (18.00, 20.00)': one wording for summaries and logs."""
    return f"{a.formation} x{a.scale:.2f} -> {b.formation} x{b.scale:.2f} at ({b.start[0]:.{digits}f}, {b.start[1]:.{digits}f})"


def path_length(waypoints: tuple[Waypoint, ...] | list[Waypoint]) -> float:
    pts = np.array([w.leader for w in waypoints])
    return float(np.sum(np.linalg.norm(np.diff(pts, axis=0), axis=1))) if len(pts) > 1 else 0.0


@dataclass(frozen=True)
class Margins:
    """Safety margins along a plan's waypoints: smallest robot-obstacle clearance (m) and which agent,
    smallest pair distance (m), largest formational error E_f (m)."""

    min_clearance: float
    min_clearance_agent: int
    min_pair_distance: float
    max_formational_error: float


def margins(waypoints: tuple[Waypoint, ...] | list[Waypoint], model: Model) -> Margins:
    best_c, best_agent, best_pair, worst_e = np.inf, -1, np.inf, 0.0
    for w in waypoints:
        x = w.positions()
        if model.world.n_obstacles:
            c = model.world.clearance(x)
            if float(c.min()) < best_c:
                best_c, best_agent = float(c.min()), int(np.argmin(c))
        best_pair = min(best_pair, min_pair_distance(x))
        worst_e = max(worst_e, formational_error(x, w.offsets))
    return Margins(best_c, best_agent, best_pair, worst_e)


def tree_by_formation(
    tree: tuple[tuple[tuple[float, float], tuple[float, float], str], ...], z: float = 0.02
) -> dict[str, list[list[list[float]]]]:
    """A plan's search tree (edges, each with the formation at its end) as 3-D line segments at
    height z, grouped by formation: one entity per shape in a recording."""
    out: dict[str, list[list[list[float]]]] = {}
    for a, b, name in tree:
        out.setdefault(name, []).append([[a[0], a[1], z], [b[0], b[1], z]])
    return out
