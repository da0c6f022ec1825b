"""The final pass over a found path: tracing it through the tree, re-simulating it with the full
controller (the reply's followers, costs and waypoints come from it), thinning the states into
waypoints whose straight moves are safe, and FCL's check of every waypoint."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from formation.control import Model
from formation.costs import CostBreakdown, EdgeCost
from formation.geometry import FclWorld
from formation.kernels import arg
from formation.kernels import edge as edge_kernel
from formation.params import Weights
from formation.planning.prediction import EdgeRequest, simulate_edge, simulate_edges
from formation.planning.problem import Waypoint
from formation.shapes import Formation, shape_key

Array = NDArray[np.float64]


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
    return bool(edge_kernel.segment_safe(arg(xa), arg(xb), w.robot.diagonal, obs, poly, box, step))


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
    if not model.world.n_obstacles or not wps:
        return None
    teams = np.empty((len(wps), wps[0].followers.shape[0] + 1, 2))  # (W, N, 2): the waypoints' robots
    teams[:, 0] = [w.leader for w in wps]
    teams[:, 1:] = np.stack([w.followers for w in wps])
    hit = FclWorld(model.world).first_collision(teams)
    if hit is None:
        return None
    i, a = hit
    p = teams[i][a]
    return f"waypoint {i}: agent {a} at ({p[0]:.3f}, {p[1]:.3f}) intersects an obstacle"


def thin(states: Array, model: Model, spacing: float) -> Array:
    """Keep states so that consecutive kept ones are <= spacing apart per robot and straight-line
    safe (`segment_safe`), else every controller step between them (compiled: formation.kernels.edge.thin).
    states (S, N, 2) in, the kept ones (K, N, 2) out."""
    w = model.world
    obs, poly, box = w.kernel_arrays
    states = arg(states)
    return states[edge_kernel.thin(states, spacing, w.robot.diagonal, obs, poly, box, SEGMENT_STEP)]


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
    closed-form shortcut there) is run again from the true state. Such a junction is a jump of at
    most 1e-9 m, yet the barrier law's back-off can turn it into centimetres a few edges later: the
    reply is then a controller trajectory from a start 1e-9 m away from the strictly sequential
    one, not that one. Settling in free space completes analytically, as in the search."""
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
        if out is None or prev.x is None or not float(np.abs(prev.x - x).max()) <= _JOIN_TOL:
            out = simulate_edge(x, node.p, node.offsets, model, c_start=c_prev, record=True, allow_fast=False, snap=True)
        if not out.ok:
            return False, f"edge {k} to ({node.p[0]:.2f}, {node.p[1]:.2f}) failed on re-simulation: {out.reason}", wps, cost, k
        switched = shape_key(prev.name, prev.scale) != shape_key(node.name, node.scale)
        g_f, g_o, _ = edge_kernel.cost_terms(out.x, arg(node.offsets), node.beta, out.c_o, arg(c_prev), model.safety.o_s)
        e = EdgeCost.of(float(np.linalg.norm(node.p - prev.p)), g_f, g_o, switched, weights)
        cost = cost.add(e)
        kept = thin(out.states, model, spacing)
        for s, (lx, ly) in zip(kept[1:], kept[1:, 0].tolist(), strict=True):
            wps.append(Waypoint((lx, ly), node.name, node.scale, node.offsets, s[1:]))
        x, c_prev = out.x, out.c_o
    return True, "", wps, cost, len(path)
