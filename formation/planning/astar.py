"""A* over (cell, shape, scale) with follower prediction (paper Sec. II-B/C; Hart, Nilsson, Raphael 1968).

Lazy A*: a successor is queued with the lower bound g + w_L L (+ w_s for a switch) and its edge
(the barrier-controller prediction) is evaluated only when it is popped, so most switch edges in
open space are never simulated. The octile heuristic is admissible because every other cost term is
>= 0 (g_o after clipping, METHOD.md).
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from formation.costs import CostBreakdown, edge_costs
from formation.planning.common import (
    Deadline,
    PlanResult,
    PlanStats,
    Problem,
    Progress,
    Stopped,
    TeamShapes,
    formation_fits,
    initial_state,
    leader_cost_to_go,
    trace_path,
    verify_path,
)
from formation.planning.prediction import EdgeOutcome, EdgePool, EdgeRequest, PredictionCache, assign_slots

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
    batch: lazy edges popped together (within batch_window of the best f) and started together in
    the pool of running predictions, one batched controller step per control period for all of
    them (a batched step costs little more than a single one); run_window: while edges run, the
    search goes on with the entries whose f is within run_window of the least lower bound of the
    running edges' f, so an edge that ends early is followed up without waiting for the slowest
    (0: strictly in f order; more: more work ahead of the order, fewer control periods); expand_batch: nodes
    expanded together (within batch_window of the best f), so that their successors start together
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
    run_window: float = 0.25

    def __post_init__(self) -> None:
        if not (math.isfinite(self.resolution) and self.resolution > 0):
            raise ValueError(f"resolution must be finite and > 0, got {self.resolution}")
        for name in ("batch_window", "run_window"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be finite and >= 0, got {v}")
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


@dataclass
class _Node:
    cell: tuple[int, int]
    v: int  # index into variants
    p: Array
    x: Array
    tau: Array
    c_o: Array
    g: float
    parent: int
    cost: CostBreakdown
    key: _Key = (0, 0, 0)

    def __post_init__(self) -> None:
        if self.key != _START:
            self.key = (self.cell[0], self.cell[1], self.v)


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
    o_s = model.safety.o_s
    cache = PredictionCache()
    ends = tuple(f.offsets for f in variants if problem.goal_formation is None or f.name == problem.goal_formation)
    team = TeamShapes(tuple(f.offsets for f in variants), ends, model.control.stall_tol)
    try:
        h2d = leader_cost_to_go(model, goal, goal, res, problem.goal_tolerance, weights, team, home=cell0, deadline=deadline)
    except Stopped as e:
        why = _STOPPED[e.status].format(res=res)
        return PlanResult(e.status, "astar", why, stats=PlanStats(time_s=deadline.elapsed())), None

    def h(cell: tuple[int, int], v: int, mean_c: float) -> float:
        """A lower bound of the cost to the goal from the leader at the cell in variant v, for robots
        of mean clipped clearance mean_c (the state's own, or its parent's for an edge not yet
        predicted: the bound then covers the edge and what follows it, see CostToGo)."""
        hv = options.heuristic_weight * h2d(cell, mean_c)
        if problem.goal_formation is not None and variants[v].name != problem.goal_formation:
            hv += weights.switch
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
    nodes = [_Node(cell0, v0, start, x0, tau0, model.world.clearance(x0), 0.0, -1, CostBreakdown(), key0)]
    best_g: dict[_Key, float] = {nodes[0].key: 0.0}
    # key -> g when expanded; a key is expanded again only when a cheaper path to it turns up (possible
    # because a round expands nodes a little above the minimum f, see below)
    closed: dict[_Key, float] = {}

    def is_closed(key: _Key, g: float) -> bool:
        return closed.get(key, math.inf) <= g + 1e-12

    seq = 0
    # heap entries: (f, -g, seq, parent_id, child cell, child variant, evaluated node id or -1); ties go deeper
    f_start = h(cell0, nodes[0].v, h2d.mean_clearance(nodes[0].c_o))
    heap: list[tuple[float, float, int, int, tuple[int, int], int, int]] = [(f_start, 0.0, 0, -1, cell0, nodes[0].v, 0)]
    expanded = edges = fast = 0
    tree: list[tuple[tuple[float, float], tuple[float, float], str]] = []

    def is_goal(node: _Node) -> bool:
        return float(np.linalg.norm(node.p - goal)) <= problem.goal_tolerance and (
            problem.goal_formation is None or variants[node.v].name == problem.goal_formation
        )

    def stale(nid: int) -> bool:
        node = nodes[nid]
        return best_g.get(node.key, math.inf) < node.g - 1e-12 or is_closed(node.key, node.g)

    pool = EdgePool(model, cache=cache)
    # edges being predicted: edge number -> ((parent id, child cell, child variant, child key, leader
    # target, switched, offsets), the lower bound of its f, which the A* order counts)
    running: dict[int, tuple[tuple[int, tuple[int, int], int, _Key, Array, bool, Array], float]] = {}

    def submit(batch: list[tuple[int, tuple[int, int], int, float, float]]) -> None:
        """Start predicting the lazy edges (parent id, child cell, child variant, lower-bound g and f);
        the batched run takes them in at its next step, and those answered at once are queued now."""
        nonlocal edges
        new = []
        for bpid, bcell, bv, g_lb, f_lb in batch:
            bkey = (bcell[0], bcell[1], bv)
            parent = nodes[bpid]
            if is_closed(bkey, g_lb) or (parent.key, bkey) in blocked:
                continue
            p = goal + res * np.array(bcell, dtype=float)
            switched = bv != parent.v
            tau = assign_slots(parent.x, variants[bv].offsets) if switched else parent.tau
            new.append(((bpid, bcell, bv, bkey, p, switched, tau), f_lb))
        first = pool.submitted
        answered = pool.submit([EdgeRequest(nodes[j[0]].x, j[4], j[6], nodes[j[0]].c_o) for j, _ in new])
        running.update(enumerate(new, start=first))
        edges += len(new)
        take(answered)

    def take(results: list[tuple[int, EdgeOutcome]]) -> None:
        """Queue the children of these predicted edges that improve on what is known."""
        nonlocal fast, seq
        done = []
        for number, out in results:
            job, _ = running.pop(number)
            fast += int(out.fast)
            if out.ok:
                done.append((job, out))
        if not done:
            return
        costs = edge_costs(
            [float(np.linalg.norm(j[4] - nodes[j[0]].p)) for j, _ in done],
            [o.x for _, o in done],
            [j[6] for j, _ in done],
            [variants[j[2]].beta for j, _ in done],
            [o.c_o for _, o in done],
            [nodes[j[0]].c_o for j, _ in done],
            o_s,
            [j[5] for j, _ in done],
            weights,
        )
        for ((bpid, bcell, bv, bkey, p, _switched, tau), out), e in zip(done, costs, strict=True):
            parent = nodes[bpid]
            g = parent.g + e.total
            if g >= best_g.get(bkey, math.inf) or is_closed(bkey, g):
                continue
            best_g[bkey] = g
            nodes.append(_Node(bcell, bv, p, out.x, tau, out.c_o, g, bpid, parent.cost.add(e)))
            seq += 1
            heapq.heappush(heap, (g + h(bcell, bv, h2d.mean_clearance(out.c_o)), -g, seq, bpid, bcell, bv, len(nodes) - 1))

    (lo_x, lo_y), (hi_x, hi_y) = model.world.centre_box()

    def expand(nid: int) -> None:
        """Close a node and queue its successors lazily: 8 moves in the same formation, and switches in place."""
        nonlocal expanded, seq
        node = nodes[nid]
        cell = node.cell
        closed[node.key] = node.g
        mean_c = h2d.mean_clearance(node.c_o)
        expanded += 1
        if node.parent >= 0:
            parent = nodes[node.parent]
            tree.append(((float(parent.p[0]), float(parent.p[1])), (float(node.p[0]), float(node.p[1])), variants[node.v].name))
        if progress is not None and expanded % options.progress_every == 0:
            progress(Progress("astar", expanded, edges, None, deadline.elapsed()))
        off_lattice = nid == 0 and not on_lattice
        for dx, dy in _SNAP_MOVES if off_lattice else _MOVES:
            c2 = (cell[0] + dx, cell[1] + dy)
            k2 = (c2[0], c2[1], node.v)
            px, py = goal[0] + res * c2[0], goal[1] + res * c2[1]
            # the length term of the edge, a lower bound of its cost (from an off-lattice start, its true length)
            g2 = node.g + weights.length * (math.hypot(px - start[0], py - start[1]) if off_lattice else res * math.hypot(dx, dy))
            if is_closed(k2, g2) or g2 >= best_g.get(k2, math.inf):
                continue
            if not (lo_x <= px <= hi_x and lo_y <= py <= hi_y):
                continue  # the leader's box would leave the bounds (World.in_bounds, per coordinate)
            seq += 1
            heapq.heappush(heap, (g2 + h(c2, node.v, mean_c), -g2, seq, nid, c2, node.v, -1))
        if node.key == _START:
            return  # switching in place would close the start cell's states for a team still out of formation
        near_clutter = float(node.c_o.min()) < options.switch_clearance
        for v2 in range(len(variants)):
            k2 = (cell[0], cell[1], v2)
            g2 = node.g + weights.switch
            if v2 == node.v or is_closed(k2, g2) or g2 >= best_g.get(k2, math.inf):
                continue
            if not near_clutter and variants[v2].name != problem.goal_formation:
                continue
            if not formation_fits(node.p, variants[v2], model):
                continue  # switching in place into slots that collide can only stall
            seq += 1
            heapq.heappush(heap, (g2 + h(cell, v2, mean_c), -g2, seq, nid, cell, v2, -1))

    status = None
    goal_id = -1
    while heap or running:
        status = deadline.check()
        if status is not None:
            break
        if expanded >= options.max_nodes:
            status = "no_path"
            break
        # The queue's order counts the edges being predicted at their lower bound f. Nothing within the
        # window of the least f: step the running edges (one control period; those that end queue
        # their children). Otherwise go on while they run: the edges that end early, most of them,
        # let the search go on instead of waiting for the slowest edge in a batch.
        f_run = min(f for _, f in running.values()) if running else math.inf
        if not heap or heap[0][0] > f_run + options.run_window:
            take(pool.tick())
            continue
        top = heapq.heappop(heap)
        f_top, neg_g, _, pid, cell, v, nid = top
        window = f_top + options.batch_window
        if nid < 0:  # lazy edges: start this one and the lazy edges right behind it together
            # Evaluating an edge early only costs work, never correctness: expansions still happen in
            # f order. Look past evaluated nodes within a small f window to fill the batch.
            if is_closed((cell[0], cell[1], v), -neg_g):
                continue
            batch = [(pid, cell, v, -neg_g, f_top)]
            stash = []
            while heap and len(batch) < options.batch and heap[0][0] <= window:
                entry = heapq.heappop(heap)
                if entry[6] < 0:
                    batch.append((entry[3], entry[4], entry[5], -entry[1], entry[0]))
                else:
                    stash.append(entry)
            for entry in stash:
                heapq.heappush(heap, entry)
            submit(batch)
            continue
        if stale(nid):
            continue
        if is_goal(nodes[nid]):  # the goal is accepted only as the minimum of the queue
            if f_top > f_run:  # an edge being predicted may still lead somewhere cheaper
                heapq.heappush(heap, top)
                take(pool.tick())
                continue
            goal_id = nid
            break
        # Expand the evaluated nodes within the window together (up to expand_batch), so their lazy
        # children are predicted in one batched run. Expanding a node early never loses the optimum:
        # a cheaper path found later re-opens it, and the goal is only taken as the queue's minimum.
        group = [nid]
        stash = []
        while heap and len(group) < options.expand_batch and heap[0][0] <= window:
            entry = heapq.heappop(heap)
            if entry[6] < 0 or is_goal(nodes[entry[6]]):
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
    chain, path = trace_path(nodes, goal_id, variants)
    last = nodes[goal_id]
    stats = replace(stats, first_solution_s=deadline.elapsed(), first_solution_cost=last.g)
    ok, why, wps, cost, k = verify_path(x0, path, goal, model, weights)
    if not ok:
        if not 1 <= k < len(chain):  # nothing to block: give up
            return PlanResult("no_path", "astar", why, stats=stats, tree=tuple(tree)), None
        a, b = nodes[chain[k - 1]], nodes[chain[k]]
        return PlanResult("no_path", "astar", why, stats=stats, tree=tuple(tree)), (
            a.key,
            b.key,
        )
    return PlanResult("ok", "astar", "", tuple(wps), cost, stats, tuple(tree)), None
