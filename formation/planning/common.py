"""The planning problem, termination, results, and the final re-simulation pass shared by A* and RRT*."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Literal, Protocol

import numpy as np
from numpy.typing import NDArray
from scipy.ndimage import label
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from formation.control import Model
from formation.costs import CostBreakdown, edge_cost
from formation.geometry import FclWorld
from formation.kernels import edge as edge_kernel
from formation.params import Weights
from formation.planning.prediction import EdgeRequest, simulate_edge, simulate_edges
from formation.shapes import Formation, scales_for, shape_key

Array = NDArray[np.float64]
MOVES8 = ((1, 0), (-1, 0), (0, 1), (0, -1), (1, 1), (1, -1), (-1, 1), (-1, -1))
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


# --- start / goal ------------------------------------------------------------------------------------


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
    """Do all robots of f with the leader at p stand free (clearance >= c_s, in bounds)?"""
    x = np.asarray(p)[None] + f.offsets
    if not bool(np.all(model.world.in_bounds(x))):
        return False
    return not model.world.n_obstacles or float(model.world.clearance(x, cap=model.clear.c_s).min()) >= model.clear.c_s


def retract(p: Array, normal: Array, order: Sequence[Formation], model: Model, width: float, step: float) -> tuple[Array, int] | None:
    """Move a sample where a formation fits: over the shifts p + s normal, |s| <= width, the first
    formation of `order` that fits (every robot in bounds, clearance >= c_s) at some shift, placed
    at the shift where its least clearance min(c, c_c) is largest, the smallest |s| among equals
    (beyond c_c the controller's obstacle term is off, so more room changes nothing). Returns
    (position, index in order) or None when no formation fits anywhere on the segment.

    A retraction in the sense of Zhang & Manocha (2008): samples that land in an obstacle band of
    a narrow passage are pulled across to its middle instead of being thrown away, which is what
    lets a tree enter a passage only a little wider than its formation."""
    if not step > 0:
        raise ValueError(f"retract: step must be > 0, got {step}")
    k = max(0, math.floor(width / step + 1e-9))
    s = step * np.arange(-k, k + 1, dtype=float)
    s = s[np.argsort(np.abs(s), kind="stable")]  # the smallest shift first among ties
    pts = np.asarray(p, dtype=float)[None] + s[:, None] * np.asarray(normal, dtype=float)[None]  # (S, 2)
    c_s, c_c = model.clear.c_s, model.clear.c_c
    for fi, f in enumerate(order):
        slots = pts[:, None, :] + f.offsets[None]  # (S, N, 2)
        ok = np.nonzero(model.world.in_bounds(slots).all(axis=-1))[0]
        if not ok.size:
            continue
        if not model.world.n_obstacles:
            return pts[ok[0]], fi
        least = model.world.clearance(slots[ok].reshape(-1, 2), cap=c_c).reshape(ok.size, -1).min(axis=1)
        if float(least.max()) >= c_s:
            return pts[ok[int(np.argmax(least))]], fi
    return None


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


@dataclass(frozen=True)
class TeamShapes:
    """What the heuristic needs of a team: the offsets (N, 2) of every formation variant, of those a
    goal node may have, and the controller's stall_tol (the largest slot error an edge ends with)."""

    offsets: tuple[Array, ...]
    goal_offsets: tuple[Array, ...]
    stall_tol: float


_LAMBDAS = (0.3, 0.5, 0.7, 0.85, 1.0)  # multipliers of the clearance-budget bound (see CostToGo)


@dataclass(frozen=True)
class CostToGo:
    """A lower bound of the cost from a state to the goal: h(cell, c_o) = max(base, max_k D_k - s_k M).

    base: `leader_cost_to_go`'s grid Dijkstra (edge cost w_L L + lambda_2 min(a_q exp(-a_q L), exp(-L))).

    The clearance budget (the rest): g_o of an edge is a e^{-a m} with m = mean(c - c^P), and along
    any path the m telescope: their sum is mean(c at the end) - mean(c now) <= M = c_goal - mean(c
    now), where c_goal bounds every robot's clipped clearance at a goal node (the leader within the
    goal tolerance, every follower within stall_tol of its slot: a successful edge ends so).
    For any lambda >= 0, a e^{-a m} >= phi(a) - lambda m with phi(a) = min_m (a e^{-a m} + lambda m)
    = (lambda/a)(1 + ln(a^2/lambda)), unimodal in a, so over a in [a_q, 1] it is at least
    psi_q = min(phi(a_q), phi(1)). Summing over the path: cost >= D_lambda(cell) - lambda_2 lambda M,
    with D_lambda the grid Dijkstra of w_L L + lambda_2 psi_q. Unlike base, this needs no bound on
    how far the robots move in an edge. A lambda is used only where every psi_q >= 0 (then the
    switch edges, which the grid leaves out, only add). Where robots travel parallel to walls (m
    near 0) this bound is about three times base's obstacle term.
    """

    table: list[list[list[float]]]  # [i][j] -> [base, D_1, ..., D_k] of cell origin + (i, j); inf: unreachable
    origin: tuple[int, int]
    slopes: tuple[float, ...]  # lambda_2 lambda_k
    c_goal: float
    o_s: float

    def _row(self, cell: tuple[int, int]) -> list[float] | None:
        i, j = int(cell[0]) - self.origin[0], int(cell[1]) - self.origin[1]  # numpy 1.x's round gives floats
        if i < 0 or j < 0 or i >= len(self.table) or j >= len(self.table[0]):
            return None
        row = self.table[i][j]
        return row if row[0] < math.inf else None

    def __contains__(self, cell: tuple[int, int]) -> bool:
        return self._row(cell) is not None

    def base(self, cell: tuple[int, int]) -> float:
        row = self._row(cell)
        return math.inf if row is None else row[0]

    def mean_clearance(self, c_o: Array) -> float:
        """The state's mean clipped clearance, what the bound needs of it (computed once per state)."""
        return float(np.mean(np.clip(c_o, 0.0, self.o_s)))

    def __call__(self, cell: tuple[int, int], mean_c: float) -> float:
        """The bound at `cell` for a state of mean clipped clearance mean_c; inf off the grid."""
        row = self._row(cell)
        if row is None:
            return math.inf
        return row[0] if not self.slopes else max(row[0], self.budget_bound(cell, mean_c))

    def budget_bound(self, cell: tuple[int, int], mean_c: float) -> float:
        """The clearance-budget part alone (-inf without it; inf off the grid)."""
        row = self._row(cell)
        if row is None:
            return math.inf
        budget = self.c_goal - mean_c
        return max((d - k * budget for d, k in zip(row[1:], self.slopes, strict=True)), default=-math.inf)


def grid_dijkstra(free: NDArray[np.bool_], sources: NDArray[np.bool_], res: float, w_length: float, into: tuple[Array, ...]) -> Array:
    """Grid Dijkstra towards `sources` over 8-neighbour moves between free cells; an edge into cell
    q costs w_length L + into[0][q] (straight moves) or into[1][q] (diagonal). Every edge costs at
    least w_length res > 0. Runs in scipy's compiled Dijkstra on the reversed graph."""
    nx, ny = free.shape
    idx = np.arange(nx * ny).reshape(nx, ny)
    rows, cols, weights = [], [], []
    for dx, dy in MOVES8:
        # edges s -> e with s = e + (dx, dy), both free; the reversed graph has e -> s
        e_sl = (slice(max(0, -dx), nx - max(0, dx)), slice(max(0, -dy), ny - max(0, dy)))
        s_sl = (slice(max(0, dx), nx - max(0, -dx)), slice(max(0, dy), ny - max(0, -dy)))
        ok = free[e_sl] & free[s_sl]
        diag = int(dx != 0 and dy != 0)
        rows.append(idx[e_sl][ok])
        cols.append(idx[s_sl][ok])
        weights.append(w_length * res * math.hypot(dx, dy) + into[diag][e_sl][ok])
    if not sources.any():
        return np.full((nx, ny), math.inf)
    graph = csr_matrix((np.concatenate(weights), (np.concatenate(rows), np.concatenate(cols))), shape=(nx * ny, nx * ny))
    dist = dijkstra(graph, directed=True, indices=idx[sources], min_only=True)
    return np.asarray(dist, dtype=float).reshape(nx, ny)


def _least_follower_clearance(cl: Array, offsets: Array, res: float, stall_tol: float) -> Array:
    """An upper bound (nx, ny) of the least follower clearance at the end of an edge into each cell
    in a formation with these offsets (N, 2), from the cells' own clearances cl (nx, ny): a follower
    ends within stall_tol of its slot, and a slot's clearance is at most the clearance at the grid
    point nearest it plus the distance to that point (1-Lipschitz); inf where no slot lands on the grid."""
    nx, ny = cl.shape
    out = np.full((nx, ny), np.inf)
    for off in offsets[1:]:
        kx, ky = round(float(off[0]) / res), round(float(off[1]) / res)
        r = math.hypot(float(off[0]) - res * kx, float(off[1]) - res * ky)
        if abs(kx) >= nx or abs(ky) >= ny:
            continue
        dst = (slice(max(0, -kx), nx - max(0, kx)), slice(max(0, -ky), ny - max(0, ky)))
        src = (slice(max(0, kx), nx - max(0, -kx)), slice(max(0, ky), ny - max(0, -ky)))
        out[dst] = np.minimum(out[dst], cl[src] + r)
    return out + stall_tol


def _phi(a: Array, lam: float) -> Array:
    """min over m of a e^{-a m} + lam m, for a > 0."""
    return (lam / a) * (1.0 + np.log(a * a / lam))


class Stopped(Exception):
    """A long preparation (the heuristic's grid) ran past the deadline or was cancelled."""

    def __init__(self, status: Status) -> None:
        super().__init__(status)
        self.status = status


def _go_on(deadline: Deadline | None) -> None:
    """Raise Stopped when the deadline says stop (between the phases of a long preparation)."""
    status = deadline.check() if deadline is not None else None
    if status is not None:
        raise Stopped(status)


def leader_cost_to_go(
    model: Model,
    anchor: Array,
    goal: Array,
    res: float,
    tol: float,
    weights: Weights,
    team: TeamShapes | None = None,
    home: tuple[int, int] = (0, 0),
    deadline: Deadline | None = None,
) -> CostToGo:
    """Heuristic: leader-only cost-to-go on the grid (backward Dijkstra from every cell within `tol`
    of the goal). A cell is open when the leader's box fits there (clearance >= c_s, inside the
    bounds); an edge is open when both its cells are, a relaxation of the formation problem (a
    feasible formation path moves its leader along such cells).

    Edge cost into cell q: w_L L + lambda_2 min(a_q exp(-a_q L), exp(-L)), with a_q = (o_s -
    min(c_leader(q), o_s))/o_s. Since min c_o <= the leader's clearance, a is in [a_q, 1], where
    a exp(-a L) is least at an end (it grows while a L < 1, then falls).
    Decision: m = mean(c - c^P) <= L holds when every robot moves at most L (all free-space edges);
    an edge whose followers travel further while re-settling can cost less, so A* is then
    bounded-suboptimal rather than exact. Cells that cannot reach the goal are absent.

    With `team` (the planner's formations) two things join in. A cell is open only if some formation
    could end an edge there: a successful edge ends with every follower within stall_tol of its
    slot, and no robot of the search ever stands in an obstacle (the start is free and the back-off
    never lowers a clearance below min(c_s, where it was)), so each slot's clearance is above
    -stall_tol (1-Lipschitz). The start's cell `home` stays open (a replan's team may stand out of
    formation). And the clearance-budget bound of `CostToGo`, with c_goal the largest over the goal
    formations of the mean over robots of min(o_s, clearance at the goal's slot + tol + stall_tol).

    The grid's points are anchor + res (i, j): A* anchors its lattice at the goal (astar.py),
    RRT*'s guide path at the start.

    With `deadline`, raises Stopped between its phases once the deadline says stop (on a fine grid
    over a large world the phases take seconds each).
    """
    (x0, y0), (x1, y1) = model.world.bounds
    ix0, ix1 = math.floor((x0 - anchor[0]) / res), math.ceil((x1 - anchor[0]) / res)
    iy0, iy1 = math.floor((y0 - anchor[1]) / res), math.ceil((y1 - anchor[1]) / res)
    gx, gy = np.meshgrid(np.arange(ix0, ix1 + 1), np.arange(iy0, iy1 + 1), indexing="ij")
    pts = anchor + res * np.stack([gx.ravel(), gy.ravel()], axis=1).astype(float)
    free = model.world.in_bounds(pts)
    o_s = model.safety.o_s
    _go_on(deadline)
    if model.world.n_obstacles:
        cl = model.world.clearance(pts)
        _go_on(deadline)
        free &= cl >= model.clear.c_s
        a_cell = ((o_s - np.minimum(cl, o_s)) / o_s).reshape(gx.shape)
    else:
        a_cell = np.zeros(gx.shape)
    nx, ny = gx.shape
    if team is not None and model.world.n_obstacles:
        # cells where no formation's slots all lie less than stall_tol deep in an obstacle are closed;
        # and where every formation that fits has a slot near an obstacle, a is larger than the leader's
        at_home = (gx.ravel() == home[0]) & (gy.ravel() == home[1])
        fits = np.zeros(free.shape, dtype=bool)
        a_team = np.full(free.shape, np.inf)
        cand = np.nonzero(free)[0]
        for offs in team.offsets:
            slots = pts[cand][:, None, :] + offs[None]  # (P, N, 2)
            deep = model.world.closer_than(slots.reshape(-1, 2), -team.stall_tol).reshape(slots.shape[:2]).any(axis=1)
            ok = cand[~deep]
            fits[ok] = True
            least = np.minimum(cl, _least_follower_clearance(cl.reshape(nx, ny), offs, res, team.stall_tol).ravel())
            a_team[ok] = np.minimum(a_team[ok], (o_s - np.minimum(least[ok], o_s)) / o_s)
            _go_on(deadline)
        free &= fits | at_home
        a_cell = np.maximum(a_cell, np.where(np.isfinite(a_team), a_team, 0.0).reshape(nx, ny))
    free_grid = free.reshape(nx, ny)
    near_goal = (np.linalg.norm(pts - goal, axis=1) <= tol).reshape(nx, ny) & free_grid
    w_o = weights.obstacle
    # a e^{-a L} is unimodal in a (it falls once a L > 1, as for diagonal moves with a near 1): over
    # a in [a_q, 1] its least value is at an end
    base_into = tuple(w_o * np.minimum(a_cell * np.exp(-a_cell * res * f), math.exp(-res * f)) for f in (1.0, math.sqrt(2)))
    dists = [grid_dijkstra(free_grid, near_goal, res, weights.length, base_into)]
    _go_on(deadline)
    slopes: list[float] = []
    c_goal = o_s
    a_min = float(a_cell[free_grid].min()) if free_grid.any() else 0.0
    if team is not None and team.goal_offsets and model.world.n_obstacles and w_o > 0 and a_min > 1e-6:
        slots = np.asarray(goal, dtype=float) + np.array(team.goal_offsets)  # (F, N, 2)
        cl_slots = model.world.clearance(slots.reshape(-1, 2)).reshape(slots.shape[:2])
        c_goal = float(np.max(np.mean(np.minimum(o_s, cl_slots + tol + team.stall_tol), axis=1)))
        a_safe = np.where(free_grid, a_cell, 1.0)
        for lam in _LAMBDAS:
            psi = np.minimum(_phi(a_safe, lam), _phi(np.ones(1), lam))
            if float(psi.min()) < 0.0:
                continue
            dists.append(grid_dijkstra(free_grid, near_goal, res, weights.length, (w_o * psi, w_o * psi)))
            slopes.append(w_o * lam)
            _go_on(deadline)
    return CostToGo(np.stack(dists, axis=-1).tolist(), (ix0, iy0), tuple(slopes), c_goal, o_s)


def leader_guide_path(
    model: Model, start: Array, goal: Array, tol: float, weights: Weights, res: float, deadline: Deadline | None = None
) -> list[Array]:
    """The leader-only shortest grid path from start towards the goal (descending the cost-to-go),
    or [] when there is none. Used to bias RRT* samples through narrow passages. Raises Stopped
    (see leader_cost_to_go)."""
    h = leader_cost_to_go(model, start, goal, res, tol, weights, deadline=deadline)
    cell = (0, 0)
    if cell not in h:
        return []
    out = [start.copy()]
    while h.base(cell) > 0:
        nxt = min(((cell[0] + dx, cell[1] + dy) for dx, dy in MOVES8), key=h.base)
        if h.base(nxt) >= h.base(cell):
            break
        cell = nxt
        out.append(start + res * np.array(cell, dtype=float))
    return out


# --- the final re-simulation pass --------------------------------------------------------------------


@dataclass(frozen=True)
class PathNode:
    """A node of a found path: leader position, formation name/scale and agent-order offsets; and
    the search's prediction of the robots there (x, clearances c_o), when the search kept it."""

    p: Array
    name: str
    scale: float
    offsets: Array
    beta: float
    x: Array | None = None
    c_o: Array | None = None


SEGMENT_STEP = 0.05  # m between the points at which a straight move of the team is checked


def segment_safe(xa: Array, xb: Array, model: Model, step: float = SEGMENT_STEP) -> bool:
    """Is straight-line motion of every robot from xa to xb (N, 2) collision-free (boxes vs obstacles,
    boxes vs boxes, inside the bounds)? Sampled finely with a convexity margin (compiled:
    formation.kernels.edge.segment_safe)."""
    w = model.world
    obs, poly, box = w.kernel_arrays
    return bool(
        edge_kernel.segment_safe(
            np.ascontiguousarray(xa, dtype=float), np.ascontiguousarray(xb, dtype=float), w.robot.diagonal, obs, poly, box, step
        )
    )


class TreeNode(Protocol):
    """What both planners' nodes carry: leader position, formation variant index, offsets, the
    predicted robots and their clearances, parent."""

    @property
    def p(self) -> Array: ...
    @property
    def v(self) -> int: ...
    @property
    def tau(self) -> Array: ...
    @property
    def x(self) -> Array: ...
    @property
    def c_o(self) -> Array: ...
    @property
    def parent(self) -> int: ...


def trace_path(nodes: Sequence[TreeNode], last: int, variants: Sequence[Formation]) -> tuple[list[int], list[PathNode]]:
    """Node indices from the root to `last`, and the path they form."""
    chain = []
    i = last
    while i >= 0:
        chain.append(i)
        i = nodes[i].parent
    chain.reverse()
    path = []
    for i in chain:
        nd, f = nodes[i], variants[nodes[i].v]
        path.append(PathNode(nd.p, f.name, f.scale, nd.tau, f.beta, nd.x, nd.c_o))
    return chain, path


def verify_path(
    x0: Array, path: list[PathNode], goal: Array, model: Model, weights: Weights
) -> tuple[bool, str, list[Waypoint], CostBreakdown, int]:
    """The final pass for a found path: append an exact-goal tail when the goal is not a node and the
    tail is feasible, re-simulate, and drop the tail again if only the tail fails. The path's nodes carry
    the search's states (trace_path). Returns resimulate's tuple (the index of the failing node is
    within the path without the tail when < len(path))."""
    n = len(path)
    end = path[-1]
    full = list(path)
    assert end.x is not None and end.c_o is not None, "the path's last node carries the search's state"
    if float(np.linalg.norm(end.p - goal)) > 1e-9 and simulate_edge(end.x, goal, end.offsets, model, c_start=end.c_o).ok:
        full.append(PathNode(goal.copy(), end.name, end.scale, end.offsets, end.beta))
    ok, why, wps, cost, k = resimulate(x0, full, model, weights)
    if not ok and k >= n:  # only the exact-goal tail failed: stop at the last node
        ok, why, wps, cost, k = resimulate(x0, full[:n], model, weights)
    if ok:
        bad = fcl_violation(wps, model)
        if bad is not None:  # FCL is the source of truth; the analytic geometry should never disagree
            return False, f"FCL rejects the plan: {bad}", wps, cost, n - 1 if n >= 2 else n  # blame the last edge
    return ok, why, wps, cost, k


def fcl_violation(wps: list[Waypoint], model: Model) -> str | None:
    """The first waypoint where FCL finds a robot box in an obstacle box, or None."""
    if not model.world.n_obstacles:
        return None
    teams = [w.positions() for w in wps]
    hit = FclWorld(model.world).first_collision(teams)
    if hit is None:
        return None
    i, a = hit
    p = teams[i][a]
    return f"waypoint {i}: agent {a} at ({p[0]:.3f}, {p[1]:.3f}) intersects an obstacle"


def _thin(states: list[Array], model: Model, spacing: float) -> list[Array]:
    """Keep states so that consecutive kept ones are <= spacing apart per robot and straight-line
    safe (`segment_safe`), else every controller step between them (compiled: formation.kernels.edge.thin)."""
    w = model.world
    obs, poly, box = w.kernel_arrays
    idx = edge_kernel.thin(np.ascontiguousarray(np.stack(states)), spacing, w.robot.diagonal, obs, poly, box, SEGMENT_STEP)
    return [states[i] for i in idx.tolist()]


_JOIN_TOL = 1e-9  # m: a search state this close to the true one starts the true edge (see resimulate)


def resimulate(
    x0: Array, path: list[PathNode], model: Model, weights: Weights, spacing: float = 0.3
) -> tuple[bool, str, list[Waypoint], CostBreakdown, int]:
    """Re-simulate the chosen path with the full controller (METHOD decision: costs are
    path-dependent, so the reply's followers and costs come from this pass; the plan is rejected
    if it fails). Returns (ok, reason, waypoints, cost, index of the failing path node).

    The edges run speculatively in one batch, each from the search's prediction of its start
    (PathNode.x, c_o). The controller is deterministic and a batched run steps each edge as a run of
    its own would, so where that start is within _JOIN_TOL (1e-9 m) of the state the edge before
    really ends in, the batched run is taken; an edge whose start differs more (the search took a
    closed-form shortcut there) is run again from the true state. The tolerance is the prediction
    cache's own (its keys are rounded to 1e-9 m). Such a junction is a jump of at most 1e-9 m, yet the
    barrier law's back-off can turn it into centimetres a few edges later: the reply is then a
    controller trajectory from a start 1e-9 m away from the strictly sequential one, not that one.
    Settling in free space completes analytically, as in the search."""
    x = np.array(x0, dtype=float)
    cost = CostBreakdown()
    c_prev = model.world.clearance(x)
    first = path[0]
    wps = [Waypoint((float(x[0, 0]), float(x[0, 1])), first.name, first.scale, first.offsets, x[1:].copy())]
    ks = [k for k in range(1, len(path)) if path[k - 1].x is not None]
    reqs = [EdgeRequest(np.asarray(path[k - 1].x), path[k].p, path[k].offsets, path[k - 1].c_o) for k in ks]
    ahead = dict(zip(ks, simulate_edges(reqs, model, record=True, allow_fast=False, snap=True), strict=True))
    for k in range(1, len(path)):
        prev, node = path[k - 1], path[k]
        out = ahead.get(k)
        if out is None or prev.x is None or not np.allclose(prev.x, x, rtol=0.0, atol=_JOIN_TOL):
            out = simulate_edge(x, node.p, node.offsets, model, c_start=c_prev, record=True, allow_fast=False, snap=True)
        if not out.ok:
            return False, f"edge {k} to ({node.p[0]:.2f}, {node.p[1]:.2f}) failed on re-simulation: {out.reason}", wps, cost, k
        switched = shape_key(prev.name, prev.scale) != shape_key(node.name, node.scale)
        e = edge_cost(
            float(np.linalg.norm(node.p - prev.p)), out.x, node.offsets, node.beta, out.c_o, c_prev, model.safety.o_s, switched, weights
        )
        cost = cost.add(e)
        for s in _thin(out.states, model, spacing)[1:]:
            wps.append(Waypoint((float(s[0, 0]), float(s[0, 1])), node.name, node.scale, node.offsets, s[1:].copy()))
        x, c_prev = out.x, out.c_o
    return True, "", wps, cost, len(path)
