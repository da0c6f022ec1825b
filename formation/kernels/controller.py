"""The barrier-function follower law and its discrete, backed-off control step, compiled: one code
path for the planner's prediction (every row of a team) and the follower processes (their own row).

Shapes: x, tau (N, 2) with row 0 the leader; the law moves rows 1..N-1. The formulas and their
decisions are formation.control's docstrings' (METHOD.md): recentred collision, connectivity and
obstacle barriers, per-agent speed saturation, and a back-off that halves an unsafe robot's step
(up to max_backoff times, then holds it) so no step crosses the pair safety distance or c_s.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

from formation.kernels.geometry import INF, clearance, fma, gap2, in_box, obstacles_near, pair, pairwise_sum

DENSE_PAIRS = 1024  # teams with N^2 up to this sum a row's pair terms relative to agent 0 (the numpy form's dense path)


class Params(NamedTuple):
    """The constants of a model (formation.control.Model.kernel_params), passed to every kernel."""

    k: float
    k_f: float
    k_n: float
    k_c: float
    k_m: float
    k_o: float
    v_max: float
    dt: float
    d_c: float
    r_a: float  # connectivity barrier activation, r_a_frac r_s
    r_s: float
    pair_min: float  # pair safety distance: max(d_s, footprint diagonal)
    c_s: float
    c_c: float
    reach: float  # obstacle_reach: c_c + step_max
    max_move: float  # the farthest a robot moves in one step (step_max, with rounding margin)
    step_max: float
    max_backoff: int
    settle_tol: float
    settle_steps: int
    stall_tol: float
    sub_len: float  # v_leader dt: a leader sub-step's length
    v_leader: float
    o_s: float
    cbf: bool  # the CBF-QP mode instead of the gradient law
    cbf_gamma: float


@njit(cache=True, nogil=True, inline="always")
def note(mg: np.ndarray, a: float, b: float) -> None:
    """Keep in mg[0] the least |a - b| of a threshold test that decided something."""
    d = abs(a - b)
    if d < mg[0]:
        mg[0] = d


@njit(cache=True, nogil=True)
def band_coef(s: float, lo: float, hi: float) -> float:
    """Coefficient of the recentred collision barrier V = (min{0, (s - hi^2)/(s - lo^2)})^2:
    grad V = coef grad(s) / 2, coef = 4 (s - a)(a - b)/(s - b)^3; zero outside lo < sqrt(s) < hi
    (C^1 at hi); below lo clamped to just above it."""
    a, b = hi * hi, lo * lo
    s = max(s, b * (1 + 1e-4) + 1e-12)
    if s < a:
        return 4.0 * (s - a) * (a - b) / math.pow(s - b, 3.0)
    return 0.0


@njit(cache=True, nogil=True)
def conn_coef(s: float, r_a: float, r_s: float) -> float:
    """Coefficient of the connectivity barrier V^m = (min{0, (r_a^2 - s)/(r_s^2 - s)})^2."""
    a, b = r_a * r_a, r_s * r_s
    s = min(s, b * (1 - 1e-4))
    if s > a:
        return 4.0 * (a - s) * (a - b) / math.pow(b - s, 3.0)
    return 0.0


@njit(cache=True, nogil=True)
def near_obstacles(x: np.ndarray, far: np.ndarray, obs: np.ndarray, cap: float, cand: np.ndarray) -> int:
    """The obstacles whose bounding boxes come within cap of the box of the robots not marked far:
    their indices in cand[:count]; returns count."""
    lox, loy, hix, hiy = INF, INF, -INF, -INF
    for i in range(x.shape[0]):
        if not far[i]:
            lox, loy = min(lox, x[i, 0]), min(loy, x[i, 1])
            hix, hiy = max(hix, x[i, 0]), max(hiy, x[i, 1])
    if lox > hix:
        return 0
    return obstacles_near(obs, lox, loy, hix, hiy, cap, cand)


@njit(cache=True, nogil=True)
def obstacle_terms(
    x: np.ndarray, far: np.ndarray, obs: np.ndarray, poly: np.ndarray, pr: Params, cand: np.ndarray, clear: np.ndarray, og: np.ndarray
) -> None:
    """Per robot not marked far: its clearance (clear, exact below pr.reach; inf where no obstacle
    is that near, and for robots marked far) and the obstacle barriers' gradient sum_k k_o coef(c^2) c
    grad c over the obstacles in their band (og, in obstacle order)."""
    n = x.shape[0]
    for i in range(n):
        clear[i] = INF
        og[i, 0] = 0.0
        og[i, 1] = 0.0
    count = near_obstacles(x, far, obs, pr.reach, cand)
    r2 = pr.reach * pr.reach
    for i in range(n):
        if far[i]:
            continue
        px, py = x[i, 0], x[i, 1]
        for q in range(count):
            k = cand[q]
            if gap2(px, py, k, obs) >= r2:
                continue
            d, gx, gy = pair(px, py, k, obs, poly)
            if d < clear[i]:
                clear[i] = d
            if pr.k_o > 0 and d > 0 and d < pr.c_c:
                c = pr.k_o * band_coef(d * d, pr.c_s, pr.c_c) * d
                og[i, 0] += c * gx
                og[i, 1] += c * gy


class Pairs(NamedTuple):
    """One scan over a team's pairs (`pair_scan`): squared distances sq (N, N) (inf diagonal), each
    robot's neighbours inside the collision band in ascending order (near[i, :n_near[i]]), and the
    pairs closer than the guard's limit (i < j) with their distances, in row order."""

    sq: np.ndarray
    near: np.ndarray  # (N, N) int
    n_near: np.ndarray  # (N,) int
    gi: np.ndarray  # (N (N - 1) / 2,) int
    gj: np.ndarray
    d_old: np.ndarray
    meta: np.ndarray  # [guard pairs, bands: 1 a pair in the collision band, 2 in the connectivity band]


@njit(cache=True, nogil=True)
def new_pairs(n: int) -> Pairs:
    m = max(n * (n - 1) // 2, 1)
    return Pairs(
        np.zeros((n, n)),
        np.zeros((n, n), dtype=np.int64),
        np.zeros(n, dtype=np.int64),
        np.zeros(m, dtype=np.int64),
        np.zeros(m, dtype=np.int64),
        np.zeros(m),
        np.zeros(2, dtype=np.int64),
    )


@njit(cache=True, nogil=True)
def pair_scan(x: np.ndarray, pp: Pairs, reach: float, pr: Params) -> None:
    """Fill pp from positions x: the guard's pairs are those closer than pair_min + 2 reach (a step
    of at most reach per robot can bring no other below pair_min). A team beyond DENSE_PAIRS whose
    bounding box is shorter than r_a across (no pair can be in the connectivity band) visits only
    the pairs near enough to matter (`_near_pairs`); then pp.sq holds only theirs."""
    n = x.shape[0]
    if n * n > DENSE_PAIRS:
        lox, loy, hix, hiy = INF, INF, -INF, -INF
        for i in range(n):
            lox, loy, hix, hiy = min(lox, x[i, 0]), min(loy, x[i, 1]), max(hix, x[i, 0]), max(hiy, x[i, 1])
        dx, dy = hix - lox, hiy - loy
        if dx * dx + dy * dy <= pr.r_a * pr.r_a:
            _near_pairs(x, pp, reach, pr)
            return
    lim = (pr.pair_min + 2 * reach) ** 2
    dc2, ra2 = pr.d_c * pr.d_c, pr.r_a * pr.r_a
    sq, near, count, gi, gj, d_old = pp.sq, pp.near, pp.n_near, pp.gi, pp.gj, pp.d_old
    for i in range(n):
        count[i] = 0
    g, bands = 0, 0
    for i in range(n):
        sq[i, i] = INF
        xi, yi = x[i, 0], x[i, 1]
        for j in range(i + 1, n):
            dx, dy = xi - x[j, 0], yi - x[j, 1]
            s = dx * dx + dy * dy
            sq[i, j] = s
            sq[j, i] = s
            if s < lim:
                gi[g], gj[g], d_old[g] = i, j, math.sqrt(s)
                g += 1
            if s < dc2:
                bands |= 1
                near[i, count[i]] = j
                count[i] += 1
                near[j, count[j]] = i
                count[j] += 1
            elif s > ra2:
                bands |= 2
    pp.meta[0], pp.meta[1] = g, bands


@njit(cache=True, nogil=True)
def _near_pairs(x: np.ndarray, pp: Pairs, reach: float, pr: Params) -> None:
    """`pair_scan` for a large team with no pair in the connectivity band: the robots in order of x,
    each paired with those after it less than the larger of the two limits further in x; the
    neighbour lists sorted (ascending, as the full scan makes them), pp.sq set for those pairs."""
    n = x.shape[0]
    lim = (pr.pair_min + 2 * reach) ** 2
    dc2 = pr.d_c * pr.d_c
    r = math.sqrt(max(lim, dc2))
    sq, near, count, gi, gj, d_old = pp.sq, pp.near, pp.n_near, pp.gi, pp.gj, pp.d_old
    order = np.argsort(x[:, 0], kind="mergesort")
    for i in range(n):
        count[i] = 0
        sq[i, i] = INF
    g, bands = 0, 0
    for a in range(n):
        i = order[a]
        xi = x[i, 0]
        for c in range(a + 1, n):
            j = order[c]
            if x[j, 0] - xi >= r:
                break
            lo, hi = (i, j) if i < j else (j, i)
            dx, dy = x[lo, 0] - x[hi, 0], x[lo, 1] - x[hi, 1]  # as the full scan: row minus column
            s = dx * dx + dy * dy
            sq[lo, hi] = s
            sq[hi, lo] = s
            if s < lim:
                gi[g], gj[g], d_old[g] = lo, hi, math.sqrt(s)
                g += 1
            if s < dc2:
                bands |= 1
                near[i, count[i]] = j
                count[i] += 1
                near[j, count[j]] = i
                count[j] += 1
    for i in range(n):  # ascending neighbours (the sum over them runs in that order)
        m = count[i]
        for q in range(1, m):
            v = near[i, q]
            t = q - 1
            while t >= 0 and near[i, t] > v:
                near[i, t + 1] = near[i, t]
                t -= 1
            near[i, t + 1] = v
    pp.meta[0], pp.meta[1] = g, bands


@njit(cache=True, nogil=True)
def laplacian(n: int, pr: Params) -> np.ndarray:
    """The formation graph's Laplacian (N, N): leader edges weighted k_f, follower-follower edges
    k_n/(N-1) (none for N = 2); its diagonal summed as numpy sums a row."""
    w = np.zeros((n, n))
    for j in range(1, n):
        w[0, j] = w[j, 0] = pr.k_f
    if n > 2:
        for i in range(1, n):
            for j in range(1, n):
                if i != j:
                    w[i, j] = pr.k_n / (n - 1)
    lap = np.empty((n, n))
    for i in range(n):
        for j in range(n):
            lap[i, j] = -w[i, j]
        lap[i, i] = pairwise_sum(w[i], 0, n) - w[i, i]
    return lap


@njit(cache=True, nogil=True)
def formation_terms(lap: np.ndarray, z: np.ndarray, form: np.ndarray) -> None:
    """form (N, 2) = lap z, each row's sum an fma chain over j in order (as numpy's matrix product
    accumulates), four rows at a time so that the chains overlap."""
    n = z.shape[0]
    i = 0
    while i + 3 < n:
        a0, b0, a1, b1, a2, b2, a3, b3 = 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
        for j in range(n):
            zx, zy = z[j, 0], z[j, 1]
            a0, b0 = fma(lap[i, j], zx, a0), fma(lap[i, j], zy, b0)
            a1, b1 = fma(lap[i + 1, j], zx, a1), fma(lap[i + 1, j], zy, b1)
            a2, b2 = fma(lap[i + 2, j], zx, a2), fma(lap[i + 2, j], zy, b2)
            a3, b3 = fma(lap[i + 3, j], zx, a3), fma(lap[i + 3, j], zy, b3)
        form[i, 0], form[i, 1], form[i + 1, 0], form[i + 1, 1] = a0, b0, a1, b1
        form[i + 2, 0], form[i + 2, 1], form[i + 3, 0], form[i + 3, 1] = a2, b2, a3, b3
        i += 4
    while i < n:
        a0, b0 = 0.0, 0.0
        for j in range(n):
            a0, b0 = fma(lap[i, j], z[j, 0], a0), fma(lap[i, j], z[j, 1], b0)
        form[i, 0], form[i, 1] = a0, b0
        i += 1


@njit(cache=True, nogil=True, inline="always")
def gradient_row(
    i: int,
    x: np.ndarray,
    sq: np.ndarray,
    near_j: np.ndarray,
    n_near: np.ndarray,
    bands: int,
    og: np.ndarray,
    form: np.ndarray,
    pr: Params,
    row: np.ndarray,
) -> tuple[float, float]:
    """grad_i V (formation.control's docstring) for robot i, from its formation term form[i] (the
    Laplacian's row times Y - Y_0: the formation terms are linear in Y), the pair scan's distances,
    collision-band neighbours and bands (`Pairs`) and the obstacle terms og; row (N,) is scratch.
    Then the pair barriers sum_j coef_ij (x_i - x_j): for N^2 <= DENSE_PAIRS as x_i sum_j coef_ij -
    sum_j coef_ij x_j relative to agent 0 (an fma chain and a pairwise sum over every j), else the
    collision band's pairs and then the connectivity band's in order of j; then the obstacle terms.
    So the law equals its numpy form bit for bit."""
    n = x.shape[0]
    near, far = (bands & 1) != 0 and pr.k_c > 0, (bands & 2) != 0 and pr.k_m > 0
    gx, gy = form[i, 0], form[i, 1]
    if (near or far) and n * n <= DENSE_PAIRS:
        mx, my = 0.0, 0.0
        for j in range(n):
            c = 0.0
            if j != i:
                s = sq[i, j]
                if near:
                    c += pr.k_c * band_coef(s, pr.pair_min, pr.d_c)
                if far:
                    c += pr.k_m * conn_coef(s, pr.r_a, pr.r_s)
            row[j] = c
            mx = fma(c, x[j, 0] - x[0, 0], mx)
            my = fma(c, x[j, 1] - x[0, 1], my)
        rs = pairwise_sum(row, 0, n)
        gx += (x[i, 0] - x[0, 0]) * rs - mx
        gy += (x[i, 1] - x[0, 1]) * rs - my
    elif near or far:
        tx, ty = 0.0, 0.0
        if near:
            for q in range(n_near[i]):
                j = near_j[i, q]
                c = pr.k_c * band_coef(sq[i, j], pr.pair_min, pr.d_c)
                tx += c * (x[i, 0] - x[j, 0])
                ty += c * (x[i, 1] - x[j, 1])
        if far:
            ra2 = pr.r_a * pr.r_a
            for j in range(n):
                if j != i and sq[i, j] > ra2:
                    c = pr.k_m * conn_coef(sq[i, j], pr.r_a, pr.r_s)
                    tx += c * (x[i, 0] - x[j, 0])
                    ty += c * (x[i, 1] - x[j, 1])
        gx += tx
        gy += ty
    return gx + og[i, 0], gy + og[i, 1]


@njit(cache=True, nogil=True)
def slot_errors(x: np.ndarray, tau: np.ndarray, z: np.ndarray) -> None:
    """z_j = Y_j - Y_0 (Y = X - tau): each robot's formational position relative to the leader's."""
    for j in range(x.shape[0]):
        z[j, 0] = (x[j, 0] - tau[j, 0]) - (x[0, 0] - tau[0, 0])
        z[j, 1] = (x[j, 1] - tau[j, 1]) - (x[0, 1] - tau[0, 1])


@njit(cache=True, nogil=True)
def barrier_velocities(
    x: np.ndarray, tau: np.ndarray, pp: Pairs, og: np.ndarray, lap: np.ndarray, pr: Params, u: np.ndarray, z: np.ndarray, row: np.ndarray
) -> None:
    """Every follower's law u_i = -k grad_i V, saturated at v_max per robot (u; row 0, the leader,
    zero), from the pair scan pp, the obstacle terms og and the Laplacian lap; z (N, 2) and row (N,)
    are scratch (z then holds the formation terms)."""
    n = x.shape[0]
    slot_errors(x, tau, z)
    form = np.empty((n, 2))
    formation_terms(lap, z, form)
    sq, near_j, n_near, bands = pp.sq, pp.near, pp.n_near, pp.meta[1]
    k, v_max = pr.k, pr.v_max
    u[0, 0] = 0.0
    u[0, 1] = 0.0
    for i in range(1, n):
        if bands:
            gx, gy = gradient_row(i, x, sq, near_j, n_near, bands, og, form, pr, row)
        else:  # no pair in a band: the formation and obstacle terms alone (gradient_row's sum)
            gx, gy = form[i, 0] + og[i, 0], form[i, 1] + og[i, 1]
        ux, uy = -k * gx, -k * gy
        sp = math.sqrt(ux * ux + uy * uy)
        if sp > v_max:
            f = v_max / sp
            ux, uy = ux * f, uy * f
        u[i, 0], u[i, 1] = ux, uy


class Guard(NamedTuple):
    """What a step from x can bring to a limit (formation.control._StepGuard): the pair scan's pairs
    closer than pair_min + 2 reach, the robots with a clearance below c_s + reach, and, unless every
    robot is reach inside the bounds, each robot's in-bounds flag."""

    pp: Pairs
    rows: np.ndarray
    c_old: np.ndarray
    inb_old: np.ndarray
    counts: np.ndarray  # [rows, inside (0/1)]


@njit(cache=True, nogil=True)
def new_guard(n: int) -> Guard:
    return Guard(new_pairs(n), np.zeros(n, dtype=np.int64), np.zeros(n), np.zeros(n, dtype=np.bool_), np.zeros(2, dtype=np.int64))


@njit(cache=True, nogil=True)
def set_guard(g: Guard, x: np.ndarray, clear: np.ndarray, box: np.ndarray, pr: Params, reach: float) -> bool:
    """Fill the guard for steps of at most `reach` per robot from x (its pairs: the scan g.pp, made
    with the same reach; clear: the clearances of x, exact below c_s + reach); returns whether it
    is idle (no such step can reach a limit)."""
    n = x.shape[0]
    c_lim = pr.c_s + reach
    rows, c_old, inb_old = g.rows, g.c_old, g.inb_old
    r = 0
    for i in range(n):
        if clear[i] < c_lim:
            rows[r], c_old[r] = i, clear[i]
            r += 1
    inside = True
    for i in range(n):
        if not (x[i, 0] >= box[0] + reach and x[i, 1] >= box[1] + reach and x[i, 0] <= box[2] - reach and x[i, 1] <= box[3] - reach):
            inside = False
            break
    if not inside:
        for i in range(n):
            inb_old[i] = in_box(x[i, 0], x[i, 1], box)
    g.counts[0], g.counts[1] = r, 1 if inside else 0
    return g.pp.meta[0] == 0 and r == 0 and inside


@njit(cache=True, nogil=True)
def mark_unsafe(
    g: Guard, trial: np.ndarray, obs: np.ndarray, poly: np.ndarray, box: np.ndarray, pr: Params, bad: np.ndarray, mg: np.ndarray
) -> None:
    """bad[i] = robot i's move to trial breaks safety and makes it worse (control.unsafe_agents): a
    pair closer than the pair safety distance and closer than before, a clearance below c_s and
    lower than before, or a footprint leaving the bounds."""
    n = trial.shape[0]
    for i in range(n):
        bad[i] = False
    pp = g.pp
    gi, gj, d_old = pp.gi, pp.gj, pp.d_old
    pm = pr.pair_min
    for p in range(pp.meta[0]):
        i, j = gi[p], gj[p]
        dx, dy = trial[i, 0] - trial[j, 0], trial[i, 1] - trial[j, 1]
        dn = math.sqrt(dx * dx + dy * dy)
        note(mg, dn, pm)
        if dn < pm:
            note(mg, dn, d_old[p] - 1e-12)
            if dn < d_old[p] - 1e-12:
                bad[i] = True
                bad[j] = True
    cs = pr.c_s
    rows, c_old, inb_old = g.rows, g.c_old, g.inb_old
    for r in range(g.counts[0]):
        i = rows[r]
        cn = clearance(trial[i, 0], trial[i, 1], obs, poly, cs)
        note(mg, cn, cs)
        if cn < cs:
            note(mg, cn, c_old[r] - 1e-12)
            if cn < c_old[r] - 1e-12:
                bad[i] = True
    if g.counts[1] == 0:
        for i in range(n):
            if inb_old[i] and not in_box(trial[i, 0], trial[i, 1], box):
                bad[i] = True


@njit(cache=True, nogil=True)
def pairs_ok(g: Guard, x: np.ndarray, new: np.ndarray, pr: Params, mg: np.ndarray) -> bool:
    """Is every pair of new (a step of at most max_move per robot from x, the guard set for that)
    at least the pair safety distance apart and closer than r_s? Only the guard's pairs can end
    below it; r_s can be reached only by a team whose robots are no longer within r_s/2 - max_move
    of its leader."""
    n = x.shape[0]
    if n < 2:
        return True
    ok = True
    lim = pr.pair_min - 1e-12
    pp = g.pp
    gi, gj = pp.gi, pp.gj
    for p in range(pp.meta[0]):
        i, j = gi[p], gj[p]
        dx, dy = new[i, 0] - new[j, 0], new[i, 1] - new[j, 1]
        dn = math.sqrt(dx * dx + dy * dy)
        note(mg, dn, lim)
        if dn < lim:
            ok = False
    rad2 = 0.0
    for i in range(n):
        dx, dy = x[i, 0] - x[0, 0], x[i, 1] - x[0, 1]
        rad2 = max(rad2, dx * dx + dy * dy)
    if 2 * (math.sqrt(rad2) + pr.max_move) >= pr.r_s:
        far2 = 0.0
        for i in range(n):
            for j in range(i + 1, n):
                dx, dy = new[i, 0] - new[j, 0], new[i, 1] - new[j, 1]
                far2 = max(far2, dx * dx + dy * dy)
        note(mg, far2, pr.r_s * pr.r_s)
        if not far2 < pr.r_s * pr.r_s:
            ok = False
    return ok


@njit(cache=True, nogil=True)
def backoff(
    x: np.ndarray,
    u: np.ndarray,
    moving: np.ndarray,
    h_full: float,
    g: Guard,
    obs: np.ndarray,
    poly: np.ndarray,
    box: np.ndarray,
    pr: Params,
    h: np.ndarray,
    new: np.ndarray,
    bad: np.ndarray,
    mg: np.ndarray,
) -> int:
    """The joint back-off (METHOD.md): every moving robot steps x + h u with h = h_full; while some
    robot's trial step is unsafe (the guard), those robots halve their step, up to max_backoff
    times, then hold still. A team still unsafe after N + max_backoff + 1 rounds holds still. Writes
    the steps' lengths (h) and the new positions; returns the halvings."""
    n = x.shape[0]
    halvings = 0
    cnt = np.zeros(n, dtype=np.int64)
    for i in range(n):
        h[i] = h_full if moving[i] else 0.0
    for _ in range(pr.max_backoff + n + 1):
        for i in range(n):
            new[i, 0] = x[i, 0] + h[i] * u[i, 0]
            new[i, 1] = x[i, 1] + h[i] * u[i, 1]
        mark_unsafe(g, new, obs, poly, box, pr, bad, mg)
        any_bad = False
        for i in range(n):
            if bad[i] and h[i] > 0:
                any_bad = True
                cnt[i] += 1
                halvings += 1
                h[i] = 0.0 if cnt[i] > pr.max_backoff else h[i] / 2
        if not any_bad:
            return halvings
    for i in range(n):
        new[i, 0] = x[i, 0] + h[i] * u[i, 0]
        new[i, 1] = x[i, 1] + h[i] * u[i, 1]
    mark_unsafe(g, new, obs, poly, box, pr, bad, mg)
    unresolved = False
    for i in range(n):
        if bad[i] and h[i] > 0:
            unresolved = True
    if unresolved:
        for i in range(n):
            h[i] = 0.0
            new[i, 0] = x[i, 0]
            new[i, 1] = x[i, 1]
    return halvings


OCT_C = np.array([math.cos(k * math.pi / 4) for k in range(8)])  # the speed octagon's normals
OCT_S = np.array([math.sin(k * math.pi / 4) for k in range(8)])
QP_EPS = 1e-9


@njit(cache=True, nogil=True)
def solve_qp(ux: float, uy: float, a: np.ndarray, b: np.ndarray, m: int) -> tuple[float, float, bool]:
    """Exact solution of min ||u - u_nom||^2 s.t. a_c . u <= b_c for the m constraints (a (C, 2),
    b (C,), all finite): the optimum of a strictly convex QP in the plane is u_nom itself, its
    projection onto one constraint line, or a vertex where two meet. Candidates in that order (the
    vertices of constraint pairs i < j row by row), the nearest feasible one (the first of equals);
    returns (u, feasible), u = 0 when none is."""
    best, bx, by = INF, 0.0, 0.0
    for q in range(-1, m + m * (m - 1) // 2):
        if q < 0:
            cx, cy = ux, uy
        elif q < m:
            an = a[q, 0] * a[q, 0] + a[q, 1] * a[q, 1]
            if not an > 0:
                continue
            viol = (a[q, 0] * ux + a[q, 1] * uy) - b[q]
            f = viol / an
            cx, cy = ux - f * a[q, 0], uy - f * a[q, 1]
        else:
            # the pair (i, j), i < j, of number q - m in row-major order
            r = q - m
            i = 0
            while r >= m - 1 - i:
                r -= m - 1 - i
                i += 1
            j = i + 1 + r
            det = a[i, 0] * a[j, 1] - a[i, 1] * a[j, 0]
            if not abs(det) > 1e-12:
                continue
            cx = (b[i] * a[j, 1] - b[j] * a[i, 1]) / det
            cy = (a[i, 0] * b[j] - a[j, 0] * b[i]) / det
        feasible = True
        for c in range(m):
            if not (a[c, 0] * cx + a[c, 1] * cy) <= b[c] + QP_EPS * (1.0 + abs(b[c])):
                feasible = False
                break
        if feasible:
            dx, dy = cx - ux, cy - uy
            d = dx * dx + dy * dy
            if d < best:
                best, bx, by = d, cx, cy
    if best < INF:
        return bx, by, True
    return 0.0, 0.0, False


@njit(cache=True, nogil=True)
def cbf_velocities(
    x: np.ndarray, tau: np.ndarray, obs: np.ndarray, poly: np.ndarray, pr: Params, u: np.ndarray, a: np.ndarray, b: np.ndarray
) -> None:
    """The controller's second mode: the nominal tracking law u_nom_i = k k_f (leader + tau_i - x_i),
    saturated at v_max, through a decentralised CBF-QP safety filter (Wang, Ames & Egerstedt,
    "Safety barrier certificates for collision-free multirobot systems", T-RO 2017): per follower
    i, min ||u - u_nom||^2 s.t. (half the responsibility for a pair, full for an obstacle)
      -2 X_ij . u <= (gamma/2) h_ij^3, h_ij = ||X_ij||^2 - pair_min^2   (every neighbour j)
      -2 c_ik g_ik . u <= gamma h_ik^3, h_ik = c_ik^2 - c_s^2          (every obstacle within 10 c_c)
      n_m . u <= v_max cos(pi/8)                                        (the speed octagon)
    with c the box clearance and g its gradient. Decision (METHOD gap): the speed bound is the
    inscribed regular octagon, so every constraint is linear and u = 0 is always feasible in a safe
    state. Deadlock breaking: where the filter cuts the speed below a tenth of the nominal one, the
    nominal velocity turned by 0.3 rad (always the same way, so symmetric swaps resolve) is solved
    again. a (N + K + 8, 2), b (N + K + 8,) are scratch."""
    n = x.shape[0]
    gamma = pr.cbf_gamma
    d2 = pr.pair_min * pr.pair_min
    cs2 = pr.c_s * pr.c_s
    oct_b = pr.v_max * math.cos(math.pi / 8)
    cr, sr = math.cos(0.3), math.sin(0.3)
    u[0, 0] = 0.0
    u[0, 1] = 0.0
    for i in range(1, n):
        gk = pr.k * pr.k_f
        nx, ny = gk * ((x[0, 0] + tau[i, 0]) - x[i, 0]), gk * ((x[0, 1] + tau[i, 1]) - x[i, 1])
        sp = math.sqrt(nx * nx + ny * ny)
        if sp > pr.v_max:
            f = pr.v_max / (sp if sp > 0 else 1.0)
            nx, ny = nx * f, ny * f
        m = 0
        for j in range(n):
            if j == i:
                continue
            dx, dy = x[i, 0] - x[j, 0], x[i, 1] - x[j, 1]
            h = (dx * dx + dy * dy) - d2
            a[m, 0], a[m, 1] = -2.0 * dx, -2.0 * dy
            b[m] = 0.5 * gamma * math.pow(max(h, 0.0), 3.0)
            m += 1
        for k in range(obs.shape[1]):
            dist, gx, gy = pair(x[i, 0], x[i, 1], k, obs, poly)
            if dist < 10 * pr.c_c:
                a[m, 0], a[m, 1] = -2.0 * dist * gx, -2.0 * dist * gy
                b[m] = gamma * math.pow(max(dist * dist - cs2, 0.0), 3.0)
                m += 1
        for k in range(8):
            a[m, 0], a[m, 1], b[m] = OCT_C[k], OCT_S[k], oct_b
            m += 1
        ux, uy, _ = solve_qp(nx, ny, a, b, m)
        sn = math.sqrt(nx * nx + ny * ny)
        if math.sqrt(ux * ux + uy * uy) < 0.1 * sn and sn > 1e-6:
            rx, ry = fma(ny, -sr, nx * cr), fma(ny, cr, nx * sr)
            ux, uy, _ = solve_qp(rx, ry, a, b, m)
        u[i, 0], u[i, 1] = ux, uy


@njit(cache=True, nogil=True)
def law(x: np.ndarray, tau: np.ndarray, obs: np.ndarray, poly: np.ndarray, pr: Params, u: np.ndarray) -> None:
    """Every follower's velocity by the model's law (the barrier gradient law, or the CBF-QP filter
    in the CBF mode) into u (N, 2); row 0 zero."""
    n, k = x.shape[0], obs.shape[1]
    if pr.cbf:
        cbf_velocities(x, tau, obs, poly, pr, u, np.empty((n + k + 8, 2)), np.empty(n + k + 8))
        return
    clear, og = np.empty(n), np.empty((n, 2))
    obstacle_terms(x, np.zeros(n, dtype=np.bool_), obs, poly, pr, np.empty(max(k, 1), dtype=np.int64), clear, og)
    pp = new_pairs(n)
    pair_scan(x, pp, pr.max_move, pr)
    barrier_velocities(x, tau, pp, og, laplacian(n, pr), pr, u, np.empty((n, 2)), np.empty(n))


@njit(cache=True, nogil=True)
def gradient(x: np.ndarray, tau: np.ndarray, obs: np.ndarray, poly: np.ndarray, pr: Params, g: np.ndarray) -> None:
    """grad_i V of the barrier law for every robot, the leader's row too (g (N, 2))."""
    n, k = x.shape[0], obs.shape[1]
    clear, og, z, form = np.empty(n), np.empty((n, 2)), np.empty((n, 2)), np.empty((n, 2))
    obstacle_terms(x, np.zeros(n, dtype=np.bool_), obs, poly, pr, np.empty(max(k, 1), dtype=np.int64), clear, og)
    pp = new_pairs(n)
    pair_scan(x, pp, pr.max_move, pr)
    slot_errors(x, tau, z)
    formation_terms(laplacian(n, pr), z, form)
    row = np.empty(n)
    for i in range(n):
        g[i, 0], g[i, 1] = gradient_row(i, x, pp.sq, pp.near, pp.n_near, pp.meta[1], og, form, pr, row)


@njit(cache=True, nogil=True)
def safe_velocities(
    x: np.ndarray,
    u: np.ndarray,
    moving: np.ndarray,
    dt: float,
    obs: np.ndarray,
    poly: np.ndarray,
    box: np.ndarray,
    pr: Params,
    out: np.ndarray,
) -> int:
    """The joint back-off (`backoff`) over a step of dt of the robots `moving` at velocities u (N, 2),
    the others held: out (N, 2) = u h / dt, each robot's velocity scaled by the part of the step it
    may take (0 for the others). Returns the halvings."""
    n = x.shape[0]
    reach = pr.max_move
    for i in range(n):
        if moving[i]:
            reach = max(reach, math.sqrt(u[i, 0] * u[i, 0] + u[i, 1] * u[i, 1]) * dt * (1 + 1e-9) + 1e-12)
    clear = np.empty(n)
    for i in range(n):
        clear[i] = clearance(x[i, 0], x[i, 1], obs, poly, pr.c_s + reach + 1e-9)
    g = new_guard(n)
    pair_scan(x, g.pp, reach, pr)
    h, new, bad, mg = np.empty(n), np.empty((n, 2)), np.empty(n, dtype=np.bool_), np.full(1, INF)
    halvings = 0
    if set_guard(g, x, clear, box, pr, reach):
        for i in range(n):
            h[i] = dt if moving[i] else 0.0
    else:
        halvings = backoff(x, u, moving, dt, g, obs, poly, box, pr, h, new, bad, mg)
    for i in range(n):
        f = h[i] / dt
        out[i, 0], out[i, 1] = u[i, 0] * f, u[i, 1] * f
    return halvings


@njit(cache=True, nogil=True)
def follower_command(
    agent: int, x: np.ndarray, tau: np.ndarray, dt: float, obs: np.ndarray, poly: np.ndarray, box: np.ndarray, pr: Params
) -> tuple[float, float]:
    """A follower's command: the team's law (every follower's row) and the joint back-off of every
    follower over a step of dt with the leader held, as the planner predicts the team; its own row."""
    n = x.shape[0]
    u, out = np.empty((n, 2)), np.empty((n, 2))
    law(x, tau, obs, poly, pr, u)
    moving = np.ones(n, dtype=np.bool_)
    moving[0] = False
    safe_velocities(x, u, moving, dt, obs, poly, box, pr, out)
    return out[agent, 0], out[agent, 1]
