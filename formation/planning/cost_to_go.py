"""The search's cost-to-go: a leader-only grid Dijkstra that knows the team's shapes and the obstacle
cost (A*'s admissible heuristic), and the leader-only grid path that guides RRT*'s samples."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from formation.control import Model
from formation.params import Weights
from formation.planning.problem import Deadline, stop_if_due

Array = NDArray[np.float64]
MOVES8 = ((1, 0), (-1, 0), (0, 1), (0, -1), (1, 1), (1, -1), (-1, 1), (-1, -1))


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
        """The state's mean clipped clearance, what the bound needs of it (computed once per state;
        the edge kernel gives it of every edge it predicts)."""
        return float(np.mean(np.clip(c_o, 0.0, self.o_s)))

    def __call__(self, cell: tuple[int, int], mean_c: float) -> float:
        """The bound at `cell` (integer coordinates) for a state of mean clipped clearance mean_c;
        inf off the grid. (The search's hottest call: written out, the same arithmetic as
        max(base, budget_bound).)"""
        i, j = cell[0] - self.origin[0], cell[1] - self.origin[1]
        table = self.table
        if i < 0 or j < 0 or i >= len(table) or j >= len(table[0]):
            return math.inf
        row = table[i][j]
        base = row[0]
        if not base < math.inf:
            return math.inf
        if not self.slopes:
            return base
        budget = self.c_goal - mean_c
        best = -math.inf
        for q, k in enumerate(self.slopes, 1):
            v = row[q] - k * budget
            if v > best:
                best = v
        return best if best > base else base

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
    stop_if_due(deadline)
    if model.world.n_obstacles:
        cl = model.world.clearance(pts)
        stop_if_due(deadline)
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
            stop_if_due(deadline)
        free &= fits | at_home
        a_cell = np.maximum(a_cell, np.where(np.isfinite(a_team), a_team, 0.0).reshape(nx, ny))
    free_grid = free.reshape(nx, ny)
    near_goal = (np.linalg.norm(pts - goal, axis=1) <= tol).reshape(nx, ny) & free_grid
    w_o = weights.obstacle
    # a e^{-a L} is unimodal in a (it falls once a L > 1, as for diagonal moves with a near 1): over
    # a in [a_q, 1] its least value is at an end
    base_into = tuple(w_o * np.minimum(a_cell * np.exp(-a_cell * res * f), math.exp(-res * f)) for f in (1.0, math.sqrt(2)))
    dists = [grid_dijkstra(free_grid, near_goal, res, weights.length, base_into)]
    stop_if_due(deadline)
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
            stop_if_due(deadline)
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
