"""RRT* over (leader position, formation shape, scale) with the paper's clutter bias (Sec. II-C;
Karaman & Frazzoli; Perez et al. 2011).

- Clutter bias: a sample whose leader is free but whose followers collide is stored and re-tried with
  other shapes and smaller scales (pair distances stay above the safety distance); stored samples are
  re-explored with probability `clutter_bias`. The re-try moves the sample across the steering
  direction to where a formation fits (`retract`), so samples beside a narrow passage enter it.
- Two-direction check: choose-parent simulates Q -> P, rewiring simulates P -> Q. An edge travels in
  the formation of its end node, so with different shapes the two directions differ in feasibility
  and cost, and both are checked.
- After a first solution, samples are drawn from the informed ellipse (valid because every edge costs
  at least w_L times its length).
- Fewer switches: random sampling leaves short detours through a third shape (column -> rectangle
  -> circle at one spot). Before replying, a short stretch between two others is given the shape
  of the stretch before or after it, and the change is kept when the whole path, re-simulated,
  stays feasible and costs less (`prune_switches`, while the deadline allows).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import NDArray

from formation.control import Model
from formation.costs import CostBreakdown, EdgeCost
from formation.geometry import sq_norm
from formation.params import SEED_MAX
from formation.planning.cost_to_go import leader_guide_path
from formation.planning.final_pass import PathNode, trace_path, verify_path
from formation.planning.prediction import EdgeOutcome, assign_slots, predict
from formation.planning.problem import Deadline, PlanResult, PlanStats, Problem, Progress, Stopped, Waypoint, formation_fits, initial_state
from formation.planning.summary import runs
from formation.shapes import Formation, shape_key

Array = NDArray[np.float64]
_RETRACT_STEP = 0.05  # m, between the shifts a retraction tries
_GUIDE_REACH = 0.5  # m: a node this near a guide point has reached it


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


@dataclass(frozen=True)
class RRTStarOptions:
    """eta: steer length (m); goal_bias / clutter_bias: sampling probabilities; scales: scale
    levels per shape in [min_scale, 1]; keep_shape: probability a sample keeps its nearest node's
    formation (a random other shape is tried only where some robot is within switch_clearance of an
    obstacle, as in A*; the clutter bias re-tries shapes anywhere); max_iterations: sample budget;
    stop_at_first: return the first solution; refine_s: seconds of refinement after the first
    solution (inf: until the deadline or max_iterations); retire_after: failed extensions after which a node
    is no longer extended (it stays in the tree); retract: half-width (m) of the segment across the
    steering direction on which a sample whose formation does not fit is moved to where one fits
    (0: re-try the shapes at the sample only; this turns off the retraction alone, not the
    frontier guide or the re-use of nodes switched in place); prune_switches: the longest stretch
    (m of leader path) between two others that the final pass tries to give a neighbour's shape
    (0: off)."""

    eta: float = 2.0
    goal_bias: float = 0.1
    clutter_bias: float = 0.15
    guide_bias: float = 0.2
    guide_resolution: float = 0.25
    scales: int = 4
    keep_shape: float = 0.9
    switch_clearance: float = 2.0
    max_iterations: int = 2000
    max_parent_candidates: int = 6
    retire_after: int = 5
    stop_at_first: bool = False
    refine_s: float = math.inf
    informed: bool = True
    progress_every: int = 10
    retract: float = 0.6
    prune_switches: float = 3.0
    seed: int = 0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.eta) and self.eta > 0):
            raise ValueError(f"eta must be finite and > 0, got {self.eta}")
        for name in ("goal_bias", "clutter_bias", "keep_shape"):
            v = getattr(self, name)
            if not 0 <= v <= 1:
                raise ValueError(f"{name} must be in [0, 1], got {v}")
        if not 0 <= self.guide_bias <= 1:
            raise ValueError(f"guide_bias must be in [0, 1], got {self.guide_bias}")
        if self.goal_bias + self.clutter_bias + self.guide_bias > 1:
            raise ValueError("goal_bias + clutter_bias + guide_bias must not exceed 1")
        if not self.refine_s >= 0:
            raise ValueError(f"refine_s must be >= 0 seconds (inf: until the time limit), got {self.refine_s}")
        if not (math.isfinite(self.retract) and self.retract >= 0):
            raise ValueError(f"retract must be finite and >= 0, got {self.retract}")
        if not (math.isfinite(self.prune_switches) and self.prune_switches >= 0):
            raise ValueError(f"prune_switches must be finite and >= 0 m, got {self.prune_switches}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or not 0 <= self.seed <= SEED_MAX:
            raise ValueError(f"seed must be an integer in 0..{SEED_MAX}, got {self.seed!r}")
        if self.scales < 1 or self.max_iterations < 1 or self.max_parent_candidates < 1:
            raise ValueError("scales, max_iterations and max_parent_candidates must be >= 1")


@dataclass
class _Node:
    p: Array
    v: int
    x: Array
    tau: Array
    c_o: Array
    g: float
    parent: int
    children: set[int] = field(default_factory=set)


def plan(
    problem: Problem,
    options: RRTStarOptions | None = None,
    deadline: Deadline | None = None,
    progress: Callable[[Progress], None] | None = None,
) -> PlanResult:
    """Plan with RRT*; seeded by options.seed (same seed and problem -> same plan)."""
    options = options or RRTStarOptions()
    deadline = deadline or Deadline()
    model, weights = problem.model, problem.weights
    x0, f0, bad = initial_state(problem)
    if bad is not None:
        return PlanResult(bad.status, "rrtstar", bad.message, stats=PlanStats(time_s=deadline.elapsed()))
    rng = np.random.default_rng(options.seed)
    variants = problem.variants(options.scales)
    vindex = {f.key: i for i, f in enumerate(variants)}
    # re-try order for the clutter bias: shapes at scale 1 first, then smaller scales
    retry_order = sorted(range(len(variants)), key=lambda i: (-variants[i].scale, i))
    goal_vs = [i for i, f in enumerate(variants) if problem.goal_formation in (None, f.name)]
    unit_vs = [i for i, f in enumerate(variants) if f.scale == 1.0]  # smaller scales come from the clutter bias
    start = np.asarray(problem.start, dtype=float)
    goal = np.asarray(problem.goal, dtype=float)
    (bx0, by0), (bx1, by1) = model.world.bounds
    area = (bx1 - bx0) * (by1 - by0) - sum(b.size[0] * b.size[1] for b in model.world.obstacles)
    gamma = 1.1 * math.sqrt(3 * max(area, 1.0) / math.pi)
    # guide samples go one steer length past the furthest guide point a node has come near (the
    # tree's frontier along the guide), not anywhere along it: behind the frontier the tree is
    # already there, further ahead no node can reach in one extension
    guide = np.zeros((0, 2))
    if options.guide_bias > 0:
        try:
            guide_path = leader_guide_path(model, start, goal, problem.goal_tolerance, weights, options.guide_resolution, deadline)
        except Stopped as e:
            why = "planning was cancelled" if e.status == "cancelled" else "the time limit ran out while the guide path was made"
            return PlanResult(e.status, "rrtstar", why, stats=PlanStats(time_s=deadline.elapsed()))
        guide = np.array(guide_path).reshape(-1, 2)
    frontier = 0
    ahead = max(1, round(options.eta / options.guide_resolution))
    nodes = [_Node(start, vindex[f0.key], x0, assign_slots(x0, f0.offsets), model.world.clearance(x0), 0.0, -1)]
    pos = np.zeros((2 * options.max_iterations + 1, 2))
    pos[0] = start
    pool: list[Array] = []
    fails: dict[int, int] = {}
    switched: dict[tuple[int, int], int] = {}  # (node, variant) -> the node switched in place there
    place: dict[int, int] = {}  # a node switched in place -> the node whose place it shares
    resims = 0
    retired: set[int] = set()
    goal_nodes: list[int] = []
    edges = fast = 0
    first_s: float | None = None
    first_cost: float | None = None
    status = None
    it = 0

    def edges_from(jobs: list[tuple[int, Array, int, Array | None]]) -> list[tuple[EdgeOutcome, Array, EdgeCost] | None]:
        """Predict edges (from node i to q in variant v, offsets tau or assigned) in one compiled call."""
        nonlocal edges, fast
        if not jobs:
            return []
        taus = []
        for i, _, v, tau in jobs:
            src = nodes[i]
            if tau is None:
                tau = src.tau if v == src.v else assign_slots(src.x, variants[v].offsets)
            taus.append(tau)
        out = predict(
            model,
            np.stack([nodes[i].x for i, _, _, _ in jobs]),
            np.stack([q for _, q, _, _ in jobs]),
            np.stack(taus),
            np.stack([nodes[i].c_o for i, _, _, _ in jobs]),
            np.array([variants[v].beta for _, _, v, _ in jobs]),
        )
        edges += len(jobs)
        fast += int(np.count_nonzero(out.fast))
        res: list[tuple[EdgeOutcome, Array, EdgeCost] | None] = [None] * len(jobs)
        for k in np.nonzero(out.ok)[0].tolist():
            i, q, v, _ = jobs[k]
            dx, dy = float(q[0] - nodes[i].p[0]), float(q[1] - nodes[i].p[1])
            switched = variants[v].key != variants[nodes[i].v].key
            e = EdgeCost.of(math.sqrt(dx * dx + dy * dy), float(out.g[k, 0]), float(out.g[k, 1]), switched, weights)
            res[k] = (out.outcome(k, model), taus[k], e)
        return res

    def edge(i: int, q: Array, v: int, tau: Array | None = None) -> tuple[EdgeOutcome, Array, EdgeCost] | None:
        return edges_from([(i, q, v, tau)])[0]

    def add_node(parent: int, q: Array, v: int, out: EdgeOutcome, tau: Array, g: float) -> int:
        nonlocal frontier
        k = len(nodes)
        nodes.append(_Node(q, v, out.x, tau, out.c_o, g, parent))
        nodes[parent].children.add(k)
        pos[k] = q
        if len(guide):
            # only up to two steps ahead: where the guide comes back along the other side of a thin
            # wall, a node can be near a point far ahead that the tree has not reached
            reached = np.nonzero(sq_norm(guide[frontier : frontier + 2 * ahead + 1] - q) <= _GUIDE_REACH**2)[0]
            if reached.size:
                frontier += int(reached[-1])
        return k

    extracted: dict[tuple[int, int], tuple[bool, str, list[Waypoint], CostBreakdown]] = {}
    paths: dict[int, list[PathNode]] = {}  # goal node -> its path, as last extracted
    verify_s: dict[int, float] = {}  # goal node -> how long its final pass took
    rewired = 0  # parent changes so far: a path to a node is the same while this is

    def extract(gi: int) -> tuple[bool, str, list[Waypoint], CostBreakdown]:
        """The path to goal node gi (plus an exact-goal tail when feasible), re-simulated (once per
        node while no parent in the tree changes: the first solution is not re-run at the end)."""
        memo = extracted.get((gi, rewired))
        if memo is not None:
            return memo
        extracted[(gi, rewired)] = out = _extract(gi)
        return out

    def _extract(gi: int) -> tuple[bool, str, list[Waypoint], CostBreakdown]:
        nonlocal resims
        resims += 1
        chain, path = trace_path(nodes, gi, variants)
        paths[gi] = path
        t0 = deadline.elapsed()
        ok, why, wps, cost, k = verify_path(x0, path, goal, model, weights)
        verify_s[gi] = deadline.elapsed() - t0
        if not ok:
            # the tree's stored followers were optimistic here: retire this node's subtree
            stack = [chain[k]]
            while stack:
                n_ = stack.pop()
                pos[n_] = np.inf
                retired.add(n_)
                stack.extend(nodes[n_].children)
        return ok, why, wps, cost

    def failed(i: int) -> None:
        """Count a failed extension from node i; retire it from extension after retire_after."""
        fails[i] = fails.get(i, 0) + 1
        if fails[i] >= options.retire_after and i != 0:
            pos[i] = np.inf  # a dead end (e.g. wedged in a passage mouth): stop extending it

    def best_goal() -> float:
        return min((nodes[i].g for i in goal_nodes), default=math.inf)

    def sample() -> tuple[Array, int | None]:
        u = rng.random()
        if u < options.goal_bias:
            return goal.copy(), int(goal_vs[rng.integers(len(goal_vs))]) if problem.goal_formation else None
        if u < options.goal_bias + options.clutter_bias and pool:
            p = pool[int(rng.integers(len(pool)))] + rng.normal(0.0, 0.25, 2)
            return p, int(retry_order[int(rng.integers(len(retry_order)))])
        if u < options.goal_bias + options.clutter_bias + options.guide_bias and len(guide):
            return guide[min(frontier + ahead, len(guide) - 1)] + rng.normal(0.0, 0.3, 2), None
        c_best = best_goal()
        if options.informed and math.isfinite(c_best):
            c_min = float(np.linalg.norm(goal - start))
            a = 0.5 * c_best / weights.length
            bsq = max(a * a - 0.25 * c_min * c_min, 1e-12)
            for _ in range(20):
                r, th = math.sqrt(rng.random()), 2 * math.pi * rng.random()
                local = np.array([a * r * math.cos(th), math.sqrt(bsq) * r * math.sin(th)])
                ang = math.atan2(goal[1] - start[1], goal[0] - start[0])
                rot = np.array([[math.cos(ang), -math.sin(ang)], [math.sin(ang), math.cos(ang)]])
                p = 0.5 * (start + goal) + rot @ local
                if bx0 <= p[0] <= bx1 and by0 <= p[1] <= by1:
                    return p, None
        return np.array([rng.uniform(bx0, bx1), rng.uniform(by0, by1)]), None

    while it < options.max_iterations:
        status = deadline.check()
        if status is not None:
            break
        if first_s is not None and deadline.elapsed() - first_s >= options.refine_s:
            break  # refined for long enough: the caller (a team waiting to move) wants the plan now
        it += 1
        p, v_s = sample()
        n = len(nodes)
        d = np.linalg.norm(pos[:n] - p, axis=1)
        inear = int(np.argmin(d))
        dist = float(d[inear])
        if dist < 1e-9:
            continue
        q = nodes[inear].p + (p - nodes[inear].p) * min(1.0, options.eta / dist)
        if v_s is None:
            near_clutter = float(nodes[inear].c_o.min()) < options.switch_clearance
            keep = rng.random() < options.keep_shape or not near_clutter
            v_s = nodes[inear].v if keep else int(unit_vs[int(rng.integers(len(unit_vs)))])
        if not formation_fits(q, variants[v_s], model):
            leader_free = bool(model.world.in_bounds(q[None])[0]) and (
                not model.world.n_obstacles or float(model.world.clearance(q[None])[0]) >= model.clear.c_s
            )
            if leader_free and len(pool) < 500:
                pool.append(q.copy())  # clutter bias: the leader is free, its followers are not
            order = [v_s, *(v for v in retry_order if v != v_s)]
            heading = q - nodes[inear].p
            normal = np.array([-heading[1], heading[0]]) / max(float(np.linalg.norm(heading)), 1e-12)
            moved = retract(q, normal, [variants[v] for v in order], model, options.retract, _RETRACT_STEP)
            if moved is None:
                continue
            q, v_s = moved[0], order[moved[1]]
        r = min(gamma * math.sqrt(math.log(n + 1) / (n + 1)), options.eta)
        dq = np.linalg.norm(pos[:n] - q, axis=1)
        near = [int(i) for i in np.nonzero(dq <= max(r, 1e-9))[0]]
        if inear not in near:
            near.append(inear)
        sw = weights.switch

        def lower(i: int, v: int = v_s, dq: Array = dq) -> float:
            return nodes[i].g + weights.length * float(dq[i]) + (weights.switch if variants[nodes[i].v].key != variants[v].key else 0.0)

        best: tuple[int, tuple[EdgeOutcome, Array, EdgeCost]] | None = None
        best_cost = math.inf
        cands = sorted(near, key=lower)[: options.max_parent_candidates]
        for i, res in zip(cands, edges_from([(i, q, v_s, None) for i in cands]), strict=True):  # direction Q -> P
            if res is not None and nodes[i].g + res[2].total < best_cost:
                best, best_cost = (i, res), nodes[i].g + res[2].total
        if best is None and v_s != nodes[inear].v and len(nodes) + 2 <= len(pos):
            # switching while driving into clutter fails where switching first succeeds: switch in
            # place at the nearest node, then move in the new shape. The switched node stays in the
            # tree when the move fails, and later tries re-use it: one node per place and shape
            # (a failed switch is tried again: the node's state may change by rewiring)
            origin = place.get(inear, inear)
            mid = switched.get((origin, v_s))
            if mid is None and v_s != nodes[origin].v:
                res_sw = edge(inear, nodes[inear].p, v_s)
                if res_sw is not None:
                    mid = add_node(inear, nodes[inear].p, v_s, res_sw[0], res_sw[1], nodes[inear].g + res_sw[2].total)
                    switched[(origin, v_s)], place[mid] = mid, origin
            if mid is not None and math.isfinite(pos[mid, 0]):
                res_mv = edge(mid, q, v_s)
                if res_mv is not None:
                    best, best_cost = (mid, res_mv), nodes[mid].g + res_mv[2].total
                else:
                    failed(mid)
        if best is None:
            failed(inear)
            continue
        ip, (out, tau, _) = best
        new = add_node(ip, q, v_s, out, tau, best_cost)
        # rewire: direction P -> Q, which differs from Q -> P when the shapes differ
        rewire = [
            j
            for j in near
            if j != ip
            and best_cost + weights.length * float(dq[j]) + (sw if variants[nodes[j].v].key != variants[v_s].key else 0.0) < nodes[j].g
        ]
        for j, res in zip(rewire, edges_from([(new, nodes[j].p, nodes[j].v, nodes[j].tau) for j in rewire]), strict=True):
            nj = nodes[j]
            if res is None or best_cost + res[2].total >= nj.g:
                continue
            delta = best_cost + res[2].total - nj.g
            rewired += 1
            nodes[nj.parent].children.discard(j)
            nj.parent, nj.x, nj.c_o = new, res[0].x, res[0].c_o
            nodes[new].children.add(j)
            stack = [j]
            while stack:  # propagate the cost change to descendants
                k = stack.pop()
                nodes[k].g += delta
                stack.extend(nodes[k].children)
        if float(np.linalg.norm(q - goal)) <= problem.goal_tolerance and v_s in goal_vs:
            if first_s is None:  # the first solution counts once it passes the final re-simulation
                verified = extract(new)
                if verified[0]:
                    first_s, first_cost = deadline.elapsed(), best_cost
                    goal_nodes.append(new)
                    if options.stop_at_first:
                        break
            else:
                goal_nodes.append(new)
        if progress is not None and it % options.progress_every == 0:
            progress(Progress("rrtstar", len(nodes), edges, best_goal() if goal_nodes else None, deadline.elapsed()))

    tree = tuple(
        ((float(nodes[k.parent].p[0]), float(nodes[k.parent].p[1])), (float(k.p[0]), float(k.p[1])), variants[k.v].name)
        for k in nodes
        if k.parent >= 0
    )
    stats = PlanStats(deadline.elapsed(), len(nodes), edges, fast, it, first_s, first_cost)
    why = ""
    for gi in sorted(goal_nodes, key=lambda i: nodes[i].g):
        if gi in retired:
            continue
        ok, why, wps, cost = extract(gi)
        if ok and options.prune_switches > 0:
            # within the deadline and, like refinement, within refine_s (a running leader's hold)
            until = deadline.elapsed() + options.refine_s
            limit = options.prune_switches
            wps, cost, tried = fewer_switches(x0, paths[gi], goal, problem, wps, cost, limit, deadline, until, verify_s[gi])
            resims += tried
        stats = PlanStats(deadline.elapsed(), len(nodes), edges, fast, it, first_s, first_cost, resims)
        if ok:
            return PlanResult("ok", "rrtstar", "", tuple(wps), cost, stats, tree)
    if status is None:
        status = "no_path"
    msg = {
        "no_path": f"RRT* drew {it} samples ({len(nodes)} nodes) without a collision-free way to the goal",
        "timeout": f"no path found within the time limit ({it} samples, {len(nodes)} nodes)",
        "cancelled": "planning was cancelled",
    }[status]
    if why:
        msg += f"; the best candidate failed re-simulation: {why}"
    return PlanResult(status, "rrtstar", msg, (), CostBreakdown(), stats, tree)


def fewer_switches(
    x0: Array,
    path: list[PathNode],
    goal: Array,
    problem: Problem,
    wps: list[Waypoint],
    cost: CostBreakdown,
    max_len: float,
    deadline: Deadline,
    until_s: float = math.inf,
    expect_s: float = 0.0,
) -> tuple[list[Waypoint], CostBreakdown, int]:
    """The final pass's switch pruning: while some change lowers the re-simulated cost, give one
    stretch between two others, of at most max_len m of leader path (shortest first), the shape of
    the stretch before it (with its slot assignment) or of the one after (that stretch's slots
    assigned anew from the team before, for the whole of it, unless it runs to the goal); re-simulate
    the whole path (verify_path) and keep the first feasible change that costs less and still ends
    where the plan ends. A change once found wanting is not tried again, so a path of R such
    stretches takes at most 2R re-simulations. Stops before a re-simulation that would not end by
    until_s (deadline time, at most its limit), taking each to last as long as the last one did (the
    first: expect_s, the search's own final pass). Returns the waypoints, the cost and the number
    of re-simulations run."""
    model, weights = problem.model, problem.weights
    until_s = min(until_s, deadline.time_limit_s)
    tried = 0
    last_s = expect_s
    refused: set[tuple[int, int, int]] = set()  # (first, last, side): tried and not kept
    improved = True
    while improved:
        improved = False
        for i, j, after in sorted(_inner_stretches(path, max_len), key=lambda s: _stretch_length(path, s[0], s[1])):
            for side in (0, 1):
                if (i, j, side) in refused:
                    continue
                if deadline.check() is not None or deadline.elapsed() + last_s >= until_s:
                    return wps, cost, tried
                t0 = deadline.elapsed()
                prev, end = path[i - 1], j
                like = prev
                if side == 1:  # the stretch after's shape, its slots assigned from the team before
                    end = after
                    if end == len(path) - 1:  # up to the goal: its last node keeps the search's state
                        like, end = path[j + 1], j
                    else:
                        like = _assigned(path[j + 1], np.asarray(prev.p) + prev.offsets)
                cand = [*path[:i], *(_shaped_like(nd, like) for nd in path[i : end + 1]), *path[end + 1 :]]
                ok, _, cwps, ccost, _ = verify_path(x0, cand, goal, model, weights)
                tried += 1
                last_s = deadline.elapsed() - t0
                if ok and ccost.total < cost.total - 1e-9 and cwps[-1].leader == wps[-1].leader:
                    path, wps, cost, improved = cand, cwps, ccost, True
                    break
                refused.add((i, j, side))
            if improved:
                break
    return wps, cost, tried


def _assigned(like: PathNode, x: Array) -> PathNode:
    """like's formation with its slots assigned to the team standing at x (N, 2)."""
    return replace(like, offsets=assign_slots(x, like.offsets))


def _shaped_like(node: PathNode, like: PathNode) -> PathNode:
    """node's leader position in like's formation (shape, scale, slot assignment), without the
    search's prediction there (the re-simulation makes it)."""
    return replace(node, name=like.name, scale=like.scale, offsets=like.offsets, beta=like.beta, x=None, c_o=None)


def _inner_stretches(path: list[PathNode], max_len: float) -> list[tuple[int, int, int]]:
    """(first, last, last of the next) node indices of each stretch of one shape and scale that has a
    stretch before and after it and at most max_len m of leader path from its switch point (node
    first - 1) on; the third is the last node of the stretch after it."""
    spans = runs([shape_key(nd.name, nd.scale) for nd in path])
    return [(i, j, spans[r + 1][1]) for r, (i, j) in enumerate(spans[1:-1], 1) if _stretch_length(path, i, j) <= max_len]


def _stretch_length(path: list[PathNode], i: int, j: int) -> float:
    return float(sum(np.linalg.norm(path[k].p - path[k - 1].p) for k in range(i, j + 1)))
