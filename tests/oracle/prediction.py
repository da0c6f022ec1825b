"""The numpy edge prediction of commit 0469354, frozen as the compiled kernels' oracle (tests
only); an outcome also carries the back-off halvings of its run."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import linear_sum_assignment

from formation.params import ControlParams
from tests.oracle.control import Model, pair_sq, step_checked
from tests.oracle.geometry import sq_norm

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
    halvings: int = 0  # back-off halvings summed over the run's steps and robots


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
    settling in their slots; each robot stays on the segment from its start slot to its end slot.
    Barriers stay inactive when every robot's clearance exceeds c_c (+ tolerance) at both ends with
    L/2 to spare (clearance is 1-Lipschitz) or, failing that, along its whole segment
    (`_swept_free`); when every leader-follower distance over the lag stays >= d_c; when follower
    pairs are >= d_c; and when all pairs stay below r_a.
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
        maybe = np.nonzero(~free & (c_start.min(axis=1) > model.clear.c_c + tol) & (c_end.min(axis=1) > model.clear.c_c + tol))[0]
        if maybe.size:
            free[maybe] = _swept_free(a[idx[maybe]], delta[idx[maybe]], tau[idx[maybe]], length[idx[maybe]], model.clear.c_c + tol, model)
    else:
        free = np.ones(idx.size, dtype=bool)
    steps = _substeps(length, c)
    for q, m in enumerate(idx.tolist()):
        if free[q]:
            out[m] = EdgeOutcome(True, "", x1[m], c_end[q], int(steps[m]), fast=True)
    return out


_SWEEP_STEP = 0.2  # m between the points at which a rigid translation's swept segments are measured


def _swept_free(a: Array, delta: Array, tau: Array, length: Array, need: float, model: Model) -> NDArray[np.bool_]:
    """Does every robot of each rigid translation (leader a -> a + delta, slots tau (M, N, 2)) keep a
    clearance above `need` along its whole segment a + tau_i + t delta, t in [0, 1]? Measured at
    points h apart, each with h / 2 to spare (clearance is 1-Lipschitz), so a yes is certain."""
    k = np.maximum(1, np.ceil(length / _SWEEP_STEP)).astype(int)  # intervals per edge
    kmax = int(k.max())
    t = np.minimum(np.arange(kmax + 1)[None, :] / k[:, None], 1.0)  # (M, K + 1), repeats the end
    pts = a[:, None, None] + tau[:, None] + t[:, :, None, None] * delta[:, None, None]  # (M, K + 1, N, 2)
    margin = need + 0.5 * length / k  # (M,)
    cl = model.world.clearance(pts.reshape(-1, 2), cap=float(margin.max()) + 1e-9).reshape(pts.shape[0], -1)
    return cl.min(axis=1) > margin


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
    pool = EdgePool(model, record=record, allow_fast=allow_fast, cache=cache, snap=snap)
    done = dict(pool.submit(requests))
    while pool.running:
        done.update(pool.tick())
    return [done[i] for i in range(len(requests))]


class EdgePool:
    """Edge predictions (`simulate_edges`, with its options) that run while the caller goes on, and
    that new edges join while others run: `submit` answers at once what needs no controller (the
    closed form, the cache, an edge certain to fail) and starts the rest; `tick` advances every
    running edge by one control period and returns those that ended. An edge's outcome is the same
    whenever it starts (see `_Run`). Edges are numbered in submission order, from 0."""

    def __init__(
        self, model: Model, *, record: bool = False, allow_fast: bool = True, cache: PredictionCache | None = None, snap: bool | None = None
    ) -> None:
        snap = (allow_fast and not record) if snap is None else snap
        if model.control.mode != "barrier":
            # the shortcuts are proven for the gradient law only (a CBF pair constraint can act above d_c)
            allow_fast, cache, snap = False, None, False
        self.model, self.record, self.allow_fast, self.cache = model, record, allow_fast, cache
        self._run = _Run(model, snap)
        self._ids: list[int] = []  # run index -> edge number
        self._keys: dict[int, bytes] = {}  # run index -> cache key
        self._count = 0

    @property
    def running(self) -> int:
        return self._run.running

    @property
    def submitted(self) -> int:
        """Edges submitted so far: the next edge's number."""
        return self._count

    def submit(self, requests: list[EdgeRequest]) -> list[tuple[int, EdgeOutcome]]:
        """Number these edges and start them; returns (number, outcome) of those answered now."""
        model, w, cache, record = self.model, self.model.world, self.cache, self.record
        first = self._count
        self._count += len(requests)
        out: list[EdgeOutcome | None] = [None] * len(requests)
        keys: dict[int, bytes] = {}
        reqs = []
        for r in requests:
            x = np.array(r.x0, dtype=float)
            c_start = w.clearance(x) if r.c_start is None else r.c_start
            reqs.append(EdgeRequest(x, np.asarray(r.b, dtype=float), np.asarray(r.tau, dtype=float), c_start))
        if self.allow_fast and not record:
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
        if todo and reqs[todo[0]].tau.shape[0] == 1 and self.allow_fast and not record:
            todo = self._leader_alone(reqs, todo, out)
        if todo:
            started = self._run.add([reqs[i] for i in todo], [record or i in keys for i in todo])
            self._ids += [first + i for i in todo]
            self._keys.update({r: keys[i] for r, i in zip(started, todo, strict=True) if i in keys})
        return [(first + i, o) for i, o in enumerate(out) if o is not None]

    def _leader_alone(self, reqs: list[EdgeRequest], todo: list[int], out: list[EdgeOutcome | None]) -> list[int]:
        """A leader without followers, closed form: the run steps nobody, and it fails only where a
        leader sub-step comes within c_s of an obstacle (which `_doomed` has ruled out, from the same
        positions) or leaves the bounds (impossible between two points inside them: the bounds are a
        box). So an edge from and to points inside the bounds ends at b after one step per sub-step
        (tested equal to the run). Returns the edges left to run."""
        w = self.model.world
        a = np.stack([reqs[i].x0[0] for i in todo])
        b = np.stack([reqs[i].b for i in todo])
        inside = np.nonzero(w.in_bounds(a) & w.in_bounds(b))[0]
        if inside.size:
            clear = w.clearance(b[inside])
            steps = _substeps(np.linalg.norm(b[inside] - a[inside], axis=1), self.model.control)
            for q, m in enumerate(inside.tolist()):
                out[todo[m]] = EdgeOutcome(True, "", b[m][None].copy(), clear[q : q + 1], int(steps[q]), fast=True)
        return [i for m, i in enumerate(todo) if out[i] is None]

    def tick(self) -> list[tuple[int, EdgeOutcome]]:
        """One control period for every running edge; returns (number, outcome) of those that ended."""
        ended = []
        for r in self._run.tick():
            o = self._run.result[r]
            assert o is not None
            key = self._keys.pop(r, None)
            if key is not None and self.cache is not None:
                self.cache.store(key, o, self.model, o.x[0] + self._run.reqs[r].tau)
                o = EdgeOutcome(o.ok, o.reason, o.x, o.c_o, o.steps, cacheable=o.cacheable)
            self._run.result[r] = None  # handed over: the pool keeps no outcome
            ended.append((self._ids[r], o))
        return ended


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


class _Run:
    """The controller run behind `simulate_edges` and `EdgePool`: every edge follows the same per-edge
    program (move phase: one leader sub-step and one control step per period; settle phase: stop
    when settled, when 4 steps bring no 1 % progress, or after the step budget), all in lock step.
    Edges may join while others run: a batched step steps each edge as a run of its own would, so
    when an edge starts changes nothing in its outcome. All edges have one team size."""

    def __init__(self, model: Model, snap: bool) -> None:
        self.model, self.snap = model, snap
        self.reqs: list[EdgeRequest] = []
        self.record: list[bool] = []
        self.states: list[list[Array]] = []
        self.result: list[EdgeOutcome | None] = []
        self.x = self.tau = np.zeros((0, 0, 2))  # (M, N, 2); x, tau and lb take N at the first add
        self.a = self.b = np.zeros((0, 2))
        self.n_sub = self.steps = self.k = self.j = self.budget = self.since = self.halvings = np.zeros(0, dtype=int)
        self.active = self.settle = np.zeros(0, dtype=bool)
        self.best = np.zeros(0)
        # lower bounds of the robots' clearances at x: clearance is 1-Lipschitz and no robot moves more
        # than max_move between two control steps (a trial step, or the leader's sub-step of at most
        # v_leader dt <= step_max); a robot whose bound reaches obstacle_reach is not measured
        self.lb: Array | None = np.zeros((0, 0)) if model.world.n_obstacles else None

    @property
    def running(self) -> int:
        return int(np.count_nonzero(self.active))

    def add(self, reqs: list[EdgeRequest], record: list[bool]) -> list[int]:
        """Start these edges (their c_start known); returns their indices into `result`."""
        if not reqs:
            return []
        first = len(self.reqs)
        x = np.stack([r.x0 for r in reqs]).astype(float)
        a, b = x[:, 0].copy(), np.stack([r.b for r in reqs])
        m = len(reqs)
        n_sub = _substeps(np.linalg.norm(b - a, axis=1), self.model.control)
        if not first:
            self.x = self.tau = np.zeros((0, *x.shape[1:]))
            if self.lb is not None:
                self.lb = np.zeros((0, x.shape[1]))
        self.x = np.concatenate([self.x, x])
        self.tau = np.concatenate([self.tau, np.stack([r.tau for r in reqs])])
        self.a, self.b = np.concatenate([self.a, a]), np.concatenate([self.b, b])
        self.n_sub = np.concatenate([self.n_sub, n_sub])
        zeros = np.zeros(m, dtype=int)
        self.steps, self.k, self.j = np.concatenate([self.steps, zeros]), np.concatenate([self.k, zeros]), np.concatenate([self.j, zeros])
        self.budget, self.since = np.concatenate([self.budget, zeros]), np.concatenate([self.since, zeros])
        self.halvings = np.concatenate([self.halvings, zeros])
        self.best = np.concatenate([self.best, np.zeros(m)])
        self.active = np.concatenate([self.active, np.ones(m, dtype=bool)])
        self.settle = np.concatenate([self.settle, n_sub == 0])
        if self.lb is not None:  # (the first step comes after the leader's first sub-step)
            c0 = np.stack([np.asarray(r.c_start, dtype=float) for r in reqs])
            self.lb = np.concatenate([self.lb, c0 - self.model.max_move])
        self.reqs += reqs
        self.record += record
        self.states += [[x[q].copy()] if record[q] else [] for q in range(m)]
        self.result += [None] * m
        new = np.arange(first, first + m)
        if np.any(n_sub == 0):
            self._enter_settle(new[n_sub == 0])
        return new.tolist()

    def _slot_err(self, e: NDArray[np.intp]) -> Array:
        x = self.x[e]
        return np.sqrt(np.max(sq_norm(x - (x[:, :1] + self.tau[e])), axis=-1))

    def _enter_settle(self, e: NDArray[np.intp]) -> None:
        c = self.model.control
        err0 = self._slot_err(e)
        self.budget[e] = c.settle_steps + 2 * np.ceil(err0 / c.step_max).astype(int)
        self.best[e] = err0
        self.since[e] = 0
        self.j[e] = 0
        self.settle[e] = True

    def _fail(self, e: int, reason: str, cacheable: bool = True) -> None:
        c0 = self.reqs[e].c_start
        assert c0 is not None
        self.result[e] = EdgeOutcome(
            False,
            reason,
            self.x[e].copy(),
            c0,
            int(self.steps[e]),
            states=self.states[e],
            cacheable=cacheable,
            halvings=int(self.halvings[e]),
        )
        self.active[e] = False

    def _finish(self, done: list[int]) -> None:
        """End the runs `done` (all in one batch: their checks and clearances in one call each)."""
        if not done:
            return
        model, c = self.model, self.model.control
        e = np.array(done)
        xe = self.x[e]
        slots = xe[:, :1] + self.tau[e]
        err = np.sqrt(np.max(sq_norm(xe - slots), axis=-1))
        pairs = _pairs_ok(xe, model)
        free = np.zeros(e.size, dtype=bool)
        if self.snap:
            # Free-space settling completed analytically: with no obstacle or bound in reach, the slots
            # are the potential's only nearby equilibrium (V = 0 there), so the controller converges to them.
            near = err < c.settle_tol
            if near.any():
                free[near] = _free_of_obstacles_each(np.concatenate([xe[near], slots[near]], axis=1), model)
        end = np.where(free[:, None, None], slots, xe)
        clear = _clearance_rows(end, model)
        for q, ei in enumerate(done):
            if err[q] > c.stall_tol:
                self._fail(ei, f"followers stalled {err[q]:.2f} m from their slots")
            elif not pairs[q]:
                self._fail(ei, "robots closer than the safety distance after settling")
            else:
                if free[q] and self.record[ei]:
                    self.states[ei].append(end[q].copy())
                self.result[ei] = EdgeOutcome(
                    True, "", end[q].copy(), clear[q], int(self.steps[ei]), states=self.states[ei], halvings=int(self.halvings[ei])
                )
                self.active[ei] = False

    def tick(self) -> list[int]:
        """One control period for every running edge; returns the edges that ended in it."""
        c, w = self.model.control, self.model.world
        x, active, settle = self.x, self.active, self.settle
        before_active = np.nonzero(active)[0]
        stepping: list[int] = []
        mv = np.nonzero(active & ~settle)[0]
        if mv.size:
            self.k[mv] += 1
            a, b = self.a[mv], self.b[mv]
            lead = a + (b - a) * (self.k[mv] / self.n_sub[mv])[:, None]
            inb = w.in_bounds(lead)
            for q, e in enumerate(mv.tolist()):
                if not inb[q]:
                    self._fail(e, f"leader leaves the world bounds at ({lead[q, 0]:.2f}, {lead[q, 1]:.2f})", cacheable=False)
                else:  # the leader's clearance is checked with the step's own clearances below
                    x[e, 0] = lead[q]
                    stepping.append(int(e))
        st = np.nonzero(active & settle)[0]
        if st.size:
            err = self._slot_err(st)
            done = []
            for q, e in enumerate(st.tolist()):
                if self.j[e] >= self.budget[e] or err[q] < c.settle_tol:
                    done.append(e)
                    continue
                if err[q] < self.best[e] * 0.99:
                    self.best[e], self.since[e] = err[q], 0
                else:
                    self.since[e] += 1
                    if self.since[e] >= 4:  # no progress for 4 steps: settled (possibly stalled)
                        done.append(e)
                        continue
                self.j[e] += 1
                stepping.append(int(e))
            self._finish(done)
        if stepping:
            self._step(np.array(stepping))
        return [e for e in before_active.tolist() if not active[e]]

    def _step(self, idx: NDArray[np.intp]) -> None:
        model, x, active, settle = self.model, self.x, self.active, self.settle
        cs = model.clear.c_s
        before = x[idx].copy()
        far = None
        lb = self.lb
        if lb is not None:
            lb_idx = lb[idx]
            far = lb_idx >= model.obstacle_reach
        new, c_before, pairs_ok, halvings = step_checked(before, self.tau[idx], model, far)
        self.halvings[idx] += halvings
        if lb is not None and far is not None:  # measured clearances are exact below reach
            lb[idx] = np.where(far, lb_idx, np.minimum(c_before, model.obstacle_reach)) - model.max_move
        for q, e in enumerate(idx.tolist()):
            if not settle[e] and c_before[q, 0] < cs:
                lead_e = before[q, 0]
                self._fail(e, f"leader within {cs:.3f} m of an obstacle at ({lead_e[0]:.2f}, {lead_e[1]:.2f})", cacheable=False)
        x[idx] = np.where(active[idx][:, None, None], new, before)
        self.steps[idx] += 1
        moved = np.max(np.abs(x[idx] - before), axis=(1, 2))
        for e in idx.tolist():
            if active[e] and self.record[e]:
                self.states[e].append(x[e].copy())
        still = []
        for q, e in enumerate(idx.tolist()):
            if not active[e]:
                continue
            if not settle[e]:
                if not pairs_ok[q]:
                    self._fail(e, f"robots closer than {model.pair_min:.3f} m or beyond r_s near ({x[e, 0, 0]:.2f}, {x[e, 0, 1]:.2f})")
                elif self.k[e] >= self.n_sub[e]:
                    self._enter_settle(np.array([e]))
            elif moved[q] < 1e-6:
                still.append(e)
        self._finish(still)


def _simulate(reqs: list[EdgeRequest], model: Model, record: list[bool], snap: bool) -> list[EdgeOutcome]:
    """Run these edges (their c_start known) to their ends; see `_Run`. record: per edge, whether its
    states are kept."""
    run = _Run(model, snap)
    run.add(reqs, record)
    while run.running:
        run.tick()
    return [r for r in run.result if r is not None]
