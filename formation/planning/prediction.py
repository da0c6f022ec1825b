"""Follower-state prediction along an edge with the barrier controller (paper Sec. II-C.2)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import linear_sum_assignment

from formation.control import Model, pair_sq, step_checked
from formation.geometry import sq_norm
from formation.params import ControlParams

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


def _substeps(length: Array, c: ControlParams) -> NDArray[np.intp]:
    """Leader sub-steps (one per control period at v_leader) of edges of these lengths; 0 for none."""
    return np.where(length > 0, np.maximum(1, np.ceil(length / (c.v_leader * c.dt))), 0).astype(int)


def _pairs_ok(x: Array, model: Model) -> NDArray[np.bool_]:
    """Every pair at least the pair safety distance apart and closer than r_s, per team: x (..., N, 2)
    -> (...,)."""
    n = x.shape[-2]
    if n < 2:
        return np.ones(x.shape[:-2], dtype=bool)
    s = pair_sq(x)
    far = s.max(axis=(-2, -1))
    s[..., np.arange(n), np.arange(n)] = np.inf
    pm = model.pair_min - 1e-12
    return (s.min(axis=(-2, -1)) >= pm * pm) & (far < model.safety.r_s**2)


def _fast_translations(reqs: list[EdgeRequest], model: Model) -> list[EdgeOutcome | None]:
    """Closed-form predictions in free space for edges (all of one team size): each an outcome, or
    None where its preconditions fail.

    Proposition (why this is the controller's answer): if every follower starts in its slot (error
    <= settle_tol) and no barrier can become active on the way, the slot errors are identical, the
    follower-follower terms vanish, and all followers move rigidly along the leader's displacement,
    settling in their slots. Barriers stay inactive when every robot's clearance at both ends exceeds
    c_c + L/2 (+ tolerance; clearance is 1-Lipschitz), every leader-follower distance over the lag
    stays >= d_c, follower pairs are >= d_c, and all pairs stay below r_a.
    """
    out: list[EdgeOutcome | None] = [None] * len(reqs)
    if not reqs:
        return out
    c, sf, w = model.control, model.safety, model.world
    tol = c.settle_tol
    x0 = np.stack([r.x0 for r in reqs])  # (M, N, 2)
    b = np.stack([r.b for r in reqs])
    tau = np.stack([r.tau for r in reqs])
    a = x0[:, 0]
    delta = b - a
    length = np.sqrt(sq_norm(delta))
    x1 = b[:, None] + tau
    err = x0 - (a[:, None] + tau)
    ok = np.max(sq_norm(err), axis=1) <= tol * tol
    ok &= np.all(w.in_bounds(x0), axis=1) & np.all(w.in_bounds(x1), axis=1)
    n = x0.shape[1]
    if n > 1 and ok.any():
        sq = pair_sq(tau)
        far = np.sqrt(sq.max(axis=(1, 2)))
        sq[:, np.arange(n), np.arange(n)] = np.inf
        near = np.sqrt(sq.min(axis=(1, 2)))
        r_a = c.r_a_frac * sf.r_s
        ok &= (near >= sf.d_c - 1e-9) & (far <= r_a - length - 2 * tol)
        # leader-follower relative position tau_i - s u (u = delta/|delta|), s in [0, lag]: its distance
        # to 0. With alpha = k k_f dt <= 1 the common slot error after a leader sub-step of v_l dt
        # never exceeds v_l dt / alpha = v_l / (k k_f) (followers then move at v_l <= v_max, unsaturated).
        lag = length
        bound = c.v_leader / (c.k * c.k_f) + tol
        if c.k * c.k_f * c.dt <= 1.0 and c.k * c.k_f * bound <= c.v_max + 1e-12:  # unsaturated, monotone
            lag = np.minimum(length, bound)
        u = delta / np.where(length > 0, length, 1.0)[:, None]
        t = tau[:, 1:]
        s_ = np.clip(np.einsum("mnk,mk->mn", t, u), 0.0, lag[:, None])
        closest = t - s_[..., None] * u[:, None]
        ok &= np.min(sq_norm(closest), axis=1) >= (sf.d_c - 1e-9) ** 2
    idx = np.nonzero(ok)[0]
    if not idx.size:
        return out
    c_end = w.clearance(x1[idx].reshape(-1, 2)).reshape(idx.size, n)
    if w.n_obstacles:
        need = model.clear.c_c + 0.5 * length[idx] + tol
        c_start = np.stack([np.asarray(reqs[m].c_start, dtype=float) for m in idx.tolist()])
        free = (c_start.min(axis=1) > need) & (c_end.min(axis=1) > need)
    else:
        free = np.ones(idx.size, dtype=bool)
    steps = _substeps(length, c)
    for q, m in enumerate(idx.tolist()):
        if free[q]:
            out[m] = EdgeOutcome(True, "", x1[m], c_end[q], int(steps[m]), fast=True)
    return out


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
        # key -> (outcome, relative states (S + 1, N, 2), their bounding box lo, hi (2,) each)
        self._d: dict[bytes, tuple[EdgeOutcome, Array, Array, Array]] = {}
        self.hits = 0

    @staticmethod
    def key(x0: Array, b: Array, tau: Array) -> bytes:
        rel = np.round(np.concatenate([(x0 - x0[0]).ravel(), b - x0[0], tau.ravel()]), 9)
        return rel.tobytes()

    def lookup_many(self, queries: list[tuple[bytes, Array]], model: Model) -> list[EdgeOutcome | None]:
        """The stored outcomes for (key, leader start) pairs, translated there, where no translated
        state would feel an obstacle or the bounds; None elsewhere. Checked and measured together."""
        out: list[EdgeOutcome | None] = [None] * len(queries)
        found = [q for q, (k, _) in enumerate(queries) if k in self._d]
        if not found:
            return out
        origin = np.array([queries[q][1] for q in found])  # (F, 2)
        entry = [self._d[queries[q][0]] for q in found]  # (outcome, relative states, their lo, hi)
        lo, hi = origin + np.array([e[2] for e in entry]), origin + np.array([e[3] for e in entry])
        keep = np.nonzero(_free_within(lo, hi, lambda i: origin[i] + entry[i][1], model))[0].tolist()
        if not keep:
            return out
        x1 = np.array([origin[i] + (entry[i][0].x - entry[i][0].states[0][0]) for i in keep])  # (H, N, 2)
        clear = _clearance_rows(x1, model)
        for r, i in enumerate(keep):
            o = entry[i][0]
            out[found[i]] = EdgeOutcome(o.ok, o.reason, x1[r], clear[r], o.steps, fast=True)
        self.hits += len(keep)
        return out

    def store(self, key: bytes, out: EdgeOutcome, model: Model, slots: Array) -> None:
        """Keep a run's outcome; slots (N, 2) are the final slots, kept with the trajectory: a hit is
        then free of obstacles at its slots too, so free-space settling completes there as it did
        here (the same outcome as the controller at the new place)."""
        if len(self._d) >= self.max_entries or not out.states or not out.cacheable:
            return
        states = np.stack([*out.states, slots])  # (S + 1, N, 2)
        if _free_of_obstacles(states, model):
            origin = out.states[0][0]
            rel = states - origin
            flat = rel.reshape(-1, 2)
            kept = EdgeOutcome(out.ok, out.reason, out.x, out.c_o, out.steps, states=[out.states[0]])
            self._d[key] = (kept, rel, flat.min(axis=0), flat.max(axis=0))


def _free_of_obstacles(states: Array, model: Model) -> bool:
    """Does every robot in every state (S, N, 2) have clearance >= c_c (obstacle barrier inactive) and
    stand inside the bounds?"""
    return bool(_free_of_obstacles_each(states.reshape(1, -1, 2), model)[0])


def _free_of_obstacles_each(points: Array, model: Model) -> NDArray[np.bool_]:
    """`_free_of_obstacles` for M sets of robot positions at once: points (M, K, 2) -> (M,)."""
    return _free_within(points.min(axis=1), points.max(axis=1), lambda i: points[i], model)


def _free_within(lo: Array, hi: Array, points_of: Callable[[int], Array], model: Model) -> NDArray[np.bool_]:
    """`_free_of_obstacles` for M sets of robot positions, set i given by points_of(i) (..., 2) with
    its bounding box lo[i], hi[i] (M, 2). The bounds are a box, so a set is inside them iff both
    corners are; most sets are far from every obstacle, which their bounding box says without
    measuring a point; the points of the others are measured together."""
    w = model.world
    ok = w.in_bounds(lo) & w.in_bounds(hi)
    if w.n_obstacles and ok.any():
        cc = model.clear.c_c
        unsure = np.nonzero(ok)[0]
        unsure = unsure[~w.boxes_clear(lo[unsure], hi[unsure], cc)]
        if unsure.size:
            sets = [points_of(int(i)).reshape(-1, 2) for i in unsure]
            cl = w.clearance(np.concatenate(sets), cap=cc)
            starts = np.cumsum([0] + [len(p) for p in sets[:-1]])
            ok[unsure] = np.minimum.reduceat(cl, starts) >= cc
    return ok


def _clearance_rows(x: Array, model: Model) -> Array:
    """Exact clearance (M, N) of every robot of M teams x (M, N, 2)."""
    return model.world.clearance(x.reshape(-1, 2)).reshape(x.shape[:-1])


@dataclass(frozen=True)
class EdgeRequest:
    """One edge to predict: start positions x0 (N, 2) (row 0 = leader), leader target b (2,),
    target offsets tau (N, 2), and the start's clearances c_start (N,) when known (exact, or lower
    bounds of them: the prediction relies on them)."""

    x0: Array
    b: Array
    tau: Array
    c_start: Array | None = None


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
    snap: bool | None = None,
) -> EdgeOutcome:
    """Predict one edge; see `simulate_edges`."""
    return simulate_edges(
        [EdgeRequest(np.asarray(x0, dtype=float), np.asarray(b, dtype=float), tau, c_start)],
        model,
        record=record,
        allow_fast=allow_fast,
        cache=cache,
        snap=snap,
    )[0]


def simulate_edges(
    requests: list[EdgeRequest],
    model: Model,
    *,
    record: bool = False,
    allow_fast: bool = True,
    cache: PredictionCache | None = None,
    snap: bool | None = None,
) -> list[EdgeOutcome]:
    """Move each edge's leader from x0[0] to b (straight, at v_leader) while the followers run the
    barrier law towards leader + tau, then let them settle. Edges are independent; those that need
    the controller are stepped together (one batched step per control period), which gives exactly
    what stepping each alone gives.

    An edge is rejected (ok=False, with a reason) when the leader's box would come within c_s of an
    obstacle or leave the bounds, when the leader comes closer than the pair safety distance to a
    follower, when a pair exceeds r_s, or when followers stall (slot error > stall_tol after settling).

    allow_fast permits the closed-form translation and the cache; snap (default: allow_fast and not
    record) completes free-space settling analytically (the last recorded state is then the slots).
    """
    w = model.world
    snap = (allow_fast and not record) if snap is None else snap
    if model.control.mode != "barrier":
        # the shortcuts are proven for the gradient law only (a CBF pair constraint can act above d_c)
        allow_fast, cache, snap = False, None, False
    out: list[EdgeOutcome | None] = [None] * len(requests)
    keys: dict[int, bytes] = {}
    reqs = []
    for r in requests:
        x = np.array(r.x0, dtype=float)
        c_start = w.clearance(x) if r.c_start is None else r.c_start
        reqs.append(EdgeRequest(x, np.asarray(r.b, dtype=float), np.asarray(r.tau, dtype=float), c_start))
    if allow_fast and not record:
        out = _fast_translations(reqs, model)
    for i, r in enumerate(reqs):
        if out[i] is not None or cache is None or record:
            continue
        # a run starting within c_c of an obstacle is never stored, and a stored run never starts there
        if not w.n_obstacles or float(np.min(np.asarray(r.c_start))) >= model.clear.c_c:
            keys[i] = PredictionCache.key(r.x0, r.b, r.tau)
    if keys:
        assert cache is not None
        for i, hit in zip(keys, cache.lookup_many([(k, reqs[i].x0[0].copy()) for i, k in keys.items()], model), strict=True):
            out[i] = hit
    todo = [i for i in range(len(reqs)) if out[i] is None]
    if todo:
        doomed = _doomed([reqs[i] for i in todo], model)
        for i, why in zip(todo, doomed, strict=True):
            if why is not None:
                out[i] = EdgeOutcome(False, why, reqs[i].x0.copy(), reqs[i].c_start, 0, cacheable=False)  # type: ignore[arg-type]
        todo = [i for i, why in zip(todo, doomed, strict=True) if why is None]
    if todo:
        sims = _simulate([reqs[i] for i in todo], model, [record or i in keys for i in todo], snap=snap)
        for i, o in zip(todo, sims, strict=True):
            if cache is not None and i in keys:
                cache.store(keys[i], o, model, o.x[0] + reqs[i].tau)
                o = EdgeOutcome(o.ok, o.reason, o.x, o.c_o, o.steps, cacheable=o.cacheable)
            out[i] = o
    return [o for o in out if o is not None]


def _doomed(reqs: list[EdgeRequest], model: Model) -> list[str | None]:
    """Edges certain to fail before any controller step is taken (the reason), else None. Sound:

    - The leader's sub-step positions are fixed; the run fails where one has clearance below c_s.
    - A follower never ends with clearance below min(c_s, its start clearance) (the back-off), and
      clearance is 1-Lipschitz, so its final slot error is at least that floor minus the slot's
      clearance. A slot deeper in an obstacle than stall_tol beyond the floor means a stall.
    """
    w = model.world
    out: list[str | None] = [None] * len(reqs)
    if not w.n_obstacles or not reqs:
        return out
    c, cs = model.control, model.clear.c_s
    n = reqs[0].tau.shape[0]
    if n > 1:
        slots = np.stack([r.b + r.tau for r in reqs])  # (M, N, 2)
        floor = np.minimum(cs, np.stack([np.asarray(r.c_start, dtype=float) for r in reqs]))
        cl = w.clearance(slots.reshape(-1, 2), cap=cs).reshape(floor.shape)
        gap = floor[:, 1:] - cl[:, 1:]
        for m in np.nonzero(gap.max(axis=1) > c.stall_tol)[0].tolist():
            i = int(np.argmax(gap[m])) + 1
            p = slots[m, i]
            out[m] = f"followers stall: agent {i}'s slot at ({p[0]:.2f}, {p[1]:.2f}) is {-cl[m, i]:.2f} m deep in an obstacle"
    legs, owner = [], []
    n_sub = _substeps(np.array([np.linalg.norm(r.b - r.x0[0]) for r in reqs]), c)
    for m, (r, k) in enumerate(zip(reqs, n_sub.tolist(), strict=True)):
        if out[m] is None and k > 0:
            a = r.x0[0]
            legs.append(a + (r.b - a) * (np.arange(1, k + 1) / k)[:, None])  # as _simulate moves the leader
            owner.append(np.full(k, m))
    if legs:
        pts, who = np.concatenate(legs), np.concatenate(owner)
        low = w.clearance(pts, cap=cs) < cs
        for q in np.nonzero(low)[0].tolist():
            m = int(who[q])
            if out[m] is None:
                out[m] = f"leader within {cs:.3f} m of an obstacle at ({pts[q, 0]:.2f}, {pts[q, 1]:.2f})"
    return out


def _simulate(reqs: list[EdgeRequest], model: Model, record: list[bool], snap: bool) -> list[EdgeOutcome]:
    """The controller run behind `simulate_edges`: every edge follows the same per-edge program
    (move phase: one leader sub-step and one control step per period; settle phase: stop when
    settled, when 4 steps bring no 1 % progress, or after the step budget), in lock step.
    record: per edge, whether its states are kept."""
    c = model.control
    w = model.world
    m = len(reqs)
    x = np.stack([r.x0 for r in reqs]).astype(float)  # (M, N, 2)
    tau = np.stack([r.tau for r in reqs])
    a = x[:, 0].copy()
    b = np.stack([r.b for r in reqs])
    length = np.linalg.norm(b - a, axis=1)
    n_sub = _substeps(length, c)
    cs = model.clear.c_s
    states: list[list[Array]] = [[x[e].copy()] if record[e] else [] for e in range(m)]
    result: list[EdgeOutcome | None] = [None] * m
    active = np.ones(m, dtype=bool)
    steps = np.zeros(m, dtype=int)
    k = np.zeros(m, dtype=int)  # move sub-step counter
    settle = n_sub == 0  # phase flag
    j = np.zeros(m, dtype=int)  # settle iterations done
    budget = np.zeros(m, dtype=int)
    best = np.zeros(m)
    since = np.zeros(m, dtype=int)
    # lower bounds of the robots' clearances at x: clearance is 1-Lipschitz and no robot moves more
    # than max_move between two control steps (a trial step, or the leader's sub-step of at most
    # v_leader dt <= step_max); a robot whose bound reaches obstacle_reach is not measured
    reach, move = model.obstacle_reach, model.max_move
    # (the first step comes after the leader's first sub-step)
    lb = np.stack([np.asarray(r.c_start, dtype=float) for r in reqs]) - move if w.n_obstacles else None

    def slot_err(e: NDArray[np.intp]) -> Array:
        return np.max(np.linalg.norm(x[e] - (x[e, :1] + tau[e]), axis=-1), axis=-1)

    def enter_settle(e: NDArray[np.intp]) -> None:
        err0 = slot_err(e)
        budget[e] = c.settle_steps + 2 * np.ceil(err0 / c.step_max).astype(int)
        best[e] = err0
        since[e] = 0
        j[e] = 0
        settle[e] = True

    def fail(e: int, reason: str, cacheable: bool = True) -> None:
        result[e] = EdgeOutcome(False, reason, x[e].copy(), reqs[e].c_start, int(steps[e]), states=states[e], cacheable=cacheable)  # type: ignore[arg-type]

    def finish(done: list[int]) -> None:
        """End the runs `done` (all in one batch: their checks and clearances in one call each)."""
        if not done:
            return
        e = np.array(done)
        xe = x[e]
        slots = xe[:, :1] + tau[e]
        err = np.max(np.linalg.norm(xe - slots, axis=-1), axis=-1)
        pairs = _pairs_ok(xe, model)
        free = np.zeros(e.size, dtype=bool)
        if snap:
            # Free-space settling completed analytically: with no obstacle or bound in reach, the slots
            # are the potential's only nearby equilibrium (V = 0 there), so the controller converges to them.
            near = err < c.settle_tol
            if near.any():
                free[near] = _free_of_obstacles_each(np.concatenate([xe[near], slots[near]], axis=1), model)
        end = np.where(free[:, None, None], slots, xe)
        clear = _clearance_rows(end, model)
        for q, ei in enumerate(done):
            if err[q] > c.stall_tol:
                fail(ei, f"followers stalled {err[q]:.2f} m from their slots")
            elif not pairs[q]:
                fail(ei, "robots closer than the safety distance after settling")
            else:
                if free[q] and record[ei]:
                    states[ei].append(end[q].copy())
                result[ei] = EdgeOutcome(True, "", end[q].copy(), clear[q], int(steps[ei]), states=states[ei])
            active[ei] = False

    if np.any(settle):
        enter_settle(np.nonzero(settle)[0])
    while active.any():
        stepping: list[int] = []
        mv = np.nonzero(active & ~settle)[0]
        if mv.size:
            k[mv] += 1
            lead = a[mv] + (b[mv] - a[mv]) * (k[mv] / n_sub[mv])[:, None]
            inb = w.in_bounds(lead)
            for q, e in enumerate(mv.tolist()):
                if not inb[q]:
                    fail(e, f"leader leaves the world bounds at ({lead[q, 0]:.2f}, {lead[q, 1]:.2f})", cacheable=False)
                    active[e] = False
                else:  # the leader's clearance is checked with the step's own clearances below
                    x[e, 0] = lead[q]
                    stepping.append(int(e))
        st = np.nonzero(active & settle)[0]
        if st.size:
            err = slot_err(st)
            done = []
            for q, e in enumerate(st.tolist()):
                if j[e] >= budget[e] or err[q] < c.settle_tol:
                    done.append(e)
                    continue
                if err[q] < best[e] * 0.99:
                    best[e], since[e] = err[q], 0
                else:
                    since[e] += 1
                    if since[e] >= 4:  # no progress for 4 steps: settled (possibly stalled)
                        done.append(e)
                        continue
                j[e] += 1
                stepping.append(int(e))
            finish(done)
        if not stepping:
            continue
        idx = np.array(stepping)
        before = x[idx].copy()
        far = None
        if lb is not None:
            lb_idx = lb[idx]
            far = lb_idx >= reach
        new, c_before, pairs_ok = step_checked(before, tau[idx], model, far)
        if lb is not None and far is not None:  # measured clearances are exact below reach
            lb[idx] = np.where(far, lb_idx, np.minimum(c_before, reach)) - move
        for q, e in enumerate(idx.tolist()):
            if not settle[e] and c_before[q, 0] < cs:
                lead_e = before[q, 0]
                fail(e, f"leader within {cs:.3f} m of an obstacle at ({lead_e[0]:.2f}, {lead_e[1]:.2f})", cacheable=False)
                active[e] = False
        x[idx] = np.where(active[idx][:, None, None], new, before)
        steps[idx] += 1
        moved = np.max(np.abs(x[idx] - before), axis=(1, 2))
        for e in idx.tolist():
            if active[e] and record[e]:
                states[e].append(x[e].copy())
        still = []
        for q, e in enumerate(idx.tolist()):
            if not active[e]:
                continue
            if not settle[e]:
                if not pairs_ok[q]:
                    fail(e, f"robots closer than {model.pair_min:.3f} m or beyond r_s near ({x[e, 0, 0]:.2f}, {x[e, 0, 1]:.2f})")
                    active[e] = False
                elif k[e] >= n_sub[e]:
                    enter_settle(np.array([e]))
            elif moved[q] < 1e-6:
                still.append(e)
        finish(still)
    return [r for r in result if r is not None]
