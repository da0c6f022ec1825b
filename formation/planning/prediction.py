"""Follower-state prediction along an edge with the barrier controller (paper Sec. II-C.2)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import linear_sum_assignment

from formation.control import Model, step_followers

Array = NDArray[np.float64]


@dataclass(frozen=True)
class EdgeOutcome:
    """Result of predicting one edge: `x` (N, 2) final positions (row 0 = leader), per-agent
    clearances `c_o` (N,), number of controller steps, and the recorded states when asked for."""

    ok: bool
    reason: str
    x: Array
    c_o: Array
    steps: int
    fast: bool = False
    states: list[Array] = field(default_factory=list)
    cacheable: bool = True  # False when an obstacle or the bounds decided the outcome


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


def _pairs_ok(x: Array, model: Model) -> bool:
    if x.shape[0] < 2:
        return True
    d = np.linalg.norm(x[:, None] - x[None], axis=-1)
    iu = np.triu_indices(x.shape[0], 1)
    return bool(d[iu].min() >= model.pair_min - 1e-12 and d[iu].max() < model.safety.r_s)


def _fast_translation(x0: Array, b: Array, tau: Array, c_start: Array, model: Model) -> EdgeOutcome | None:
    """Closed-form prediction in free space, or None when its preconditions fail.

    Proposition (why this is the controller's answer): if every follower starts in its slot (error
    <= settle_tol) and no barrier can become active on the way, the slot errors are identical, the
    follower-follower terms vanish, and all followers move rigidly along the leader's displacement,
    settling in their slots. Barriers stay inactive when every robot's clearance at both ends exceeds
    c_c + L/2 (+ tolerance; clearance is convex along a segment), every leader-follower distance over
    the lag stays >= d_c, follower pairs are >= d_c, and all pairs stay below r_a.
    """
    c = model.control
    sf = model.safety
    a = x0[0]
    delta = b - a
    length = float(np.linalg.norm(delta))
    tol = c.settle_tol
    if float(np.max(np.linalg.norm(x0 - (a + tau), axis=1))) > tol:
        return None
    x1 = b + tau
    w = model.world
    if not (bool(np.all(w.in_bounds(x0))) and bool(np.all(w.in_bounds(x1)))):
        return None
    c_end = w.clearance(x1)
    need = model.clear.c_c + 0.5 * length + tol
    if w.n_obstacles and (float(np.min(c_start)) <= need or float(np.min(c_end)) <= need):
        return None
    n = x0.shape[0]
    if n > 1:
        r_a = c.r_a_frac * sf.r_s
        d = np.linalg.norm(tau[:, None] - tau[None], axis=-1)
        iu = np.triu_indices(n, 1)
        if float(d[iu].min()) < sf.d_c - 1e-9 or float(d[iu].max()) > r_a - length - 2 * tol:
            return None
        # leader-follower relative position tau_i - mu delta, mu in [0, 1]: its distance to 0
        t = tau[1:]
        dd = float(delta @ delta)
        mu = np.clip((t @ delta) / dd, 0.0, 1.0) if dd > 0 else np.zeros(n - 1)
        closest = t - mu[:, None] * delta
        if float(np.min(np.linalg.norm(closest, axis=1))) < sf.d_c - 1e-9:
            return None
    steps = max(1, math.ceil(length / (c.v_leader * c.dt))) if length > 0 else 0
    return EdgeOutcome(True, "", x1, c_end, steps, fast=True)


class PredictionCache:
    """Obstacle-free predictions, reused by translation (exactly).

    Where the obstacle barrier is inactive (clearance >= c_c) and no robot is at the bounds, the
    controller is translation-invariant: an edge's outcome depends only on the relative start state,
    the leader's displacement and the target offsets. An entry keeps the whole relative trajectory;
    it is stored only if no state of the original run felt an obstacle or the bounds, and reused only
    if no translated state would, so a hit returns what the controller would compute.
    """

    def __init__(self, max_entries: int = 4000) -> None:
        self.max_entries = max_entries
        self._d: dict[bytes, tuple[EdgeOutcome, Array]] = {}
        self.hits = 0

    @staticmethod
    def key(x0: Array, b: Array, tau: Array) -> bytes:
        rel = np.round(np.concatenate([(x0 - x0[0]).ravel(), b - x0[0], tau.ravel()]), 9)
        return rel.tobytes()

    def lookup(self, key: bytes, origin: Array, model: Model) -> EdgeOutcome | None:
        hit = self._d.get(key)
        if hit is None:
            return None
        out, rel_states = hit
        if not _free_of_obstacles(origin + rel_states, model):
            return None
        self.hits += 1
        x1 = origin + (out.x - out.states[0][0])
        return EdgeOutcome(out.ok, out.reason, x1, model.world.clearance(x1), out.steps, fast=True)

    def store(self, key: bytes, out: EdgeOutcome, model: Model) -> None:
        if len(self._d) >= self.max_entries or not out.states or not out.cacheable:
            return
        states = np.stack(out.states)  # (S, N, 2)
        if _free_of_obstacles(states, model):
            origin = out.states[0][0]
            self._d[key] = (EdgeOutcome(out.ok, out.reason, out.x, out.c_o, out.steps, states=[out.states[0]]), states - origin)


def _free_of_obstacles(states: Array, model: Model) -> bool:
    """Does every robot in every state (S, N, 2) have clearance >= c_c (obstacle barrier inactive) and
    stand inside the bounds?"""
    w = model.world
    pts = states.reshape(-1, 2)
    if not bool(np.all(w.in_bounds(pts))):
        return False
    return not w.n_obstacles or bool(float(w.clearance(pts).min()) >= model.clear.c_c)


def simulate_edge(
    x0: Array,
    b: Array,
    tau: Array,
    model: Model,
    *,
    c_start: Array | None = None,
    record: bool = False,
    allow_fast: bool = True,
    cache: PredictionCache | None = None,
) -> EdgeOutcome:
    """Move the leader from x0[0] to b (straight, at v_leader) while followers run the barrier law
    towards leader + tau, then let them settle. x0, tau (N, 2); b (2,).

    The edge is rejected (ok=False, with a reason) when the leader's box would come within c_s of
    an obstacle or leave the bounds, when the leader comes closer than the pair safety distance to a
    follower, when a pair exceeds r_s, or when followers stall (slot error > stall_tol after settling).
    """
    w = model.world
    x = np.array(x0, dtype=float)
    b = np.asarray(b, dtype=float)
    if c_start is None:
        c_start = w.clearance(x)
    if allow_fast and not record:
        fast = _fast_translation(x, b, tau, c_start, model)
        if fast is not None:
            return fast
    key = PredictionCache.key(x, b, tau) if cache is not None and not record else b""
    if cache is not None and key:
        hit = cache.lookup(key, x[0].copy(), model)
        if hit is not None:
            return hit
    out = _simulate(x, b, tau, model, c_start, record or cache is not None, snap=not record)
    if cache is not None and key:
        cache.store(key, out, model)
        out = EdgeOutcome(out.ok, out.reason, out.x, out.c_o, out.steps)
    return out


def _simulate(x: Array, b: Array, tau: Array, model: Model, c_start: Array, record: bool, snap: bool) -> EdgeOutcome:
    c = model.control
    w = model.world
    a = x[0].copy()
    length = float(np.linalg.norm(b - a))
    n_sub = max(1, math.ceil(length / (c.v_leader * c.dt))) if length > 0 else 0
    states = [x.copy()] if record else []
    steps = 0
    cs = model.clear.c_s
    for k in range(1, n_sub + 1):
        lead = a + (b - a) * (k / n_sub)
        if not bool(w.in_bounds(lead[None])[0]):
            return EdgeOutcome(
                False,
                f"leader leaves the world bounds at ({lead[0]:.2f}, {lead[1]:.2f})",
                x,
                c_start,
                steps,
                states=states,
                cacheable=False,
            )
        if w.n_obstacles and float(w.clearance(lead[None])[0]) < cs:
            return EdgeOutcome(
                False,
                f"leader within {cs:.3f} m of an obstacle at ({lead[0]:.2f}, {lead[1]:.2f})",
                x,
                c_start,
                steps,
                states=states,
                cacheable=False,
            )
        x[0] = lead
        x = step_followers(x, tau, model)
        steps += 1
        if not _pairs_ok(x, model):
            return EdgeOutcome(
                False,
                f"robots closer than {model.pair_min:.3f} m or beyond r_s near ({lead[0]:.2f}, {lead[1]:.2f})",
                x,
                c_start,
                steps,
                states=states,
            )
        if record:
            states.append(x.copy())
    err0 = float(np.max(np.linalg.norm(x - (x[0] + tau), axis=1)))
    best, since = err0, 0
    for _ in range(c.settle_steps + 2 * math.ceil(err0 / c.step_max)):
        err = float(np.max(np.linalg.norm(x - (x[0] + tau), axis=1)))
        if err < c.settle_tol:
            break
        if err < best * 0.99:
            best, since = err, 0
        else:
            since += 1
            if since >= 10:  # no progress for 10 steps: settled (possibly stalled)
                break
        nx = step_followers(x, tau, model)
        steps += 1
        moved = float(np.max(np.abs(nx - x)))
        x = nx
        if record:
            states.append(x.copy())
        if moved < 1e-6:
            break
    err = float(np.max(np.linalg.norm(x - (x[0] + tau), axis=1)))
    if err > c.stall_tol:
        return EdgeOutcome(False, f"followers stalled {err:.2f} m from their slots", x, c_start, steps, states=states)
    if not _pairs_ok(x, model):
        return EdgeOutcome(False, "robots closer than the safety distance after settling", x, c_start, steps, states=states)
    if snap and err < c.settle_tol and _free_of_obstacles(np.stack([x, x[0] + tau]), model):
        # Free-space settling completed analytically: with no obstacle or bound in reach, the slots are
        # the potential's only nearby equilibrium (V = 0 there), so the controller converges to them.
        x = x[0] + tau
    return EdgeOutcome(True, "", x, w.clearance(x), steps, states=states)
