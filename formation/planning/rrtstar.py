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
from formation.planning.problem import (
    Deadline,
    PlanResult,
    PlanStats,
    Problem,
    Progress,
    Status,
    Stopped,
    Waypoint,
    formation_fits,
    initial_state,
)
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


MAX_ITERATIONS = 1_000_000  # samples: about 100 MB of tree arrays, hours of search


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
        if self.max_iterations > MAX_ITERATIONS:  # the tree's arrays are made for it at the start
            raise ValueError(
                f"max_iterations must be at most {MAX_ITERATIONS:,} (the tree's arrays are sized by it), got {self.max_iterations:,}"
            )


@dataclass
class _Node:
    """A tree node: leader position, formation variant, the predicted robots x and their
    clearances (of the edge from its parent, in its offsets tau), cost-to-come g, parent, children.
    dirty: an ancestor was rewired since x, c_o and g were predicted (g is then the old cost shifted
    by the rewired node's change: an estimate); dead: its edge failed when predicted again."""

    p: Array
    v: int
    x: Array
    tau: Array
    c_o: Array
    g: float
    parent: int
    children: set[int] = field(default_factory=set)
    dirty: bool = False
    dead: bool = False


Edge = tuple[EdgeOutcome, Array, EdgeCost]  # an edge's outcome, the offsets it ends in, its cost


class Tree:
    """RRT*'s search (the steps the paper and Karaman & Frazzoli name: sample, steer, the clutter
    bias, choose-parent, rewire, extract) over one problem; `grow` runs it to its end, `result`
    makes the reply. Nodes are re-predicted lazily after a rewire (`refresh`)."""

    def __init__(self, problem: Problem, options: RRTStarOptions, deadline: Deadline, progress: Callable[[Progress], None] | None) -> None:
        self.problem, self.options, self.deadline, self.progress = problem, options, deadline, progress
        self.model, self.weights = problem.model, problem.weights
        self.status: Status | None = None
        self.message = ""
        x0, f0, bad = initial_state(problem)
        self.x0 = x0
        self.rng = np.random.default_rng(options.seed)
        self.variants = variants = problem.variants(options.scales)
        self.keys = [f.key for f in variants]
        # re-try order for the clutter bias: shapes at scale 1 first, then smaller scales
        self.retry_order = sorted(range(len(variants)), key=lambda i: (-variants[i].scale, i))
        self.goal_vs = [i for i, f in enumerate(variants) if problem.goal_formation in (None, f.name)]
        self.unit_vs = [i for i, f in enumerate(variants) if f.scale == 1.0]  # smaller scales come from the clutter bias
        self.start = np.asarray(problem.start, dtype=float)
        self.goal = np.asarray(problem.goal, dtype=float)
        (bx0, by0), (bx1, by1) = self.model.world.bounds
        self.bounds = (bx0, by0, bx1, by1)
        area = (bx1 - bx0) * (by1 - by0) - sum(b.size[0] * b.size[1] for b in self.model.world.obstacles)
        self.gamma = 1.1 * math.sqrt(3 * max(area, 1.0) / math.pi)
        self.nodes: list[_Node] = []
        self.pos = np.zeros((2 * options.max_iterations + 1, 2))  # node positions; inf: not extended any more
        self.pool: list[Array] = []  # clutter bias: samples whose leader was free and followers not
        self.fails: dict[int, int] = {}
        self.switched: dict[tuple[int, int], int] = {}  # (node, variant) -> the node switched in place there
        self.place: dict[int, int] = {}  # a node switched in place -> the node whose place it shares
        self.retired: set[int] = set()
        self.goal_nodes: list[int] = []
        self.edges = self.fast = self.resims = self.it = 0
        self.first_s: float | None = None
        self.first_cost: float | None = None
        self.first_pass_s = 0.0  # final passes until the first solution
        self.rewired = 0  # parent changes so far: a path to a node is the same while this is
        self.extracted: dict[tuple[int, int], tuple[bool, str, list[Waypoint], CostBreakdown]] = {}
        self.paths: dict[int, list[PathNode]] = {}  # goal node -> its path, as last extracted
        self.verify_s: dict[int, float] = {}  # goal node -> how long its final pass took
        self.guide = np.zeros((0, 2))
        self.frontier = 0
        self.ahead = max(1, round(options.eta / options.guide_resolution))
        self.setup_s = 0.0
        if bad is not None:
            self.status, self.message = bad.status, bad.message
            return
        # guide samples go one steer length past the furthest guide point a node has come near (the
        # tree's frontier along the guide), not anywhere along it: behind the frontier the tree is
        # already there, further ahead no node can reach in one extension
        if options.guide_bias > 0:
            try:
                path = leader_guide_path(
                    self.model, self.start, self.goal, problem.goal_tolerance, self.weights, options.guide_resolution, deadline
                )
            except Stopped as e:
                self.status = e.status
                self.message = (
                    "planning was cancelled" if e.status == "cancelled" else "the time limit ran out while the guide path was made"
                )
                return
            self.guide = np.array(path).reshape(-1, 2)
        self.nodes.append(
            _Node(self.start, self.keys.index(f0.key), x0, assign_slots(x0, f0.offsets), self.model.world.clearance(x0), 0.0, -1)
        )
        self.pos[0] = self.start
        self.setup_s = deadline.elapsed()

    # --- edges and nodes -------------------------------------------------------------------------

    def edges_from(self, jobs: list[tuple[int, Array, int, Array | None]]) -> list[Edge | None]:
        """Predict edges (from node i, clean, to q in variant v, offsets tau or assigned) in one
        compiled call: each its outcome, offsets and cost, or None where it fails."""
        if not jobs:
            return []
        nodes, variants = self.nodes, self.variants
        taus = []
        for i, _, v, tau in jobs:
            src = nodes[i]
            if tau is None:
                tau = src.tau if v == src.v else assign_slots(src.x, variants[v].offsets)
            taus.append(tau)
        out = predict(
            self.model,
            np.stack([nodes[i].x for i, _, _, _ in jobs]),
            np.stack([q for _, q, _, _ in jobs]),
            np.stack(taus),
            np.stack([nodes[i].c_o for i, _, _, _ in jobs]),
            np.array([variants[v].beta for _, _, v, _ in jobs]),
        )
        self.edges += len(jobs)
        self.fast += int(np.count_nonzero(out.fast))
        res: list[Edge | None] = [None] * len(jobs)
        for k in np.nonzero(out.ok)[0].tolist():
            i, q, v, _ = jobs[k]
            dx, dy = float(q[0] - nodes[i].p[0]), float(q[1] - nodes[i].p[1])
            e = EdgeCost.of(
                math.sqrt(dx * dx + dy * dy), float(out.g[k, 0]), float(out.g[k, 1]), self.keys[v] != self.keys[nodes[i].v], self.weights
            )
            res[k] = (out.outcome(k, self.model), taus[k], e)
        return res

    def edge(self, i: int, q: Array, v: int, tau: Array | None = None) -> Edge | None:
        return self.edges_from([(i, q, v, tau)])[0]

    def add_node(self, parent: int, q: Array, v: int, out: EdgeOutcome, tau: Array, g: float) -> int:
        k = len(self.nodes)
        self.nodes.append(_Node(q, v, out.x, tau, out.c_o, g, parent))
        self.nodes[parent].children.add(k)
        self.pos[k] = q
        guide = self.guide
        if len(guide):
            # only up to two steps ahead: where the guide comes back along the other side of a thin
            # wall, a node can be near a point far ahead that the tree has not reached
            f = self.frontier
            reached = np.nonzero(sq_norm(guide[f : f + 2 * self.ahead + 1] - q) <= _GUIDE_REACH**2)[0]
            if reached.size:
                self.frontier += int(reached[-1])
        return k

    def subtree(self, i: int) -> list[int]:
        out, stack = [], [i]
        while stack:
            k = stack.pop()
            out.append(k)
            stack.extend(self.nodes[k].children)
        return out

    def retire(self, i: int) -> None:
        """Take node i's subtree out of the search (no more extensions, not a goal)."""
        for k in self.subtree(i):
            self.pos[k] = np.inf
            self.retired.add(k)

    def refresh(self, i: int) -> bool:
        """Make node i's state exact again after a rewire above it: its dirty ancestors and then it
        are predicted again from their parents' new states, in their own offsets (a node's shape and
        slot assignment are its own). A node whose edge now fails dies with its subtree. Returns
        whether node i is alive."""
        nodes = self.nodes
        chain = []
        k = i
        while k >= 0 and nodes[k].dirty and not nodes[k].dead:
            chain.append(k)
            k = nodes[k].parent
        if k >= 0 and nodes[k].dead:
            return False
        for k in reversed(chain):
            nd = nodes[k]
            res = self.edge(nd.parent, nd.p, nd.v, nd.tau)
            if res is None:
                for d in self.subtree(k):
                    nodes[d].dead = nodes[d].dirty = True
                self.retire(k)
                nodes[nd.parent].children.discard(k)
                return False
            out, _, e = res
            nd.x, nd.c_o, nd.g, nd.dirty = out.x, out.c_o, nodes[nd.parent].g + e.total, False
        return not nodes[i].dead

    def failed(self, i: int) -> None:
        """Count a failed extension from node i; retire it from extension after retire_after."""
        self.fails[i] = self.fails.get(i, 0) + 1
        if self.fails[i] >= self.options.retire_after and i != 0:
            self.pos[i] = np.inf  # a dead end (e.g. wedged in a passage mouth): stop extending it

    def best_goal(self) -> float:
        live = [i for i in self.goal_nodes if self.refresh(i)]
        return min((self.nodes[i].g for i in live), default=math.inf)

    # --- the steps ---------------------------------------------------------------------------

    def sample(self) -> tuple[Array, int | None]:
        """A sample position and, when the sample says so, its shape: the goal (goal_bias), a stored
        clutter-bias sample in a random shape and scale (clutter_bias), the guide path's frontier
        (guide_bias), else uniform, in the informed ellipse once a solution exists."""
        o, rng, goal, start = self.options, self.rng, self.goal, self.start
        bx0, by0, bx1, by1 = self.bounds
        u = rng.random()
        if u < o.goal_bias:
            return goal.copy(), int(self.goal_vs[rng.integers(len(self.goal_vs))]) if self.problem.goal_formation else None
        if u < o.goal_bias + o.clutter_bias and self.pool:
            p = self.pool[int(rng.integers(len(self.pool)))] + rng.normal(0.0, 0.25, 2)
            return p, int(self.retry_order[int(rng.integers(len(self.retry_order)))])
        if u < o.goal_bias + o.clutter_bias + o.guide_bias and len(self.guide):
            return self.guide[min(self.frontier + self.ahead, len(self.guide) - 1)] + rng.normal(0.0, 0.3, 2), None
        c_best = self.best_goal()
        if o.informed and math.isfinite(c_best):
            c_min = float(np.linalg.norm(goal - start))
            a = 0.5 * c_best / self.weights.length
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

    def steer(self, p: Array) -> tuple[int, Array] | None:
        """The nearest node (brought up to date) and the point at most eta from it towards p."""
        n = len(self.nodes)
        while True:
            d = np.linalg.norm(self.pos[:n] - p, axis=1)
            inear = int(np.argmin(d))
            dist = float(d[inear])
            if not math.isfinite(dist) or dist < 1e-9:
                return None
            if self.refresh(inear):
                break
        q = self.nodes[inear].p + (p - self.nodes[inear].p) * min(1.0, self.options.eta / dist)
        return inear, q

    def shape(self, inear: int, v_s: int | None) -> int:
        """The sample's shape: its own, else the nearest node's, or near clutter now and then
        (1 - keep_shape) another shape at scale 1."""
        if v_s is not None:
            return v_s
        near_clutter = float(self.nodes[inear].c_o.min()) < self.options.switch_clearance
        keep = self.rng.random() < self.options.keep_shape or not near_clutter
        return self.nodes[inear].v if keep else int(self.unit_vs[int(self.rng.integers(len(self.unit_vs)))])

    def clutter_bias(self, inear: int, q: Array, v_s: int) -> tuple[Array, int] | None:
        """Where the formation does not fit at q: the paper's clutter bias (keep the sample when the
        leader is free, re-try it in other shapes and smaller scales) with the retraction across
        the steering direction; the place and shape to go on with, or None."""
        model, variants = self.model, self.variants
        if formation_fits(q, variants[v_s], model):
            return q, v_s
        leader_free = bool(model.world.in_bounds(q[None])[0]) and (
            not model.world.n_obstacles or float(model.world.clearance(q[None])[0]) >= model.clear.c_s
        )
        if leader_free and len(self.pool) < 500:
            self.pool.append(q.copy())
        order = [v_s, *(v for v in self.retry_order if v != v_s)]
        heading = q - self.nodes[inear].p
        normal = np.array([-heading[1], heading[0]]) / max(float(np.linalg.norm(heading)), 1e-12)
        moved = retract(q, normal, [variants[v] for v in order], model, self.options.retract, _RETRACT_STEP)
        if moved is None:
            return None
        return moved[0], order[moved[1]]

    def near(self, q: Array, inear: int) -> tuple[list[int], Array]:
        """The nodes within the shrinking radius min(gamma (log n / n)^(1/2), eta) of q (the nearest
        one always among them), and every node's distance to q."""
        n = len(self.nodes)
        r = min(self.gamma * math.sqrt(math.log(n + 1) / (n + 1)), self.options.eta)
        dq = np.linalg.norm(self.pos[:n] - q, axis=1)
        near = [int(i) for i in np.nonzero(dq <= max(r, 1e-9))[0]]
        if inear not in near:
            near.append(inear)
        return near, dq

    def switch_cost(self, i: int, v: int) -> float:
        return self.weights.switch if self.keys[self.nodes[i].v] != self.keys[v] else 0.0

    def choose_parent(self, inear: int, q: Array, v_s: int, near: list[int], dq: Array) -> tuple[int, Edge, float] | None:
        """The cheapest parent for a node at q in v_s (direction Q -> P): the near nodes in order of
        their lower bound g + w_L |q - p| (+ w_s), at most max_parent_candidates predicted. Failing
        all, switch in place at the nearest node, then move in the new shape (one switched node per
        place and shape, kept and re-used). Returns (parent, edge, cost-to-come) or None."""
        nodes, w = self.nodes, self.weights

        def lower(i: int) -> float:
            return nodes[i].g + w.length * float(dq[i]) + self.switch_cost(i, v_s)

        cands: list[int] = []
        for i in sorted(near, key=lower):  # the candidates brought up to date, as many as may be predicted
            if len(cands) == self.options.max_parent_candidates:
                break
            if self.refresh(i):
                cands.append(i)
        best: tuple[int, Edge, float] | None = None
        for i, res in zip(cands, self.edges_from([(i, q, v_s, None) for i in cands]), strict=True):
            if res is not None and nodes[i].g + res[2].total < (best[2] if best else math.inf):
                best = (i, res, nodes[i].g + res[2].total)
        if best is None and v_s != nodes[inear].v and len(nodes) + 2 <= len(self.pos):
            # switching while driving into clutter fails where switching first succeeds: switch in
            # place at the nearest node, then move in the new shape. The switched node stays in the
            # tree when the move fails, and later tries re-use it: one node per place and shape
            # (a failed switch is tried again: the node's state may change by rewiring)
            origin = self.place.get(inear, inear)
            mid = self.switched.get((origin, v_s))
            if mid is not None and not self.refresh(mid):
                mid = None
            if mid is None and v_s != nodes[origin].v:
                res_sw = self.edge(inear, nodes[inear].p, v_s)
                if res_sw is not None:
                    mid = self.add_node(inear, nodes[inear].p, v_s, res_sw[0], res_sw[1], nodes[inear].g + res_sw[2].total)
                    self.switched[(origin, v_s)], self.place[mid] = mid, origin
            if mid is not None and math.isfinite(self.pos[mid, 0]):
                res_mv = self.edge(mid, q, v_s)
                if res_mv is not None:
                    best = (mid, res_mv, nodes[mid].g + res_mv[2].total)
                else:
                    self.failed(mid)
        return best

    def rewire(self, new: int, near: list[int], dq: Array) -> None:
        """Give the near nodes the new node as their parent where that is cheaper (direction P -> Q,
        which differs from Q -> P when the shapes differ; each node keeps its shape and slots). A
        rewired node's state is its new edge's; its descendants' states came from its old one, so
        they are marked dirty (re-predicted when next used, `refresh`) and their costs shifted by
        the change meanwhile."""
        nodes, w = self.nodes, self.weights
        g_new = nodes[new].g
        cands = [
            j
            for j in near
            if j != nodes[new].parent
            and g_new + w.length * float(dq[j]) + self.switch_cost(j, nodes[new].v) < nodes[j].g
            and self.refresh(j)
        ]
        for j, res in zip(cands, self.edges_from([(new, nodes[j].p, nodes[j].v, nodes[j].tau) for j in cands]), strict=True):
            nj = nodes[j]
            if res is None or g_new + res[2].total >= nj.g:
                continue
            delta = g_new + res[2].total - nj.g
            self.rewired += 1
            nodes[nj.parent].children.discard(j)
            nj.parent, nj.x, nj.c_o, nj.g = new, res[0].x, res[0].c_o, g_new + res[2].total
            nodes[new].children.add(j)
            for k in self.subtree(j)[1:]:
                nodes[k].g += delta
                nodes[k].dirty = True

    def extract(self, gi: int) -> tuple[bool, str, list[Waypoint], CostBreakdown]:
        """The path to goal node gi (brought up to date; plus an exact-goal tail when feasible),
        re-simulated, once per node while no parent in the tree changes (the first solution is not
        re-run at the end). A path that fails retires the subtree of the node where it failed."""
        memo = self.extracted.get((gi, self.rewired))
        if memo is not None:
            return memo
        if not self.refresh(gi):
            out: tuple[bool, str, list[Waypoint], CostBreakdown] = (False, "its edge failed when predicted again", [], CostBreakdown())
            self.extracted[(gi, self.rewired)] = out
            return out
        self.resims += 1
        chain, path = trace_path(self.nodes, gi, self.variants)
        self.paths[gi] = path
        t0 = self.deadline.elapsed()
        ok, why, wps, cost, k = verify_path(self.x0, path, self.goal, self.model, self.weights)
        self.verify_s[gi] = self.deadline.elapsed() - t0
        if not ok:
            self.retire(chain[k])  # the tree's stored followers were optimistic here
        self.extracted[(gi, self.rewired)] = out = (ok, why, wps, cost)
        return out

    def grow(self) -> None:
        """Sample and extend until the samples, the deadline or (after a first solution) refine_s
        run out, or the first solution with stop_at_first."""
        o, deadline, problem = self.options, self.deadline, self.problem
        if self.status is not None:
            return
        while self.it < o.max_iterations:
            self.status = deadline.check()
            if self.status is not None:
                return
            if self.first_s is not None and deadline.elapsed() - self.first_s >= o.refine_s:
                return  # refined for long enough: the caller (a team waiting to move) wants the plan now
            self.it += 1
            p, v_sample = self.sample()
            steered = self.steer(p)
            if steered is None:
                continue
            inear, q = steered
            placed = self.clutter_bias(inear, q, self.shape(inear, v_sample))
            if placed is None:
                continue
            q, v_s = placed
            near, dq = self.near(q, inear)
            chosen = self.choose_parent(inear, q, v_s, near, dq)
            if chosen is None:
                self.failed(inear)
                continue
            ip, (out, tau, _), g = chosen
            new = self.add_node(ip, q, v_s, out, tau, g)
            self.rewire(new, near, dq)
            if float(np.linalg.norm(q - self.goal)) <= problem.goal_tolerance and v_s in self.goal_vs:
                if self.first_s is None:  # the first solution counts once it passes the final re-simulation
                    t0 = deadline.elapsed()
                    verified = self.extract(new)
                    self.first_pass_s += deadline.elapsed() - t0
                    if verified[0]:
                        self.first_s, self.first_cost = deadline.elapsed(), self.nodes[new].g
                        self.goal_nodes.append(new)
                        if o.stop_at_first:
                            return
                else:
                    self.goal_nodes.append(new)
            if self.progress is not None and self.it % o.progress_every == 0:
                best = self.best_goal() if self.goal_nodes else None
                self.progress(Progress("rrtstar", len(self.nodes), self.edges, best, deadline.elapsed()))

    def stats(self) -> PlanStats:
        return PlanStats(
            self.deadline.elapsed(), len(self.nodes), self.edges, self.fast, self.it, self.first_s, self.first_cost,
            self.resims, self.setup_s, self.first_pass_s,
        )  # fmt: skip

    def result(self) -> PlanResult:
        """The reply: the cheapest goal node whose path passes the final pass (with its switch
        pruning), else why none did."""
        if not self.nodes:
            return PlanResult(self.status or "no_path", "rrtstar", self.message, stats=PlanStats(time_s=self.deadline.elapsed()))
        nodes, o = self.nodes, self.options
        tree = tuple(
            ((float(nodes[k.parent].p[0]), float(nodes[k.parent].p[1])), (float(k.p[0]), float(k.p[1])), self.variants[k.v].name)
            for k in nodes
            if k.parent >= 0 and not k.dead
        )
        why = ""
        live = [i for i in self.goal_nodes if i not in self.retired and self.refresh(i)]
        for gi in sorted(live, key=lambda i: nodes[i].g):
            if gi in self.retired:
                continue
            ok, why, wps, cost = self.extract(gi)
            if ok and o.prune_switches > 0:
                # within the deadline and, like refinement, within refine_s (a running leader's hold)
                until = self.deadline.elapsed() + o.refine_s
                wps, cost, tried = fewer_switches(
                    self.x0, self.paths[gi], self.goal, self.problem, wps, cost, o.prune_switches, self.deadline, until, self.verify_s[gi]
                )
                self.resims += tried
            if ok:
                return PlanResult("ok", "rrtstar", "", tuple(wps), cost, self.stats(), tree)
        status = self.status or "no_path"
        msg = {
            "no_path": f"RRT* drew {self.it} samples ({len(nodes)} nodes) without a collision-free way to the goal",
            "timeout": f"no path found within the time limit ({self.it} samples, {len(nodes)} nodes)",
            "cancelled": "planning was cancelled",
        }[status]
        if why:
            msg += f"; the best candidate failed re-simulation: {why}"
        return PlanResult(status, "rrtstar", msg, (), CostBreakdown(), self.stats(), tree)


def plan(
    problem: Problem,
    options: RRTStarOptions | None = None,
    deadline: Deadline | None = None,
    progress: Callable[[Progress], None] | None = None,
) -> PlanResult:
    """Plan with RRT*; seeded by options.seed (same seed and problem -> same plan)."""
    tree = Tree(problem, options or RRTStarOptions(), deadline or Deadline(), progress)
    tree.grow()
    return tree.result()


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
