"""A whole edge prediction in one compiled call (formation.planning.prediction's model): the closed
form for rigid translations in free space, the edges certain to fail, the leader alone, else the
controller run (move phase: one leader sub-step and one control step per period; settle phase until
settled, stalled or out of budget), the final checks, and the edge's cost terms g_f (eq. 1) and g_o
(eq. 3). `predict` takes a batch of edges of one team size; arrays in, arrays out.

Every threshold test that decides something also notes how far it was from flipping (`margin`),
so a comparison with another implementation can tell a tie from a difference.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

from formation.kernels.controller import (
    Guard,
    Params,
    backoff,
    barrier_velocities,
    cbf_velocities,
    laplacian,
    new_guard,
    note,
    obstacle_terms,
    pair_scan,
    pairs_ok,
    set_guard,
)
from formation.kernels.geometry import INF, boxes_clear, clearance, clearance_near, in_box, obstacles_near, pairwise_sum

# outcome codes (formation.planning.prediction.REASONS words them)
OK = 0
SLOT_IN_OBSTACLE = 1  # info: agent, slot x, y, depth
LEADER_NEAR_OBSTACLE = 2  # info: x, y
LEADER_OUT_OF_BOUNDS = 3  # info: x, y
PAIRS_WHILE_MOVING = 4  # info: leader x, y
FOLLOWERS_STALLED = 5  # info: slot error
PAIRS_AFTER_SETTLING = 6

SWEEP_STEP = 0.2  # m between the points at which a rigid translation's swept segments are measured


class Work(NamedTuple):
    """Buffers of one team size (N robots, K obstacles), reused edge after edge."""

    x: np.ndarray  # (N, 2)
    new: np.ndarray
    u: np.ndarray
    og: np.ndarray
    clear: np.ndarray  # (N,)
    lb: np.ndarray
    h: np.ndarray
    far: np.ndarray  # bool (N,)
    moving: np.ndarray
    bad: np.ndarray
    cand: np.ndarray  # int (K,)
    lap: np.ndarray  # (N, N) the formation graph's Laplacian
    z: np.ndarray  # (N, 2) scratch
    row: np.ndarray  # (N,) scratch
    qa: np.ndarray  # (N + K + 8, 2): a CBF-QP's constraints
    qb: np.ndarray  # (N + K + 8,)
    guard: Guard
    mg: np.ndarray  # (1,): the least margin of a deciding threshold test


@njit(cache=True, nogil=True)
def new_work(n: int, k: int, pr: Params) -> Work:
    moving = np.ones(n, dtype=np.bool_)
    moving[0] = False
    return Work(
        np.zeros((n, 2)),
        np.zeros((n, 2)),
        np.zeros((n, 2)),
        np.zeros((n, 2)),
        np.zeros(n),
        np.zeros(n),
        np.zeros(n),
        np.zeros(n, dtype=np.bool_),
        moving,
        np.zeros(n, dtype=np.bool_),
        np.zeros(max(k, 1), dtype=np.int64),
        laplacian(n, pr),
        np.zeros((n, 2)),
        np.zeros(n),
        np.zeros((n + k + 8, 2)),
        np.zeros(n + k + 8),
        new_guard(n),
        np.full(1, INF),
    )


@njit(cache=True, nogil=True)
def substeps(length: float, pr: Params, mg: np.ndarray) -> int:
    """Leader sub-steps (one per control period at v_leader) of an edge of this length; 0 for none."""
    if length > 0:
        q = length / pr.sub_len
        note(mg, q, float(round(q)))
        return max(1, math.ceil(q))
    return 0


@njit(cache=True, nogil=True)
def clearance_exact(x: np.ndarray, obs: np.ndarray, poly: np.ndarray, out: np.ndarray) -> None:
    """Every robot's exact clearance (out (N,)), each search starting at its neighbour's nearest obstacle."""
    k = -1
    for i in range(x.shape[0]):
        out[i], found = clearance_near(x[i, 0], x[i, 1], obs, poly, INF, k)
        if found >= 0:
            k = found


@njit(cache=True, nogil=True)
def swept_free(
    ax: float,
    ay: float,
    dx: float,
    dy: float,
    tau: np.ndarray,
    length: float,
    need: float,
    obs: np.ndarray,
    poly: np.ndarray,
    mg: np.ndarray,
) -> bool:
    """Does every robot of the rigid translation (leader a -> a + delta, slots tau) keep a clearance
    above `need` along its whole segment? Measured at points h apart with h / 2 to spare (clearance
    is 1-Lipschitz), so a yes is certain. Only the obstacles whose bounding box comes within the
    cap of the box swept by the team are measured (the others are at least that far from every point)."""
    n = tau.shape[0]
    k = max(1, math.ceil(length / SWEEP_STEP))
    margin = need + 0.5 * length / k
    cap = margin + 1e-9
    lox, loy, hix, hiy = INF, INF, -INF, -INF
    for i in range(n):
        for px, py in ((ax + tau[i, 0], ay + tau[i, 1]), ((ax + tau[i, 0]) + dx, (ay + tau[i, 1]) + dy)):
            lox, loy, hix, hiy = min(lox, px), min(loy, py), max(hix, px), max(hiy, py)
    cand = np.empty(obs.shape[1], dtype=np.int64)
    count = obstacles_near(obs, lox, loy, hix, hiy, cap, cand)
    if count == 0:
        note(mg, cap, margin)  # every clearance is at least cap
        return True
    sub = obs[:, cand[:count]]
    sub_poly = poly[cand[:count]]
    for q in range(k + 1):
        t = min(q / k, 1.0)
        for i in range(n):
            c = clearance((ax + tau[i, 0]) + t * dx, (ay + tau[i, 1]) + t * dy, sub, sub_poly, cap)
            note(mg, c, margin)
            if not c > margin:
                return False
    return True


@njit(cache=True, nogil=True)
def same_rows(a: np.ndarray, b: np.ndarray) -> bool:
    """Are two (N, 2) arrays equal element by element?"""
    for i in range(a.shape[0]):  # noqa: SIM110 (a loop: nopython code)
        if a[i, 0] != b[i, 0] or a[i, 1] != b[i, 1]:
            return False
    return True


@njit(cache=True, nogil=True)
def tau_extent(tau: np.ndarray) -> tuple[float, float]:
    """The least and the largest distance between two slots of offsets tau (N, 2) (N >= 2)."""
    n = tau.shape[0]
    near2, far2 = INF, 0.0
    for i in range(n):
        for j in range(n):
            tx, ty = tau[i, 0] - tau[j, 0], tau[i, 1] - tau[j, 1]
            s = tx * tx + ty * ty
            far2 = max(far2, s)
            if i != j:
                near2 = min(near2, s)
    return math.sqrt(near2), math.sqrt(far2)


@njit(cache=True, nogil=True)
def fast_translation(
    x0: np.ndarray, b: np.ndarray, tau: np.ndarray, c0: np.ndarray, obs: np.ndarray, poly: np.ndarray, box: np.ndarray, pr: Params,
    x1: np.ndarray, c_end: np.ndarray, mg: np.ndarray, extent: np.ndarray,
) -> bool:  # fmt: skip
    """The closed-form prediction in free space (formation.planning.prediction's proposition): when
    every follower starts in its slot and no barrier can act on the way, all followers move rigidly
    with the leader and settle in their slots. Writes the end (the slots x1) and its clearances.
    extent (2,): `tau_extent` of tau (the caller's, kept while tau stays the same)."""
    n = x0.shape[0]
    tol = pr.settle_tol
    ax, ay = x0[0, 0], x0[0, 1]
    dx, dy = b[0] - ax, b[1] - ay
    length = math.sqrt(dx * dx + dy * dy)
    for i in range(n):
        x1[i, 0], x1[i, 1] = b[0] + tau[i, 0], b[1] + tau[i, 1]
        ex, ey = x0[i, 0] - (ax + tau[i, 0]), x0[i, 1] - (ay + tau[i, 1])
        e2 = ex * ex + ey * ey
        note(mg, e2, tol * tol)
        if not e2 <= tol * tol:
            return False
        if not (in_box(x0[i, 0], x0[i, 1], box) and in_box(x1[i, 0], x1[i, 1], box)):
            return False
    if n > 1:
        near, far = extent[0], extent[1]
        note(mg, near, pr.d_c - 1e-9)
        note(mg, far, pr.r_a - length - 2 * tol)
        if not (near >= pr.d_c - 1e-9 and far <= pr.r_a - length - 2 * tol):
            return False
        # leader-follower relative positions tau_i - s u, s in [0, lag]: their distance to 0. With
        # alpha = k k_f dt <= 1 the common slot error after a leader sub-step never exceeds
        # v_leader / (k k_f) (followers then move at v_leader <= v_max, unsaturated).
        lag = length
        bound = pr.v_leader / (pr.k * pr.k_f) + tol
        if pr.k * pr.k_f * pr.dt <= 1.0 and pr.k * pr.k_f * bound <= pr.v_max + 1e-12:
            lag = min(length, bound)
        div = length if length > 0 else 1.0
        ux, uy = dx / div, dy / div
        lim = (pr.d_c - 1e-9) ** 2
        for i in range(1, n):
            s = min(max(tau[i, 0] * ux + tau[i, 1] * uy, 0.0), lag)
            cx, cy = tau[i, 0] - s * ux, tau[i, 1] - s * uy
            c2 = cx * cx + cy * cy
            note(mg, c2, lim)
            if not c2 >= lim:
                return False
    clearance_exact(x1, obs, poly, c_end)
    if obs.shape[1]:
        need = pr.c_c + 0.5 * length + tol
        cs_min, ce_min = np.min(c0), np.min(c_end)
        note(mg, cs_min, need)
        note(mg, ce_min, need)
        if cs_min > need and ce_min > need:
            return True
        note(mg, cs_min, pr.c_c + tol)
        note(mg, ce_min, pr.c_c + tol)
        if cs_min > pr.c_c + tol and ce_min > pr.c_c + tol:
            return swept_free(ax, ay, dx, dy, tau, length, pr.c_c + tol, obs, poly, mg)
        return False
    return True


@njit(cache=True, nogil=True)
def doomed(
    x0: np.ndarray,
    b: np.ndarray,
    tau: np.ndarray,
    c0: np.ndarray,
    obs: np.ndarray,
    poly: np.ndarray,
    pr: Params,
    info: np.ndarray,
    mg: np.ndarray,
) -> int:
    """An outcome code for an edge certain to fail before any step, else OK. Sound: the leader's
    sub-step positions are fixed (the run fails where one has clearance below c_s); a follower never
    ends with clearance below min(c_s, its start clearance) (the back-off), and clearance is
    1-Lipschitz, so a slot deeper in an obstacle than stall_tol beyond that floor means a stall."""
    n = x0.shape[0]
    cs = pr.c_s
    if n > 1:
        worst, wi, wcl = -INF, 0, 0.0
        for i in range(1, n):
            cl = clearance(b[0] + tau[i, 0], b[1] + tau[i, 1], obs, poly, cs)
            gap = min(cs, c0[i]) - cl
            if gap > worst:
                worst, wi, wcl = gap, i, cl
        note(mg, worst, pr.stall_tol)
        if worst > pr.stall_tol:
            info[0], info[1], info[2], info[3] = wi, b[0] + tau[wi, 0], b[1] + tau[wi, 1], -wcl
            return SLOT_IN_OBSTACLE
    ax, ay = x0[0, 0], x0[0, 1]
    dx, dy = b[0] - ax, b[1] - ay
    k = substeps(math.sqrt(dx * dx + dy * dy), pr, mg)
    for q in range(1, k + 1):
        f = q / k
        px, py = ax + dx * f, ay + dy * f
        c = clearance(px, py, obs, poly, cs)
        note(mg, c, cs)
        if c < cs:
            info[0], info[1] = px, py
            return LEADER_NEAR_OBSTACLE
    return OK


@njit(cache=True, nogil=True)
def slot_error(x: np.ndarray, tau: np.ndarray) -> float:
    """The largest distance of a robot from its slot (leader + tau)."""
    e2 = 0.0
    for i in range(x.shape[0]):
        ex, ey = x[i, 0] - (x[0, 0] + tau[i, 0]), x[i, 1] - (x[0, 1] + tau[i, 1])
        e2 = max(e2, ex * ex + ey * ey)
    return math.sqrt(e2)


@njit(cache=True, nogil=True)
def free_of_obstacles(
    x: np.ndarray, tau: np.ndarray, obs: np.ndarray, poly: np.ndarray, box: np.ndarray, pr: Params, mg: np.ndarray
) -> bool:
    """Do the robots at x and at their slots (leader + tau) all stand inside the bounds with a
    clearance of at least c_c (the obstacle barrier inactive)?"""
    n = x.shape[0]
    lo = np.full((1, 2), INF)
    hi = np.full((1, 2), -INF)
    for i in range(n):
        for px, py in ((x[i, 0], x[i, 1]), (x[0, 0] + tau[i, 0], x[0, 1] + tau[i, 1])):
            lo[0, 0], lo[0, 1] = min(lo[0, 0], px), min(lo[0, 1], py)
            hi[0, 0], hi[0, 1] = max(hi[0, 0], px), max(hi[0, 1], py)
    if not (in_box(lo[0, 0], lo[0, 1], box) and in_box(hi[0, 0], hi[0, 1], box)):
        return False
    if not obs.shape[1] or boxes_clear(lo, hi, obs, pr.c_c)[0]:
        return True
    for i in range(n):
        for px, py in ((x[i, 0], x[i, 1]), (x[0, 0] + tau[i, 0], x[0, 1] + tau[i, 1])):
            c = clearance(px, py, obs, poly, pr.c_c)
            note(mg, c, pr.c_c)
            if not c >= pr.c_c:
                return False
    return True


@njit(cache=True, nogil=True)
def team_pairs_ok(x: np.ndarray, pr: Params, mg: np.ndarray) -> bool:
    """Every pair at least the pair safety distance apart and closer than r_s."""
    n = x.shape[0]
    near2, far2 = INF, 0.0
    for i in range(n):
        for j in range(i + 1, n):
            dx, dy = x[i, 0] - x[j, 0], x[i, 1] - x[j, 1]
            s = dx * dx + dy * dy
            near2, far2 = min(near2, s), max(far2, s)
    pm = pr.pair_min - 1e-12
    note(mg, near2, pm * pm)
    note(mg, far2, pr.r_s * pr.r_s)
    return near2 >= pm * pm and far2 < pr.r_s * pr.r_s


@njit(cache=True, nogil=True)
def keep_state(states: np.ndarray, count: int, x: np.ndarray) -> np.ndarray:
    """Append x to the recorded states (growing the buffer); returns the buffer."""
    if count >= states.shape[0]:
        bigger = np.empty((2 * states.shape[0] + 8, x.shape[0], 2))
        bigger[:count] = states[:count]
        states = bigger
    states[count] = x
    return states


@njit(cache=True, nogil=True)
def step(w: Work, tau: np.ndarray, obs: np.ndarray, poly: np.ndarray, box: np.ndarray, pr: Params, has_obs: bool) -> tuple[int, bool]:
    """One control step of the followers from w.x into w.new (the leader held); w.clear gets the
    clearances of w.x (exact below reach), w.lb the clearance lower bounds of the next state.
    Returns the halvings and whether every pair of the new state is safe (`pairs_ok`)."""
    x, n = w.x, w.x.shape[0]
    far, lb, new, u, clear = w.far, w.lb, w.new, w.u, w.clear
    for i in range(n):
        far[i] = has_obs and lb[i] >= pr.reach
    obstacle_terms(x, w.far, obs, poly, pr, w.cand, w.clear, w.og)
    pair_scan(x, w.guard.pp, pr.max_move, pr)
    if pr.cbf:
        cbf_velocities(x, tau, obs, poly, pr, w.u, w.qa, w.qb)
    else:
        barrier_velocities(x, tau, w.guard.pp, w.og, w.lap, pr, w.u, w.z, w.row)
    halvings = 0
    if set_guard(w.guard, x, w.clear, box, pr, pr.max_move):
        dt = pr.dt
        for i in range(n):
            new[i, 0] = x[i, 0] + dt * u[i, 0]
            new[i, 1] = x[i, 1] + dt * u[i, 1]
    else:
        halvings = backoff(x, w.u, w.moving, pr.dt, w.guard, obs, poly, box, pr, w.h, w.new, w.bad, w.mg)
    ok = pairs_ok(w.guard, x, w.new, pr, w.mg)
    if has_obs:
        for i in range(n):
            lb[i] = (lb[i] if far[i] else min(clear[i], pr.reach)) - pr.max_move
    return halvings, ok


@njit(cache=True, nogil=True)
def run(
    x0: np.ndarray, b: np.ndarray, tau: np.ndarray, c0: np.ndarray, snap: bool, record: bool, obs: np.ndarray, poly: np.ndarray,
    box: np.ndarray, pr: Params, w: Work, xout: np.ndarray, cout: np.ndarray, info: np.ndarray, states: np.ndarray,
) -> tuple[int, int, int, int, np.ndarray]:  # fmt: skip
    """The controller run of one edge: the leader moves from x0[0] to b in sub-steps while the
    followers run the law towards leader + tau, then they settle. Returns (code, steps, halvings,
    recorded states, their buffer); writes the end (xout: the slots when free-space settling is
    completed analytically with `snap`) and its clearances (cout: c0 on failure)."""
    n = x0.shape[0]
    mg = w.mg
    x = w.x
    x[:] = x0
    has_obs = obs.shape[1] > 0
    for i in range(n):
        w.lb[i] = c0[i] - pr.max_move  # the first step comes after the leader's first sub-step
    ax, ay = x0[0, 0], x0[0, 1]
    dx, dy = b[0] - ax, b[1] - ay
    n_sub = substeps(math.sqrt(dx * dx + dy * dy), pr, mg)
    count = 0
    if record:
        states = keep_state(states, count, x)
        count += 1
    steps = halvings = k = j = since = budget = 0
    best = 0.0
    settle = n_sub == 0
    budget_q = 0.5
    if settle:
        best = slot_error(x, tau)
        budget_q = best / pr.step_max
        budget = pr.settle_steps + 2 * math.ceil(budget_q)
    while True:
        if not settle:
            k += 1
            f = k / n_sub
            lx, ly = ax + dx * f, ay + dy * f
            if not in_box(lx, ly, box):
                xout[:] = x
                cout[:] = c0
                info[0], info[1] = lx, ly
                return LEADER_OUT_OF_BOUNDS, steps, halvings, count, states
            x[0, 0], x[0, 1] = lx, ly
        else:
            err = slot_error(x, tau)
            note(mg, err, pr.settle_tol)
            if j >= budget:
                note(mg, budget_q, float(round(budget_q)))  # the budget decided: how near its ceil was to flipping
                break
            if err < pr.settle_tol:
                break
            if best > 0:
                note(mg, err, best * 0.99)
            if err < best * 0.99:
                best, since = err, 0
            else:
                since += 1
                if since >= 4:  # no progress for 4 steps: settled (possibly stalled)
                    break
            j += 1
        h, safe = step(w, tau, obs, poly, box, pr, has_obs)
        halvings += h
        if not settle:
            note(mg, w.clear[0], pr.c_s)
            if w.clear[0] < pr.c_s:
                xout[:] = x
                cout[:] = c0
                info[0], info[1] = x[0, 0], x[0, 1]
                return LEADER_NEAR_OBSTACLE, steps, halvings, count, states
        moved = 0.0
        new = w.new
        for i in range(n):
            moved = max(moved, abs(new[i, 0] - x[i, 0]), abs(new[i, 1] - x[i, 1]))
        x[:] = w.new
        steps += 1
        if record:
            states = keep_state(states, count, x)
            count += 1
        if not settle:
            if not safe:
                xout[:] = x
                cout[:] = c0
                info[0], info[1] = x[0, 0], x[0, 1]
                return PAIRS_WHILE_MOVING, steps, halvings, count, states
            if k >= n_sub:
                settle = True
                best = slot_error(x, tau)
                budget_q = best / pr.step_max
                budget = pr.settle_steps + 2 * math.ceil(budget_q)
                since = j = 0
        else:
            note(mg, moved, 1e-6)
            if moved < 1e-6:
                break
    # settled: the final checks
    err = slot_error(x, tau)
    pairs = team_pairs_ok(x, pr, mg) if n > 1 else True
    free = False
    if snap:
        note(mg, err, pr.settle_tol)
        if err < pr.settle_tol:
            free = free_of_obstacles(x, tau, obs, poly, box, pr, mg)
    note(mg, err, pr.stall_tol)
    if err > pr.stall_tol:
        xout[:] = x
        cout[:] = c0
        info[0] = err
        return FOLLOWERS_STALLED, steps, halvings, count, states
    if not pairs:
        xout[:] = x
        cout[:] = c0
        return PAIRS_AFTER_SETTLING, steps, halvings, count, states
    if free:
        for i in range(n):
            xout[i, 0], xout[i, 1] = x[0, 0] + tau[i, 0], x[0, 1] + tau[i, 1]
        if record:
            states = keep_state(states, count, xout)
            count += 1
    else:
        xout[:] = x
    clearance_exact(xout, obs, poly, cout)
    return OK, steps, halvings, count, states


@njit(cache=True, nogil=True)
def predict_one(
    x0: np.ndarray, b: np.ndarray, tau: np.ndarray, c0: np.ndarray, allow_fast: bool, record: bool, snap: bool, obs: np.ndarray,
    poly: np.ndarray, box: np.ndarray, pr: Params, w: Work, xout: np.ndarray, cout: np.ndarray, info: np.ndarray, states: np.ndarray,
    extent: np.ndarray,
) -> tuple[int, int, int, bool, int, np.ndarray]:  # fmt: skip
    """One edge: the closed form where it holds (allow_fast and not record), else an edge certain to
    fail, else the leader alone in closed form, else the run. Returns (code, steps, halvings, fast,
    recorded states, their buffer)."""
    n = x0.shape[0]
    w.mg[0] = INF
    if allow_fast and not record and fast_translation(x0, b, tau, c0, obs, poly, box, pr, xout, cout, w.mg, extent):
        dx, dy = b[0] - x0[0, 0], b[1] - x0[0, 1]
        return OK, substeps(math.sqrt(dx * dx + dy * dy), pr, w.mg), 0, True, 0, states
    if obs.shape[1]:
        code = doomed(x0, b, tau, c0, obs, poly, pr, info, w.mg)
        if code != OK:
            xout[:] = x0
            cout[:] = c0
            return code, 0, 0, False, 0, states
    if n == 1 and allow_fast and not record and in_box(x0[0, 0], x0[0, 1], box) and in_box(b[0], b[1], box):
        # the leader alone: it fails only where a sub-step comes within c_s of an obstacle (ruled
        # out above) or leaves the bounds (impossible between two points inside them)
        xout[0, 0], xout[0, 1] = b[0], b[1]
        cout[0] = clearance(b[0], b[1], obs, poly, INF)
        dx, dy = b[0] - x0[0, 0], b[1] - x0[0, 1]
        return OK, substeps(math.sqrt(dx * dx + dy * dy), pr, w.mg), 0, True, 0, states
    code, steps, halvings, count, states = run(x0, b, tau, c0, snap, record, obs, poly, box, pr, w, xout, cout, info, states)
    return code, steps, halvings, False, count, states


@njit(cache=True, nogil=True)
def cost_terms(x: np.ndarray, tau: np.ndarray, beta: float, c: np.ndarray, c_parent: np.ndarray, o_s: float) -> tuple[float, float, float]:
    """g_f (eq. 1: E_f / (N^2 beta), E_f = 1/2 sum_i sum_j ||Y_ij||) and g_o (eq. 3 with both
    clearance sets clipped to [0, o_s]) of an edge ending at x, and the mean clipped clearance there
    (what the search's heuristic needs of a state); summed in numpy's order."""
    n = x.shape[0]
    g_f = 0.0
    if n >= 2:
        d = np.empty(n * n)
        for i in range(n):
            yx, yy = x[i, 0] - tau[i, 0], x[i, 1] - tau[i, 1]
            for j in range(n):
                dx, dy = yx - (x[j, 0] - tau[j, 0]), yy - (x[j, 1] - tau[j, 1])
                d[i * n + j] = dx * dx + dy * dy
        for q in range(n * n):  # apart, so that the square roots vectorise
            d[q] = math.sqrt(d[q])
        if beta > 0:
            g_f = 0.5 * pairwise_sum(d, 0, n * n) / (n * n * beta)
    least = INF
    m, clipped = np.empty(n), np.empty(n)
    for i in range(n):
        ci = min(max(c[i], 0.0), o_s)
        clipped[i] = ci
        least = min(least, ci)
        m[i] = ci - min(max(c_parent[i], 0.0), o_s)
    a = (o_s - least) / o_s
    return g_f, a * math.exp(-a * (pairwise_sum(m, 0, n) / n)), pairwise_sum(clipped, 0, n) / n


@njit(cache=True, nogil=True)
def predict(
    x0: np.ndarray, b: np.ndarray, tau: np.ndarray, c0: np.ndarray, beta: np.ndarray, allow_fast: bool, snap: bool, obs: np.ndarray,
    poly: np.ndarray, box: np.ndarray, pr: Params, code: np.ndarray, info: np.ndarray, xout: np.ndarray, cout: np.ndarray,
    steps: np.ndarray, halvings: np.ndarray, fast: np.ndarray, margin: np.ndarray, g: np.ndarray,
) -> None:  # fmt: skip
    """M edges of one team size (x0, tau (M, N, 2), b (M, 2), c0 (M, N) the start's clearances,
    exact or lower bounds, beta (M,) the target formation's scale): per edge its outcome code and
    info, end state and clearances, steps, halvings, closed form or not, margin, and for a
    successful edge g (M, 3): its cost terms g_f, g_o against c0 and its end's mean clipped
    clearance."""
    m, n = x0.shape[0], x0.shape[1]
    w = new_work(n, obs.shape[1], pr)
    none = np.zeros((0, n, 2))
    extent = np.zeros(2)
    for e in range(m):
        if n > 1 and allow_fast and (e == 0 or not same_rows(tau[e], tau[e - 1])):
            extent[0], extent[1] = tau_extent(tau[e])
        c, s, h, f, _, _ = predict_one(
            x0[e], b[e], tau[e], c0[e], allow_fast, False, snap, obs, poly, box, pr, w, xout[e], cout[e], info[e], none, extent
        )
        code[e], steps[e], halvings[e], fast[e], margin[e] = c, s, h, f, w.mg[0]
        if c == OK:
            g[e, 0], g[e, 1], g[e, 2] = cost_terms(xout[e], tau[e], beta[e], cout[e], c0[e], pr.o_s)


@njit(cache=True, nogil=True)
def predict_recorded(
    x0: np.ndarray, b: np.ndarray, tau: np.ndarray, c0: np.ndarray, snap: bool, obs: np.ndarray, poly: np.ndarray, box: np.ndarray,
    pr: Params, xout: np.ndarray, cout: np.ndarray, info: np.ndarray,
) -> tuple[int, int, int, float, np.ndarray]:  # fmt: skip
    """One edge run with its states recorded (no closed form): returns (code, steps, halvings,
    margin, states (S, N, 2))."""
    n = x0.shape[0]
    w = new_work(n, obs.shape[1], pr)
    c, s, h, _, count, states = predict_one(
        x0, b, tau, c0, False, True, snap, obs, poly, box, pr, w, xout, cout, info, np.empty((64, n, 2)), np.zeros(2)
    )
    return c, s, h, w.mg[0], states[:count].copy()


@njit(cache=True, nogil=True)
def team_step(
    x: np.ndarray, tau: np.ndarray, obs: np.ndarray, poly: np.ndarray, box: np.ndarray, pr: Params, new: np.ndarray, clear: np.ndarray
) -> tuple[bool, int]:
    """One control step of a team as the prediction steps it (`step`, no robot known to be far):
    the new positions and the clearances of x (exact below reach); returns (every new pair safe,
    halvings)."""
    n = x.shape[0]
    w = new_work(n, obs.shape[1], pr)
    w.x[:] = x
    for i in range(n):
        w.lb[i] = -INF
    h, ok = step(w, tau, obs, poly, box, pr, obs.shape[1] > 0)
    new[:] = w.new
    clear[:] = w.clear
    return ok, h


@njit(cache=True, nogil=True)
def segment_safe(xa: np.ndarray, xb: np.ndarray, diag: float, obs: np.ndarray, poly: np.ndarray, box: np.ndarray, step: float) -> bool:
    """Is straight-line motion of every robot from xa to xb (N, 2) collision-free (boxes vs obstacles,
    boxes vs boxes, inside the bounds)? Sampled every `step` m with a convexity margin of step / 2
    (clearance is 1-Lipschitz); pairs checked against the footprint diagonal `diag`."""
    n = xa.shape[0]
    span2 = 0.0
    for i in range(n):
        dx, dy = xb[i, 0] - xa[i, 0], xb[i, 1] - xa[i, 1]
        span2 = max(span2, dx * dx + dy * dy)
    span = math.sqrt(span2)
    m = max(1, math.ceil(span / step))
    lim = (diag + 2 * span + 1e-9) ** 2
    d2 = diag * diag
    # the obstacles whose bounding box comes within `step` of the box the team sweeps (no other can
    # come within step of a sampled point)
    lox, loy, hix, hiy = INF, INF, -INF, -INF
    for i in range(n):
        lox, hix = min(lox, xa[i, 0], xb[i, 0]), max(hix, xa[i, 0], xb[i, 0])
        loy, hiy = min(loy, xa[i, 1], xb[i, 1]), max(hiy, xa[i, 1], xb[i, 1])
    near = np.empty(obs.shape[1], dtype=np.int64)
    count = obstacles_near(obs, lox, loy, hix, hiy, step, near)
    sub, sub_poly = obs[:, near[:count]], poly[near[:count]]
    for q in range(m + 1):
        f = q / m
        for i in range(n):
            px, py = xa[i, 0] + (xb[i, 0] - xa[i, 0]) * f, xa[i, 1] + (xb[i, 1] - xa[i, 1]) * f
            if not in_box(px, py, box):
                return False
            if count and clearance(px, py, sub, sub_poly, step) <= 0.5 * step:
                return False
    for i in range(n):
        for j in range(n):
            if i == j:
                continue
            dx, dy = xa[i, 0] - xa[j, 0], xa[i, 1] - xa[j, 1]
            if not dx * dx + dy * dy < lim:
                continue  # each robot moves <= span: this pair cannot come within diag
            for q in range(m + 1):
                f = q / m
                ix, iy = xa[i, 0] + (xb[i, 0] - xa[i, 0]) * f, xa[i, 1] + (xb[i, 1] - xa[i, 1]) * f
                jx, jy = xa[j, 0] + (xb[j, 0] - xa[j, 0]) * f, xa[j, 1] + (xb[j, 1] - xa[j, 1]) * f
                ex, ey = ix - jx, iy - jy
                if ex * ex + ey * ey < d2:
                    return False
    return True


@njit(cache=True, nogil=True)
def thin(states: np.ndarray, spacing: float, diag: float, obs: np.ndarray, poly: np.ndarray, box: np.ndarray, step: float) -> np.ndarray:
    """The states (S, N, 2) of a recorded run to keep as waypoints (their indices, the first first):
    consecutive kept ones at most `spacing` m apart per robot (the first and last always kept) where
    the straight way between them is safe (`segment_safe`), else every state between them."""
    s_count, n = states.shape[0], states.shape[1]
    kept = np.empty(s_count + 1, dtype=np.int64)
    kept[0] = 0
    k = 1
    for s in range(1, s_count - 1):
        far2 = 0.0
        for i in range(n):
            dx, dy = states[s, i, 0] - states[kept[k - 1], i, 0], states[s, i, 1] - states[kept[k - 1], i, 1]
            far2 = max(far2, dx * dx + dy * dy)
        if math.sqrt(far2) >= spacing:
            kept[k] = s
            k += 1
    kept[k] = s_count - 1
    k += 1
    out = np.empty(2 * s_count + 1, dtype=np.int64)
    out[0] = kept[0]
    o = 1
    for q in range(k - 1):
        a, b = kept[q], kept[q + 1]
        if segment_safe(states[a], states[b], diag, obs, poly, box, step):
            out[o] = b
            o += 1
        else:  # every controller step between a and b
            for s in range(a + 1, b + 1):
                out[o] = s
                o += 1
    return out[:o].copy()
