"""Follower-state prediction along an edge with the barrier controller (paper Sec. II-C.2), run by
the compiled edge kernel (formation.kernels.edge): a batch of edges in one call, arrays in and out."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import linear_sum_assignment

from formation.control import Model
from formation.kernels import arg
from formation.kernels import edge as kernel
from formation.kernels.controller import Params

Array = NDArray[np.float64]

# the words of the kernel's outcome codes; {cs} is c_s, {pm} the pair safety distance, a..d the info
REASONS = {
    kernel.SLOT_IN_OBSTACLE: "followers stall: agent {a:.0f}'s slot at ({b:.2f}, {c:.2f}) is {d:.2f} m deep in an obstacle",
    kernel.LEADER_NEAR_OBSTACLE: "leader within {cs:.3f} m of an obstacle at ({a:.2f}, {b:.2f})",
    kernel.LEADER_OUT_OF_BOUNDS: "leader leaves the world bounds at ({a:.2f}, {b:.2f})",
    kernel.PAIRS_WHILE_MOVING: "robots closer than {pm:.3f} m or beyond r_s near ({a:.2f}, {b:.2f})",
    kernel.FOLLOWERS_STALLED: "followers stalled {a:.2f} m from their slots",
    kernel.PAIRS_AFTER_SETTLING: "robots closer than the safety distance after settling",
}


def reason(code: int, info: Array, pr: Params) -> str:
    """The words of an outcome code ("" for success); pr: the model's kernel_params."""
    if code == kernel.OK:
        return ""
    a, b, c, d = (float(v) for v in info)
    return REASONS[code].format(a=a, b=b, c=c, d=d, cs=pr.c_s, pm=pr.pair_min)


@dataclass(frozen=True)
class EdgeOutcome:
    """Result of predicting one edge: `x` (N, 2) final positions (row 0 = leader), per-agent
    clearances `c_o` (N,) (the start's on failure), number of controller steps, whether the closed
    form gave it, the recorded states when asked for, the back-off halvings, and the least margin
    by which a threshold test that decided something missed flipping (m, m^2 or steps)."""

    ok: bool
    reason: str
    x: Array
    c_o: Array
    steps: int
    fast: bool = False
    states: Array = field(default_factory=lambda: np.zeros((0, 0, 2)))  # (S, N, 2) when recorded
    halvings: int = 0
    margin: float = math.inf


@dataclass(frozen=True)
class EdgeRequest:
    """One edge to predict: start positions x0 (N, 2) (row 0 = leader), leader target b (2,),
    target offsets tau (N, 2), and the start's clearances c_start (N,) when known (exact, or lower
    bounds of them: the prediction relies on them)."""

    x0: Array
    b: Array
    tau: Array
    c_start: Array | None = None


def assign_slots(x: Array, offsets: Array) -> Array:
    """Permute a formation's follower offsets so agents reach their new slots with least squared travel.

    The leader keeps slot 0; returns offsets (N, 2) in agent order. Minimising the sum of squared
    distances (an optimal assignment) also means no two straight paths to the slots cross.
    """
    n = x.shape[0]
    if n <= 2:
        return offsets.copy()
    targets = x[0] + offsets[1:]
    cost = np.sum((x[1:, None, :] - targets[None, :, :]) ** 2, axis=-1)
    rows, cols = linear_sum_assignment(cost)
    out = offsets.copy()
    out[1 + rows] = offsets[1 + cols]
    return out


@dataclass(frozen=True)
class EdgeBatch:
    """The outcomes of M edges of one team size, as arrays: code (M,) (0 = success, else a
    REASONS key), info (M, 4) for the words, x (M, N, 2) the end states, c_o (M, N) their clearances
    (the start's on failure), steps, halvings, fast (closed form), margin, and g (M, 3) of the
    successful edges: the cost terms g_f and g_o against the start's clearances, and the mean
    clipped clearance of the end (CostToGo.mean_clearance)."""

    code: NDArray[np.int64]
    info: Array
    x: Array
    c_o: Array
    steps: NDArray[np.int64]
    halvings: NDArray[np.int64]
    fast: NDArray[np.bool_]
    margin: Array
    g: Array

    @property
    def ok(self) -> NDArray[np.bool_]:
        return self.code == kernel.OK

    def outcome(self, i: int, model: Model) -> EdgeOutcome:
        return EdgeOutcome(
            bool(self.code[i] == kernel.OK),
            reason(int(self.code[i]), self.info[i], model.kernel_params),
            self.x[i],
            self.c_o[i],
            int(self.steps[i]),
            bool(self.fast[i]),
            halvings=int(self.halvings[i]),
            margin=float(self.margin[i]),
        )


def _fast_allowed(model: Model, allow_fast: bool, snap: bool | None) -> tuple[bool, bool]:
    """(allow_fast, snap) as the model permits: the shortcuts are proven for the gradient law only
    (a CBF pair constraint can act above d_c); snap defaults to allow_fast."""
    snap = allow_fast if snap is None else snap
    if model.control.mode != "barrier":
        return False, False
    return allow_fast, snap


def predict(
    model: Model,
    x0: Array,
    b: Array,
    tau: Array,
    c0: Array,
    beta: Array | None = None,
    *,
    allow_fast: bool = True,
    snap: bool | None = None,
) -> EdgeBatch:
    """Predict M edges of one team size in one compiled call: x0, tau (M, N, 2), b (M, 2), c0 (M, N)
    the starts' clearances (exact, or lower bounds), beta (M,) the target formations' scales for the
    cost terms (default 1). See `simulate_edges` for the model of an edge."""
    allow_fast, snap = _fast_allowed(model, allow_fast, snap)
    x0 = arg(x0)
    m, n = x0.shape[0], x0.shape[1]
    obs, poly, box = model.world.kernel_arrays
    out = EdgeBatch(
        np.zeros(m, dtype=np.int64),
        np.zeros((m, 4)),
        np.zeros((m, n, 2)),
        np.zeros((m, n)),
        np.zeros(m, dtype=np.int64),
        np.zeros(m, dtype=np.int64),
        np.zeros(m, dtype=np.bool_),
        np.zeros(m),
        np.zeros((m, 3)),
    )
    if m:
        kernel.predict(
            x0,
            arg(b),
            arg(tau),
            arg(c0),
            np.ones(m) if beta is None else arg(beta),
            allow_fast,
            snap,
            obs,
            poly,
            box,
            model.kernel_params,
            out.code,
            out.info,
            out.x,
            out.c_o,
            out.steps,
            out.halvings,
            out.fast,
            out.margin,
            out.g,
        )
    return out


def simulate_edge(
    x0: Array,
    b: Array,
    tau: Array,
    model: Model,
    *,
    c_start: Array | None = None,
    record: bool = False,
    allow_fast: bool = True,
    snap: bool | None = None,
) -> EdgeOutcome:
    """Predict one edge; see `simulate_edges`."""
    return simulate_edges(
        [EdgeRequest(np.asarray(x0, dtype=float), np.asarray(b, dtype=float), tau, c_start)],
        model,
        record=record,
        allow_fast=allow_fast,
        snap=snap,
    )[0]


def simulate_edges(
    requests: list[EdgeRequest],
    model: Model,
    *,
    record: bool = False,
    allow_fast: bool = True,
    snap: bool | None = None,
) -> list[EdgeOutcome]:
    """Move each edge's leader from x0[0] to b (straight, at v_leader) while the followers run the
    barrier law towards leader + tau, then let them settle. Edges are independent.

    An edge is rejected (ok=False, with a reason) when the leader's box would come within c_s of an
    obstacle or leave the bounds, when the leader comes closer than the pair safety distance to a
    follower, when a pair exceeds r_s, or when followers stall (slot error > stall_tol after settling).

    allow_fast permits the closed-form translation (and the closed form of a leader alone); snap
    (default: allow_fast and not record) completes free-space settling analytically (the last
    recorded state is then the slots). With record each outcome keeps its states (and no closed
    form is taken).
    """
    if not requests:
        return []
    w = model.world
    x0 = [np.asarray(r.x0, dtype=float) for r in requests]
    c0 = [w.clearance(x) if r.c_start is None else np.asarray(r.c_start, dtype=float) for x, r in zip(x0, requests, strict=True)]
    if not record:
        batch = predict(
            model,
            np.stack(x0),
            np.stack([np.asarray(r.b, dtype=float) for r in requests]),
            np.stack([np.asarray(r.tau, dtype=float) for r in requests]),
            np.stack(c0),
            allow_fast=allow_fast,
            snap=snap,
        )
        return [batch.outcome(i, model) for i in range(len(requests))]
    _, snap = _fast_allowed(model, False, bool(snap))
    obs, poly, box = w.kernel_arrays
    out = []
    for x, c, r in zip(x0, c0, requests, strict=True):
        n = x.shape[0]
        xe, ce, info = np.zeros((n, 2)), np.zeros(n), np.zeros(4)
        code, steps, halvings, margin, states = kernel.predict_recorded(
            arg(x),
            arg(r.b),
            arg(r.tau),
            arg(c),
            snap,
            obs,
            poly,
            box,
            model.kernel_params,
            xe,
            ce,
            info,
        )
        out.append(EdgeOutcome(code == kernel.OK, reason(code, info, model.kernel_params), xe, ce, steps, False, states, halvings, margin))
    return out
