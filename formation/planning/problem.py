"""The planning problem (OMPL's problem definition), its termination condition, results, and the
checks that a start and goal can be planned for at all, shared by A* and RRT*."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import NDArray
from scipy.ndimage import label

from formation.control import Model
from formation.costs import CostBreakdown
from formation.kernels import arg
from formation.kernels import geometry as geometry_kernel
from formation.params import Weights
from formation.shapes import Formation, scales_for

Array = NDArray[np.float64]
Status = Literal["ok", "no_path", "timeout", "cancelled", "infeasible_start", "infeasible_goal"]


@dataclass(frozen=True, eq=False)
class Problem:
    """A formation planning problem (OMPL's problem definition): world and team model, weights,
    the formation library (scale-1 shapes the team may take), start and goal.

    start_followers (N-1, 2) are the followers' current positions; absent, they stand in the start
    formation's slots. goal_formation None accepts any shape at the goal.
    """

    model: Model
    weights: Weights
    library: tuple[Formation, ...]
    start: tuple[float, float]
    start_formation: str
    goal: tuple[float, float]
    goal_formation: str | None = None
    goal_tolerance: float = 0.5
    min_scale: float = 1.0
    start_followers: Array | None = None

    def __post_init__(self) -> None:
        if not self.library:
            raise ValueError("the formation library is empty")
        names = [f.name for f in self.library]
        if len(set(names)) != len(names):
            raise ValueError(f"formation names must be unique, got {names}")
        ns = {f.n for f in self.library}
        if len(ns) != 1:
            raise ValueError(f"every formation must have the same number of agents, got sizes {sorted(ns)}")
        if self.start_formation not in names:
            raise ValueError(f"start_formation {self.start_formation!r} is not in the library {names}")
        if self.goal_formation is not None and self.goal_formation not in names:
            raise ValueError(f"goal_formation {self.goal_formation!r} is not in the library {names}")
        if not (0.0 < self.min_scale <= 1.0):
            raise ValueError(f"min_scale must be in (0, 1], got {self.min_scale}")
        if not (math.isfinite(self.goal_tolerance) and self.goal_tolerance > 0):
            raise ValueError(f"goal_tolerance must be finite and > 0, got {self.goal_tolerance}")
        for name, p in (("start", self.start), ("goal", self.goal)):
            if len(p) != 2 or not all(math.isfinite(v) for v in p):
                raise ValueError(f"{name} must be two finite numbers, got {p}")
        if self.start_followers is not None:
            sf = np.asarray(self.start_followers, dtype=float)
            if sf.size == 0:  # no follower: [] reads as shape (0,)
                sf = sf.reshape(0, 2)
            if sf.shape != (self.n - 1, 2) or not np.all(np.isfinite(sf)):
                raise ValueError(f"start_followers must be {self.n - 1} finite [x, y] pairs, got shape {sf.shape}")
            object.__setattr__(self, "start_followers", sf)  # (N-1, 2) floats from here on

    @property
    def n(self) -> int:
        return self.library[0].n

    def formation(self, name: str) -> Formation:
        for f in self.library:
            if f.name == name:
                return f
        raise KeyError(name)

    def variants(self, count: int) -> list[Formation]:
        """Library shapes and, with min_scale < 1, up to `count` scaled copies each (scale 1 first)."""
        out = []
        for f in self.library:
            for s in scales_for(f, self.model.safety, self.model.world.robot, self.min_scale, count):
                out.append(f if s == 1.0 else f.scaled(s))
        return out


class Deadline:
    """Termination condition: a time limit on a clock the caller passes in, and a cancel callback.

    The core reads no clock itself; `clock` is e.g. time.monotonic, given by the shell. A finite
    time limit needs one (ValueError otherwise); with no clock `elapsed` is 0.
    """

    def __init__(
        self,
        time_limit_s: float = math.inf,
        clock: Callable[[], float] | None = None,
        cancel: Callable[[], bool] | None = None,
    ) -> None:
        if not (time_limit_s > 0):
            raise ValueError(f"time_limit_s must be > 0, got {time_limit_s}")
        if clock is None and math.isfinite(time_limit_s):
            # without a clock the limit could never run out and the plan time would read 0 s
            raise ValueError(
                f"a time limit of {time_limit_s:g} s needs a clock (the core reads none): "
                f"pass one, e.g. Deadline({time_limit_s:g}, time.monotonic)"
            )
        self.time_limit_s = time_limit_s
        self.clock = clock
        self.cancel = cancel
        self._t0 = clock() if clock else 0.0

    def elapsed(self) -> float:
        return self.clock() - self._t0 if self.clock else 0.0

    def check(self) -> Status | None:
        """None to go on, else "cancelled" or "timeout"."""
        if self.cancel is not None and self.cancel():
            return "cancelled"
        if self.clock is not None and self.elapsed() > self.time_limit_s:
            return "timeout"
        return None


class Stopped(Exception):
    """A long preparation (the heuristic's grid) ran past the deadline or was cancelled."""

    def __init__(self, status: Status) -> None:
        super().__init__(status)
        self.status = status


def stop_if_due(deadline: Deadline | None) -> None:
    """Raise Stopped when the deadline says stop (between the phases of a long preparation)."""
    status = deadline.check() if deadline is not None else None
    if status is not None:
        raise Stopped(status)


@dataclass(frozen=True)
class Progress:
    algorithm: str
    nodes: int
    edges: int
    best_cost: float | None
    elapsed_s: float


@dataclass(frozen=True)
class Waypoint:
    """One reference waypoint: leader position, formation (name, scale), per-agent offsets (N, 2)
    relative to the leader in agent order, and the followers (N-1, 2) predicted by the controller."""

    leader: tuple[float, float]
    formation: str
    scale: float
    offsets: Array
    followers: Array

    def positions(self) -> Array:
        return np.vstack([np.asarray(self.leader)[None], self.followers])


@dataclass(frozen=True)
class PlanStats:
    time_s: float = 0.0
    nodes_expanded: int = 0
    edges_evaluated: int = 0
    fast_edges: int = 0
    iterations: int = 0
    first_solution_s: float | None = None
    first_solution_cost: float | None = None
    resim_attempts: int = 0
    setup_s: float = 0.0  # before the search's first step (start and goal checks, heuristic grid or guide path)
    first_pass_s: float = 0.0  # final passes run until the first solution (RRT*: of the goal nodes found by then)


@dataclass(frozen=True)
class PlanResult:
    status: Status
    algorithm: str
    message: str = ""
    waypoints: tuple[Waypoint, ...] = ()
    cost: CostBreakdown = field(default_factory=CostBreakdown)
    stats: PlanStats = field(default_factory=PlanStats)
    tree: tuple[tuple[tuple[float, float], tuple[float, float], str], ...] = ()  # (from, to, formation)

    @property
    def ok(self) -> bool:
        return self.status == "ok"


def static_problem(x: Array, model: Model) -> str | None:
    """Why robots at x (N, 2) are not a valid configuration (boxes in obstacles, out of bounds,
    pairs too close or beyond r_s), or None. Within each of the first two checks the leader
    (agent 0) is named before any follower."""
    w = model.world
    out = ~w.in_bounds(x)
    if out.any():
        i = int(np.argmax(out))  # the first: the leader when it is one of them
        (x0, y0), (x1, y1) = w.bounds
        return (
            f"agent {i} at ({x[i, 0]:.2f}, {x[i, 1]:.2f}) is outside the world bounds ({x0:g}, {y0:g}) .. ({x1:g}, {y1:g})"
            " (its whole footprint must be inside)"
        )
    if w.n_obstacles:
        cl = w.clearance(x)
        if float(cl.min()) <= 0.0:
            i = 0 if cl[0] <= 0.0 else int(np.argmin(cl))  # the leader first: its place is where the rest stand
            return f"agent {i} at ({x[i, 0]:.2f}, {x[i, 1]:.2f}) is inside obstacle {w.nearest_obstacle(x[i]).id!r}"
    n = x.shape[0]
    if n > 1:
        d = np.linalg.norm(x[:, None] - x[None], axis=-1) + np.eye(n) * 1e9
        ii, jj = np.unravel_index(int(np.argmin(d)), d.shape)
        i, j = int(ii), int(jj)
        if d[i, j] < model.pair_min - 1e-9:
            return f"agents {i} and {j} are {d[i, j]:.3f} m apart, closer than the safety distance {model.pair_min:.3f} m"
        d2 = d - np.eye(n) * 1e9
        if float(d2.max()) >= model.safety.r_s:
            fi, fj = np.unravel_index(int(np.argmax(d2)), d2.shape)
            far = float(d2.max())
            return f"agents {int(fi)} and {int(fj)} are {far:.1f} m apart, beyond the connectivity radius r_s = {model.safety.r_s:g} m"
    return None


def formation_fits(p: Array, f: Formation, model: Model) -> bool:
    """Do all robots of f with the leader at p stand free (clearance >= c_s, in bounds)? (compiled)"""
    obs, poly, box = model.world.kernel_arrays
    return bool(geometry_kernel.formation_fits(float(p[0]), float(p[1]), arg(f.offsets), obs, poly, box, model.clear.c_s))


def initial_state(problem: Problem) -> tuple[Array, Formation, PlanResult | None]:
    """(x0 (N, 2), start formation, None) or a result explaining why start/goal are infeasible."""
    f0 = problem.formation(problem.start_formation)
    start = np.asarray(problem.start, dtype=float)
    sf = problem.start_followers
    x0 = start[None] + f0.offsets if sf is None else np.vstack([start[None], sf])
    why = static_problem(x0, problem.model)
    if why is not None:
        return x0, f0, PlanResult("infeasible_start", "", f"the start is infeasible: {why}")
    goal = np.asarray(problem.goal, dtype=float)
    why = static_problem(goal[None], problem.model)
    if why is not None:
        return x0, f0, PlanResult("infeasible_goal", "", f"the goal is infeasible: the leader {why.removeprefix('agent 0 ')}")
    goal_shapes = [f for f in problem.variants(4) if problem.goal_formation in (None, f.name)]
    if not any(formation_fits(goal, f, problem.model) for f in goal_shapes):
        names = sorted({f.name for f in goal_shapes})
        return (
            x0,
            f0,
            PlanResult(
                "infeasible_goal", "", f"the goal is infeasible: no allowed formation ({', '.join(names)}) fits with the leader at the goal"
            ),
        )
    if not leader_can_reach(problem.model, start, goal, problem.goal_tolerance):
        return (
            x0,
            f0,
            PlanResult("no_path", "", "the obstacles separate the start from the goal; not even the leader alone can get through"),
        )
    return x0, f0, None


def leader_can_reach(model: Model, start: Array, goal: Array, tol: float) -> bool:
    """False only when no continuous collision-free path exists for the leader alone (a proof).

    Flood fill on a grid of spacing h over a relaxed free space: a grid point is open when its
    clearance is >= c_s - h/sqrt(2) and its footprint is within h/sqrt(2) of the bounds. Clearance is
    1-Lipschitz, so every cell a free continuous path crosses has an open grid point, and consecutive
    cells are 8-neighbours: no path in the relaxed grid means no path at all.
    """
    w = model.world
    (x0, y0), (x1, y1) = w.bounds
    h = max(0.1, max(x1 - x0, y1 - y0) / 300)
    slack = h / math.sqrt(2)
    xs = np.arange(x0, x1 + h, h)
    ys = np.arange(y0, y1 + h, h)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    pts = np.stack([gx.ravel(), gy.ravel()], axis=1)
    hx, hy = w.robot.size[0] / 2, w.robot.size[1] / 2
    ok = (pts[:, 0] - hx >= x0 - slack) & (pts[:, 0] + hx <= x1 + slack) & (pts[:, 1] - hy >= y0 - slack) & (pts[:, 1] + hy <= y1 + slack)
    grid = ok.reshape(gx.shape)
    if w.n_obstacles and model.clear.c_s <= slack:  # open unless deeper than slack - c_s in an obstacle
        grid &= ~w.closer_than(pts, model.clear.c_s - slack).reshape(gx.shape)
    elif w.n_obstacles:
        need = model.clear.c_s - slack
        tile = 48
        for i in range(0, gx.shape[0], tile):
            for j in range(0, gx.shape[1], tile):
                sub = np.stack([gx[i : i + tile, j : j + tile].ravel(), gy[i : i + tile, j : j + tile].ravel()], axis=1)
                free = w.clearance(sub, cap=max(need, 0.0) + 1e-9) >= need
                grid[i : i + tile, j : j + tile] &= free.reshape(gx[i : i + tile, j : j + tile].shape)
    near_goal = (np.hypot(gx - goal[0], gy - goal[1]) <= tol + slack) & grid
    i0 = (round((start[0] - x0) / h), round((start[1] - y0) / h))
    if not grid[i0]:
        return False
    labels, _ = label(grid, structure=np.ones((3, 3), dtype=int))  # 8-connected components (compiled)
    return bool(np.any(near_goal & (labels == labels[i0])))
