"""A* over (cell, shape, scale) with follower prediction (paper Sec. II-B/C; Hart, Nilsson, Raphael 1968).

Lazy A*: a successor is queued with the lower bound g + w_L L (+ w_s for a switch) and its edge
(the barrier-controller prediction) is evaluated only when it is popped, so most switch edges in
open space are never simulated; edges popped together are predicted in one
compiled call. The octile heuristic is admissible because every other cost term is
>= 0 (g_o after clipping, METHOD.md).
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from formation.planning.cost_to_go import TeamShapes, leader_cost_to_go
from formation.planning.final_pass import trace_path, verify_path
from formation.planning.prediction import assign_slots, predict
from formation.planning.problem import Deadline, PlanResult, PlanStats, Problem, Progress, Stopped, formation_fits, initial_state

Array = NDArray[np.float64]
_Key = tuple[int, int, int]  # (cell x, cell y, formation variant)
_MOVES = [(1, 0), (-1, 0), (0, 1), (0, -1), (1, 1), (1, -1), (-1, 1), (-1, -1)]
_OCTILE_MAX = math.sqrt(4 - 2 * math.sqrt(2))  # max of octile / euclidean
_START: _Key = (0, 0, -1)  # the key of a start off the lattice or whose followers stand away from their slots
_SNAP_MOVES = ((0, 0), *_MOVES)  # from a start off the lattice: into its nearest cell as well
_FORMED_TOL = 0.05  # m: followers this close to their slots stand in formation


_STOPPED = {
    "timeout": "the time limit ran out while the heuristic's grid was built (resolution {res} m; a coarser grid is faster)",
    "cancelled": "planning was cancelled",
}


@dataclass(frozen=True)
class AStarOptions:
    """resolution: grid step (m); scales: scale levels per shape from 1 down to min_scale;
    max_nodes: expansion budget; resim_retries: searches re-run after a failed final pass;
    batch: lazy edges popped together (within batch_window of the best f) and predicted together in
    one compiled call (which costs little more than a single edge); expand_batch: nodes expanded
    together (within batch_window of the best f), so that their successors are predicted together
    (nodes closed early are re-opened by a cheaper path);
    heuristic_weight: epsilon of weighted A* (1 = A*; epsilon > 1 expands fewer states and
    returns a plan costing at most epsilon times the optimum);
    switch_clearance: shape switches are offered where some robot is closer than this (m) to an
    obstacle, and anywhere towards a required goal formation. Decision: in open space the paper's
    costs barely tell shapes apart, so a switch there only adds w_s and triples the states.
    """

    resolution: float = 0.5
    scales: int = 1
    max_nodes: int = 200_000
    progress_every: int = 50
    resim_retries: int = 3
    switch_clearance: float = 2.0
    batch: int = 200
    heuristic_weight: float = 1.0
    batch_window: float = 0.5
    expand_batch: int = 32

    def __post_init__(self) -> None:
        if not (math.isfinite(self.resolution) and self.resolution > 0):
            raise ValueError(f"resolution must be finite and > 0, got {self.resolution}")
        if not (math.isfinite(self.batch_window) and self.batch_window >= 0):
            raise ValueError(f"batch_window must be finite and >= 0, got {self.batch_window}")
        if not (math.isfinite(self.heuristic_weight) and self.heuristic_weight >= 1.0):
            raise ValueError(f"heuristic_weight must be >= 1, got {self.heuristic_weight}")
        if self.scales < 1 or self.max_nodes < 1 or self.batch < 1 or self.expand_batch < 1:
            raise ValueError("scales, max_nodes, batch and expand_batch must be >= 1")


TEAM_BLOCKED = (
    "Either no allowed formation (at the scales allowed) fits some passage on the way, or the passage lies off"
    " or is narrower than this grid lets A* use (try a finer planner.resolution). Shapes keep the world's axes:"
    " 'column' is single file along x and 'line' along y; for a passage along another direction define a turned"
    " copy ([formations] define, yaw in radians)"
)


class _Nodes:
    """The search's nodes as arrays (grown by doubling): predicted robots x (N, 2), their
    clearances c (N,) and slot offsets tau (N, 2) per node; the rest in lists."""

    def __init__(self, n: int) -> None:
        self.x = np.zeros((64, n, 2))
        self.c = np.zeros((64, n))
        self.tau = np.zeros((64, n, 2))
        self.cell: list[tuple[int, int]] = []
        self.v: list[int] = []
        self.p: list[Array] = []
        self.g: list[float] = []
        self.parent: list[int] = []
        self.key: list[_Key] = []
        self.mean_c: list[float] = []  # mean clipped clearance, what the heuristic needs of a state

    def __len__(self) -> int:
        return len(self.g)

    def add(
        self, cell: tuple[int, int], v: int, p: Array, x: Array, tau: Array, c: Array, g: float, parent: int, key: _Key, mean_c: float
    ) -> int:
        i = len(self.g)
        if i == self.x.shape[0]:
            self.x, self.c, self.tau = (np.concatenate([a, np.zeros_like(a)]) for a in (self.x, self.c, self.tau))
        self.x[i], self.c[i], self.tau[i] = x, c, tau
        self.cell.append(cell)
        self.v.append(v)
        self.p.append(p)
        self.g.append(g)
        self.parent.append(parent)
        self.key.append(key)
        self.mean_c.append(mean_c)
        return i

    def path_nodes(self) -> list[_PathView]:
        return [_PathView(self, i) for i in range(len(self.g))]


@dataclass(frozen=True)
class _PathView:
    """One node seen as a TreeNode (trace_path's)."""

    nodes: _Nodes
    i: int

    @property
    def p(self) -> Array:
        return self.nodes.p[self.i]

    @property
    def v(self) -> int:
        return self.nodes.v[self.i]

    @property
    def tau(self) -> Array:
        return self.nodes.tau[self.i]

    @property
    def x(self) -> Array:
        return self.nodes.x[self.i]

    @property
    def c_o(self) -> Array:
        return self.nodes.c[self.i]

    @property
    def parent(self) -> int:
        return self.nodes.parent[self.i]


def plan(
    problem: Problem,
    options: AStarOptions | None = None,
    deadline: Deadline | None = None,
    progress: Callable[[Progress], None] | None = None,
) -> PlanResult:
    """Plan with A*; see the module docstring. Returns a PlanResult (never raises on no path)."""
    options = options or AStarOptions()
    deadline = deadline or Deadline()
    blocked: set[tuple[_Key, _Key]] = set()
    total = PlanStats()
    result: PlanResult | None = None
    for attempt in range(options.resim_retries + 1):
        result, failed_edge = _search(problem, options, deadline, progress, blocked)
        s = result.stats
        total = PlanStats(
            time_s=deadline.elapsed(),
            nodes_expanded=total.nodes_expanded + s.nodes_expanded,
            edges_evaluated=total.edges_evaluated + s.edges_evaluated,
            fast_edges=total.fast_edges + s.fast_edges,
            iterations=attempt + 1,
            first_solution_s=total.first_solution_s or s.first_solution_s,
            first_solution_cost=total.first_solution_cost or s.first_solution_cost,
            resim_attempts=attempt + 1,
        )
        if failed_edge is None:
            break
        blocked.add(failed_edge)
    assert result is not None
    return replace(result, stats=total)


def _search(
    problem: Problem,
    options: AStarOptions,
    deadline: Deadline,
    progress: Callable[[Progress], None] | None,
    blocked: set[tuple[_Key, _Key]],
) -> tuple[PlanResult, tuple[_Key, _Key] | None]:
    model, weights = problem.model, problem.weights
    x0, f0, bad = initial_state(problem)
    if bad is not None:
        return replace(bad, algorithm="astar"), None
    variants = problem.variants(options.scales)
    vindex = {f.key: i for i, f in enumerate(variants)}
    res = options.resolution
    start = np.asarray(problem.start, dtype=float)
    goal = np.asarray(problem.goal, dtype=float)
    # The lattice is anchored at the goal, not at the start: a replan from wherever the team stands
    # then searches the same lattice as the plan before it, and a start off the lattice (a leader
    # 0.4 m beside the passage's centre line) does not shift every cell off a passage that only the
    # lattice through the goal threads. The start joins the lattice through its nearest cell.
    cell0 = (round(float(start[0] - goal[0]) / res), round(float(start[1] - goal[1]) / res))
    on_lattice = float(np.linalg.norm(goal + res * np.array(cell0, dtype=float) - start)) <= 1e-9
    ends = tuple(f.offsets for f in variants if problem.goal_formation is None or f.name == problem.goal_formation)
    team = TeamShapes(tuple(f.offsets for f in variants), ends, model.control.stall_tol)
    try:
        h2d = leader_cost_to_go(model, goal, goal, res, problem.goal_tolerance, weights, team, home=cell0, deadline=deadline)
    except Stopped as e:
        why = _STOPPED[e.status].format(res=res)
        return PlanResult(e.status, "astar", why, stats=PlanStats(time_s=deadline.elapsed())), None
    w_len, w_f, w_o, w_s = weights.length, weights.formation, weights.obstacle, weights.switch
    eps = options.heuristic_weight
    goal_name = problem.goal_formation
    names = [f.name for f in variants]
    betas = [f.beta for f in variants]

    def h(cell: tuple[int, int], v: int, mean_c: float) -> float:
        """A lower bound of the cost to the goal from the leader at the cell in variant v, for robots
        of mean clipped clearance mean_c (the state's own, or its parent's for an edge not yet
        predicted: the bound then covers the edge and what follows it, see CostToGo)."""
        hv = eps * h2d(cell, mean_c)
        if goal_name is not None and names[v] != goal_name:
            hv += w_s
        return hv

    # The start's followers take the slots nearest them. A team out of formation (a replan from where
    # it stands) starts from a node of its own key: the lattice state (start cell, shape) is then
    # still open to the formed team, e.g. after backing off a cell to re-form before a passage. A
    # start of that kind moves to a neighbour cell (its settle phase forms the team up) and does not
    # switch in place.
    tau0 = assign_slots(x0, f0.offsets)
    formed = float(np.max(np.linalg.norm(x0 - x0[0] - tau0, axis=1))) <= _FORMED_TOL
    v0 = vindex[f0.key]
    key0 = (cell0[0], cell0[1], v0) if formed and on_lattice else _START
    nodes = _Nodes(x0.shape[0])
    c_start = model.world.clearance(x0)
    nodes.add(cell0, v0, start, x0, tau0, c_start, 0.0, -1, key0, h2d.mean_clearance(c_start))
    best_g: dict[_Key, float] = {key0: 0.0}
    # key -> g when expanded; a key is expanded again only when a cheaper path to it turns up (possible
    # because a round expands nodes a little above the minimum f, see below)
    closed: dict[_Key, float] = {}

    def is_closed(key: _Key, g: float) -> bool:
        return closed.get(key, math.inf) <= g + 1e-12

    seq = 0
    # heap entries: (f, -g, seq, parent_id, child cell, child variant, evaluated node id or -1); ties go deeper
    heap: list[tuple[float, float, int, int, tuple[int, int], int, int]] = [(h(cell0, v0, nodes.mean_c[0]), 0.0, 0, -1, cell0, v0, 0)]
    expanded = edges = fast = 0
    tree: list[tuple[tuple[float, float], tuple[float, float], str]] = []
    goal_xy, tol = (float(goal[0]), float(goal[1])), problem.goal_tolerance

    def is_goal(nid: int) -> bool:
        p = nodes.p[nid]
        return math.hypot(float(p[0]) - goal_xy[0], float(p[1]) - goal_xy[1]) <= tol and (
            goal_name is None or names[nodes.v[nid]] == goal_name
        )

    def stale(nid: int) -> bool:
        key, g = nodes.key[nid], nodes.g[nid]
        return best_g.get(key, math.inf) < g - 1e-12 or is_closed(key, g)

    def evaluate(batch: list[tuple[int, tuple[int, int], int, float]]) -> None:
        """Predict the lazy edges (parent id, child cell, child variant, lower-bound g) in one
        compiled call and queue the children that improve on what is known."""
        nonlocal edges, fast, seq
        jobs = []
        for bpid, bcell, bv, g_lb in batch:
            bkey = (bcell[0], bcell[1], bv)
            if is_closed(bkey, g_lb) or (nodes.key[bpid], bkey) in blocked:
                continue
            switched = bv != nodes.v[bpid]
            tau = assign_slots(nodes.x[bpid], variants[bv].offsets) if switched else nodes.tau[bpid]
            jobs.append((bpid, bcell, bv, bkey, goal + res * np.array(bcell, dtype=float), switched, tau))
        if not jobs:
            return
        pids = [j[0] for j in jobs]
        out = predict(
            model,
            nodes.x[pids],
            np.array([j[4] for j in jobs]),
            np.array([j[6] for j in jobs]),
            nodes.c[pids],
            np.array([betas[j[2]] for j in jobs]),
        )
        edges += len(jobs)
        fast += int(np.count_nonzero(out.fast))
        ok = out.ok
        for q, (bpid, bcell, bv, bkey, p, switched, tau) in enumerate(jobs):
            if not ok[q]:
                continue
            pp = nodes.p[bpid]
            dx, dy = float(p[0] - pp[0]), float(p[1] - pp[1])
            total = w_len * math.sqrt(dx * dx + dy * dy) + w_f * float(out.g[q, 0]) + w_o * float(out.g[q, 1]) + (w_s if switched else 0.0)
            g = nodes.g[bpid] + total
            if g >= best_g.get(bkey, math.inf) or is_closed(bkey, g):
                continue
            best_g[bkey] = g
            mean_c = float(out.g[q, 2])
            nid = nodes.add(bcell, bv, p, out.x[q], tau, out.c_o[q], g, bpid, bkey, mean_c)
            seq += 1
            heapq.heappush(heap, (g + h(bcell, bv, mean_c), -g, seq, bpid, bcell, bv, nid))

    (lo_x, lo_y), (hi_x, hi_y) = model.world.centre_box()

    def expand(nid: int) -> None:
        """Close a node and queue its successors lazily: 8 moves in the same formation, and switches in place."""
        nonlocal expanded, seq
        cell, v, g, key = nodes.cell[nid], nodes.v[nid], nodes.g[nid], nodes.key[nid]
        closed[key] = g
        mean_c = nodes.mean_c[nid]
        expanded += 1
        parent = nodes.parent[nid]
        if parent >= 0:
            a, b = nodes.p[parent], nodes.p[nid]
            tree.append(((float(a[0]), float(a[1])), (float(b[0]), float(b[1])), names[v]))
        if progress is not None and expanded % options.progress_every == 0:
            progress(Progress("astar", expanded, edges, None, deadline.elapsed()))
        off_lattice = nid == 0 and not on_lattice
        for dx, dy in _SNAP_MOVES if off_lattice else _MOVES:
            c2 = (cell[0] + dx, cell[1] + dy)
            k2 = (c2[0], c2[1], v)
            px, py = goal[0] + res * c2[0], goal[1] + res * c2[1]
            # the length term of the edge, a lower bound of its cost (from an off-lattice start, its true length)
            g2 = g + w_len * (math.hypot(px - start[0], py - start[1]) if off_lattice else res * math.hypot(dx, dy))
            if is_closed(k2, g2) or g2 >= best_g.get(k2, math.inf):
                continue
            if not (lo_x <= px <= hi_x and lo_y <= py <= hi_y):
                continue  # the leader's box would leave the bounds (World.in_bounds, per coordinate)
            seq += 1
            heapq.heappush(heap, (g2 + h(c2, v, mean_c), -g2, seq, nid, c2, v, -1))
        if key == _START:
            return  # switching in place would close the start cell's states for a team still out of formation
        near_clutter = float(nodes.c[nid].min()) < options.switch_clearance
        for v2 in range(len(variants)):
            k2 = (cell[0], cell[1], v2)
            g2 = g + w_s
            if v2 == v or is_closed(k2, g2) or g2 >= best_g.get(k2, math.inf):
                continue
            if not near_clutter and names[v2] != goal_name:
                continue
            if not formation_fits(nodes.p[nid], variants[v2], model):
                continue  # switching in place into slots that collide can only stall
            seq += 1
            heapq.heappush(heap, (g2 + h(cell, v2, mean_c), -g2, seq, nid, cell, v2, -1))

    status = None
    goal_id = -1
    while heap:
        status = deadline.check()
        if status is not None:
            break
        if expanded >= options.max_nodes:
            status = "no_path"
            break
        top = heapq.heappop(heap)
        f_top, neg_g, _, pid, cell, v, nid = top
        window = f_top + options.batch_window
        if nid < 0:  # lazy edges: predict this one and the lazy edges right behind it together
            # Evaluating an edge early only costs work, never correctness: expansions still happen in
            # f order. Look past evaluated nodes within a small f window to fill the batch.
            if is_closed((cell[0], cell[1], v), -neg_g):
                continue
            batch = [(pid, cell, v, -neg_g)]
            stash = []
            while heap and len(batch) < options.batch and heap[0][0] <= window:
                entry = heapq.heappop(heap)
                if entry[6] < 0:
                    batch.append((entry[3], entry[4], entry[5], -entry[1]))
                else:
                    stash.append(entry)
            for entry in stash:
                heapq.heappush(heap, entry)
            evaluate(batch)
            continue
        if stale(nid):
            continue
        if is_goal(nid):  # the goal is accepted only as the minimum of the queue
            goal_id = nid
            break
        # Expand the evaluated nodes within the window together (up to expand_batch), so their lazy
        # children are predicted in one batch. Expanding a node early never loses the optimum: a
        # cheaper path found later re-opens it, and the goal is only taken as the queue's minimum.
        group = [nid]
        stash = []
        while heap and len(group) < options.expand_batch and heap[0][0] <= window:
            entry = heapq.heappop(heap)
            if entry[6] < 0 or is_goal(entry[6]):
                stash.append(entry)
            elif not stale(entry[6]):
                group.append(entry[6])
        for entry in stash:
            heapq.heappush(heap, entry)
        for g_nid in group:
            expand(g_nid)
    else:
        status = "no_path"
    stats = PlanStats(time_s=deadline.elapsed(), nodes_expanded=expanded, edges_evaluated=edges, fast_edges=fast)
    if goal_id < 0:
        if status is None:
            status = "no_path"
        msg = {
            "no_path": f"A* expanded its budget of {options.max_nodes} states (max_nodes) without reaching the goal"
            if expanded >= options.max_nodes
            else f"A* exhausted {expanded} states at resolution {res} m without reaching the goal. {TEAM_BLOCKED}",
            "timeout": f"no path found within the time limit ({expanded} states expanded)",
            "cancelled": "planning was cancelled",
        }[status]
        return PlanResult(status, "astar", msg, stats=stats, tree=tuple(tree)), None
    chain, path = trace_path(nodes.path_nodes(), goal_id, variants)
    stats = replace(stats, first_solution_s=deadline.elapsed(), first_solution_cost=nodes.g[goal_id])
    ok, why, wps, cost, k = verify_path(x0, path, goal, model, weights)
    if not ok:
        if not 1 <= k < len(chain):  # nothing to block: give up
            return PlanResult("no_path", "astar", why, stats=stats, tree=tuple(tree)), None
        return PlanResult("no_path", "astar", why, stats=stats, tree=tuple(tree)), (nodes.key[chain[k - 1]], nodes.key[chain[k]])
    return PlanResult("ok", "astar", "", tuple(wps), cost, stats, tuple(tree)), None
