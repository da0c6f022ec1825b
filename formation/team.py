"""Team membership: who is in the formation, what the others are to it, and which formation the
team stands in. Pure (no clocks, no bus).

When a follower is lost its robot stays where it stopped: to the team it is an obstacle of the
robot's size (`robot_boxes`), to the planner too. A leader that starts while the team is already
under way plans from the formation the team stands in (`closest_formation`), not from the start
formation of the scenario.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from formation.geometry import Box
from formation.params import Robot, Safety
from formation.planning.prediction import assign_slots
from formation.shapes import Formation, scales_for

Array = np.ndarray
STRAY_PREFIX = "robot-"  # obstacle ids of robots outside the team
# a follower outside the team closes in on it until a team mate is this near, and only then does
# the leader take it in (formation.mission.CloseIn, agents/leader.py): one rule for both
REJOIN_DISTANCE_M = 3.0


def robot_boxes(ids: Iterable[int], x_all: Array, robot: Robot) -> tuple[Box, ...]:
    """The bodies of robots `ids` (positions x_all[id]) as obstacle boxes standing on the ground."""
    h = robot.size[2]
    return tuple(
        Box(f"{STRAY_PREFIX}{i}", (float(x_all[i, 0]), float(x_all[i, 1]), h / 2), (robot.size[0], robot.size[1], h), 0.0) for i in ids
    )


def gap_to(x_all: Array, k: int, mates: Iterable[int]) -> float:
    """Distance from robot k to the nearest of the robots `mates` (positions by id; inf for none)."""
    ids = list(mates)
    if not ids:
        return float("inf")
    return float(np.min(np.linalg.norm(x_all[ids] - x_all[k], axis=1)))


def has_closed_in(x_all: Array, k: int, mates: Iterable[int]) -> bool:
    """Is robot k within REJOIN_DISTANCE_M of one of `mates`?"""
    return gap_to(x_all, k, mates) <= REJOIN_DISTANCE_M


def team_of(n: int, alive_followers: Iterable[int]) -> tuple[int, ...]:
    """The leader and the live followers of a team of n, in id order."""
    return (0, *sorted({int(i) for i in alive_followers if 1 <= int(i) < n}))


def within_reach(team: tuple[int, ...], x_all: Array, reach: float) -> tuple[tuple[int, ...], list[tuple[int, int, float]]]:
    """The members of team (agent ids, the leader first) taken in order while each is closer than
    `reach` to everyone taken before it, x_all (n, 2) indexed by id; and those left out, as
    (agent, the team mate farthest from it, that distance)."""
    taken, left = [team[0]], []
    for k in team[1:]:
        d = np.linalg.norm(x_all[taken] - x_all[k], axis=1)
        if float(d.max()) < reach:
            taken.append(k)
        else:
            left.append((k, taken[int(np.argmax(d))], float(d.max())))
    return tuple(taken), left


def closest_formation(
    library: tuple[Formation, ...], x: Array, safety: Safety, robot: Robot, min_scale: float, count: int = 5
) -> Formation:
    """The library formation (at one of its allowed scales) the team x (m, 2; leader first) stands
    closest to: least sum of squared distances from each robot to its slot, slots assigned to
    minimise that sum. Ties go to the earlier formation and the larger scale."""
    if not library:
        raise ValueError("an empty formation library has no closest formation")
    x = np.asarray(x, dtype=float)
    best: tuple[float, Formation] | None = None
    for f in library:
        if f.n != x.shape[0]:
            raise ValueError(f"formation {f.name!r} has {f.n} slots, the team {x.shape[0]} robots")
        for s in scales_for(f, safety, robot, min_scale, count):
            g = f if s == 1.0 else f.scaled(s)
            tau = assign_slots(x, g.offsets)
            err = float(np.sum((x - x[0] - tau) ** 2))
            if best is None or err < best[0] - 1e-9:
                best = (err, g)
    assert best is not None
    return best[1]
