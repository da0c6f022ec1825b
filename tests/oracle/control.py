"""The numpy barrier-function law and discrete step of commit 0469354, frozen as the compiled
kernels' oracle (tests only); step_checked also counts each team's back-off halvings."""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property, lru_cache

import numpy as np
from numpy.typing import NDArray

from formation.params import Clearances, ControlParams, Safety
from tests.oracle.geometry import World, sq_norm

Array = NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class Model:
    """Everything the controller and the planner's prediction need: world, safety, gains."""

    world: World
    safety: Safety = field(default_factory=Safety)
    control: ControlParams = field(default_factory=ControlParams)

    def __post_init__(self) -> None:
        pm = self.safety.pair_min(self.world.robot)
        if not self.safety.d_c > pm:
            raise ValueError(
                f"safety needs d_c > the pair safety distance {pm:.3f} m (the larger of d_s = {self.safety.d_s:g} m and the"
                f" {self.world.robot.size[0]:g} x {self.world.robot.size[1]:g} m robot footprint's diagonal"
                f" {self.world.robot.diagonal:.3f} m), got d_c = {self.safety.d_c:g} m: the collision barrier acts between"
                " the two, so it would never act; raise safety.d_c (formations' spacing follows it by default)"
            )

    @cached_property
    def pair_min(self) -> float:
        return self.safety.pair_min(self.world.robot)

    @cached_property
    def clear(self) -> Clearances:
        return Clearances.of(self.safety, self.control)

    @cached_property
    def max_move(self) -> float:
        """The farthest any robot moves in one control step: step_max, with a margin for the
        rounding of the speed saturation (both laws keep every speed within v_max)."""
        return self.control.step_max * (1 + 1e-9) + 1e-12

    @cached_property
    def obstacle_reach(self) -> float:
        """Clearance beyond which an obstacle plays no part in a control step: c_c + one step (it
        neither pushes a robot, the barrier being zero beyond c_c, nor blocks its trial step)."""
        return self.clear.c_c + self.control.step_max


def pair_sq(x: Array, diagonal: float | None = None) -> Array:
    """Squared distances ||x_i - x_j||^2 (..., N, N) for positions x (..., N, 2), with the diagonal
    set to `diagonal` when given (inf leaves self-pairs out of a minimum).

    Per coordinate rather than a sum over a length-2 axis: numpy reduces short trailing axes slowly,
    and this is the controller's hottest array at large N (the result is bit-identical)."""
    dx = x[..., :, None, 0] - x[..., None, :, 0]
    dy = x[..., :, None, 1] - x[..., None, :, 1]
    s = dx * dx + dy * dy
    if diagonal is not None:
        idx = np.arange(x.shape[-2])
        s[..., idx, idx] = diagonal
    return s


def _add_rows(rows: NDArray[np.intp], v: Array, size: int) -> Array:
    """sum of the vectors v (Q, 2) per row index, for rows 0..size-1 -> (size, 2)."""
    return np.stack([np.bincount(rows, v[:, 0], size), np.bincount(rows, v[:, 1], size)], axis=-1)


_DENSE_PAIRS = 1024  # pair arrays up to this size take the dense form (numpy call overhead dominates there)


def _pair_terms(s: Array, x: Array, model: Model) -> Array | None:
    """sum_j coef_ij (x_i - x_j) of the collision and connectivity barriers (..., N, 2), or None when
    no pair is inside either band. s: squared pair distances (..., N, N) with the diagonal between
    both bands. Large arrays visit only the pairs inside a band (the barriers are zero elsewhere,
    and at large N most pairs are in neither); small ones take one dense matrix product."""
    c, sf = model.control, model.safety
    n = x.shape[-2]
    r_a = c.r_a_frac * sf.r_s
    near_band = c.k_c > 0 and float(s.min()) < sf.d_c * sf.d_c
    far_band = c.k_m > 0 and float(s.max()) > r_a * r_a
    if not (near_band or far_band):
        return None
    if s.size <= _DENSE_PAIRS:
        coef = np.zeros_like(s)
        if near_band:
            coef += c.k_c * _band_coef(s, model.pair_min, sf.d_c)
        if far_band:
            coef += c.k_m * _conn_coef(s, r_a, sf.r_s)
        # x_i sum_j coef_ij - (coef x)_i, relative to agent 0 so the cancellation error does not grow
        # with the distance from the origin
        xr = x - x[..., :1, :]
        out: Array = xr * coef.sum(axis=-1)[..., None] - coef @ xr
        return out
    flat = s.reshape(-1, n, n)
    found = []
    if near_band:
        idx = np.nonzero(flat < sf.d_c * sf.d_c)
        found.append((idx, c.k_c * _band_coef(flat[idx], model.pair_min, sf.d_c)))
    if far_band:
        idx = np.nonzero(flat > r_a * r_a)
        found.append((idx, c.k_m * _conn_coef(flat[idx], r_a, sf.r_s)))
    if len(found) == 1:
        (b, i, j), coef_v = found[0]
    else:
        b, i, j = (np.concatenate([f[0][q] for f in found]) for q in range(3))
        coef_v = np.concatenate([f[1] for f in found])
    xf = x.reshape(-1, n, 2)
    return _add_rows(b * n + i, coef_v[:, None] * (xf[b, i] - xf[b, j]), xf.shape[0] * n).reshape(x.shape)


def _band_coef(s: Array, lo: float, hi: float) -> Array:
    """d/ds-derived coefficient of the recentred collision barrier V = (min{0, (s - hi^2)/(s - lo^2)})^2.

    grad V = coef * grad(s) / 2 with coef = 4 (s - a)(a - b)/(s - b)^3, a = hi^2, b = lo^2; zero outside
    lo < sqrt(s) < hi (C^1 at hi). Below lo the barrier is undefined; we clamp to just above lo.
    """
    a, b = hi * hi, lo * lo
    s = np.maximum(s, b * (1 + 1e-4) + 1e-12)
    active = s < a
    return np.where(active, 4.0 * (s - a) * (a - b) / (s - b) ** 3, 0.0)


def _conn_coef(s: Array, r_a: float, r_s: float) -> Array:
    """Coefficient of the connectivity barrier V^m = (min{0, (r_a^2 - s)/(r_s^2 - s)})^2:
    grad V^m = coef * grad(s) / 2, coef = 4 (A - s)(A - B)/(B - s)^3, A = r_a^2, B = r_s^2."""
    a, b = r_a * r_a, r_s * r_s
    s = np.minimum(s, b * (1 - 1e-4))
    return np.where(s > a, 4.0 * (a - s) * (a - b) / (b - s) ** 3, 0.0)


def _band_value(s: Array, lo: float, hi: float) -> Array:
    a, b = hi * hi, lo * lo
    s = np.maximum(s, b * (1 + 1e-4) + 1e-12)
    return np.where(s < a, ((s - a) / (s - b)) ** 2, 0.0)


def potential(x: Array, tau: Array, model: Model) -> float:
    """V of `potential_gradient` (for gradient checks and diagnostics), x and tau (N, 2)."""
    c, sf = model.control, model.safety
    n = x.shape[0]
    y = x - tau
    v = 0.0
    if n > 1:
        v += 0.5 * c.k_f * float(np.sum((y[1:] - y[0]) ** 2))
        iu = np.triu_indices(n, 1)
        if n > 2 and c.k_n > 0:
            yf = y[1:]
            dyf = yf[:, None] - yf[None]
            v += 0.5 * c.k_n / (n - 1) * float(np.sum(dyf**2)) / 2
        s = pair_sq(x)[iu]
        v += c.k_c * float(np.sum(_band_value(s, model.pair_min, sf.d_c)))
        a, b = (c.r_a_frac * sf.r_s) ** 2, sf.r_s**2
        sm = np.minimum(s, b * (1 - 1e-4))
        v += c.k_m * float(np.sum(np.where(sm > a, ((a - sm) / (b - sm)) ** 2, 0.0)))
    if model.world.n_obstacles and c.k_o > 0:
        cl = model.clear
        dist, _ = model.world.clearances(x)
        v += c.k_o * float(np.sum(np.where(dist > 0, _band_value(dist * dist, cl.c_s, cl.c_c), 0.0)))
    return v


@lru_cache(maxsize=64)
def _laplacian(n: int, k_f: float, k_n: float) -> Array:
    """The Laplacian (n, n) of the formation graph of `potential_gradient`: leader edges weighted k_f,
    follower-follower edges k_n/(n-1) (none for n = 2, where the one follower has no peer)."""
    w = np.zeros((n, n))
    w[0, 1:] = w[1:, 0] = k_f
    if n > 2:
        w[1:, 1:] = k_n / (n - 1)
        np.fill_diagonal(w, 0.0)
    lap = np.diag(w.sum(axis=1)) - w
    lap.setflags(write=False)
    return lap


Obs = tuple[NDArray[np.intp], Array, Array]  # sparse (robot row, clearance, gradient), see _obstacles


def potential_gradient(x: Array, tau: Array, model: Model, obs: Obs | None = None, sq: Array | None = None) -> Array:
    """grad_i V for every agent i; x and tau (..., N, 2) (row 0 = leader; leading axes batch
    independent teams). Returns (..., N, 2). `sq`: `pair_sq(x)` (any diagonal) when the caller has it.

    V = k_f/2 sum_i ||Y_i0||^2 + k_n/(2(N-1)) sum_{i<j, i,j>=1} ||Y_ij||^2
        + k_c sum V^c(X_ij) + k_m sum V^m(X_ij) + k_o sum_i sum_obs V^o(clearance)
    Decision (METHOD gap): the formation edges are the complete graph, with leader edges weighted
    k_f and follower-follower edges k_n/(N-1), so the rigid-translation mode decays at rate k k_f
    for any N (with equal weights it slows down like 1/N).
    """
    c = model.control
    sf = model.safety
    n = x.shape[-2]
    if n > 1:
        # the formation terms are linear in Y: grad = L (Y - Y_0), L the weighted graph Laplacian
        # (its rows sum to zero; relative to the leader so rounding does not grow with |Y|)
        y = x - tau
        grad = _laplacian(n, c.k_f, c.k_n) @ (y - y[..., :1, :])
        s = pair_sq(x) if sq is None else sq.copy()  # ||X_ij||^2
        r_a = c.r_a_frac * sf.r_s
        idx = np.arange(n)
        s[..., idx, idx] = 0.5 * (sf.d_c * sf.d_c + r_a * r_a)  # between both bands: no self-term
        terms = _pair_terms(s, x, model)
        if terms is not None:
            grad += terms
    else:
        grad = np.zeros_like(x)
    if model.world.n_obstacles and c.k_o > 0:
        cl = model.clear
        rows, dist, g = obs if obs is not None else _obstacles(x, model, cl.c_c)
        band = (dist > 0) & (dist < cl.c_c)
        if band.any():
            dd = dist[band]
            # grad of (d^2) is 2 d grad d; the band coefficient carries the factor 2 already.
            v = (c.k_o * _band_coef(dd * dd, cl.c_s, cl.c_c) * dd)[:, None] * g[band]
            grad += _add_rows(rows[band], v, grad.size // 2).reshape(grad.shape)
    return grad


def _obstacles(x: Array, model: Model, cap: float, far: NDArray[np.bool_] | None = None) -> Obs:
    """The (robot, obstacle) pairs within cap for positions x (..., N, 2), sparse: robot row in
    x.reshape(-1, 2), clearance and its gradient. Every clearance below cap is among the pairs,
    except for the robots marked `far` (..., N), which the caller knows to be at least cap away."""
    p = x.reshape(-1, 2)
    if far is None:
        return model.world.near(p, cap, grad=True)
    rows = np.nonzero(~far.reshape(-1))[0]
    mi, d, g = model.world.near(p[rows], cap, grad=True)
    return rows[mi], d, g


def _clearance(x: Array, model: Model, cap: float | None = None) -> Array:
    """Minimum clearance (..., N) for positions (..., N, 2) (inf without obstacles; min(., cap) with cap)."""
    if not model.world.n_obstacles:
        return np.full(x.shape[:-1], np.inf)
    return model.world.clearance(x.reshape(-1, 2), cap=cap).reshape(x.shape[:-1])


def follower_velocities(x: Array, tau: Array, model: Model, obs: Obs | None = None, sq: Array | None = None) -> Array:
    """u_i = -k grad_i V, saturated at v_max per agent; row 0 (the leader) is zero. Shapes (..., N, 2).

    With control.mode == "cbf": the nominal tracking law filtered by the CBF-QP (formation.cbf)."""
    if model.control.mode == "cbf":
        from tests.oracle.cbf import cbf_velocities  # the filter builds on this module

        flat_x, flat_t = x.reshape(-1, *x.shape[-2:]), np.broadcast_to(tau, x.shape).reshape(-1, *x.shape[-2:])
        return np.stack([cbf_velocities(xi, ti, model, model.control.cbf_gamma) for xi, ti in zip(flat_x, flat_t, strict=True)]).reshape(
            x.shape
        )
    u = -model.control.k * potential_gradient(x, tau, model, obs, sq)
    u[..., 0, :] = 0.0
    sp = np.sqrt(np.sum(u * u, axis=-1, keepdims=True))
    v = model.control.v_max
    return np.where(sp > v, u * (v / np.where(sp > v, sp, 1.0)), u)


def follower_velocity(agent: int, x: Array, tau: Array, model: Model) -> Array:
    """The decentralised law for one follower: its own row of `follower_velocities` (the same
    terms, tested equal), computed in O(N) from its own pairs and its own obstacle clearances —
    what a follower process runs on every world state. x, tau (N, 2). Returns (2,)."""
    n = x.shape[0]
    if not 1 <= agent < n:
        raise ValueError(f"follower index must be in 1..{n - 1}, got {agent}")
    if model.control.mode == "cbf":
        return follower_velocities(x, tau, model)[agent]
    c, sf = model.control, model.safety
    y = x - tau
    g = c.k_f * (y[agent] - y[0])
    if n > 2 and c.k_n > 0:
        g = g + c.k_n / (n - 1) * ((n - 1) * y[agent] - y[1:].sum(axis=0))
    d = x[agent] - x  # X_kj, (N, 2)
    s = np.sum(d * d, axis=-1)
    r_a = c.r_a_frac * sf.r_s
    s[agent] = 0.5 * (sf.d_c * sf.d_c + r_a * r_a)  # between both bands: no self-term
    coef = np.zeros(n)
    if c.k_c > 0:
        coef += c.k_c * _band_coef(s, model.pair_min, sf.d_c)
    if c.k_m > 0:
        coef += c.k_m * _conn_coef(s, r_a, sf.r_s)
    g = g + coef @ d
    if model.world.n_obstacles and c.k_o > 0:
        cl = model.clear
        dist, og = model.world.clearances(x[agent : agent + 1], cap=cl.c_c)  # pairs beyond c_c exert nothing
        band = (dist[0] > 0) & (dist[0] < cl.c_c)
        if band.any():
            dd = np.where(band, dist[0], cl.c_c)
            coef_o = np.where(band, c.k_o * _band_coef(dd * dd, cl.c_s, cl.c_c), 0.0)
            g = g + np.sum((coef_o * dd)[:, None] * og[0], axis=0)
    u = -c.k * g
    sp = float(np.hypot(u[0], u[1]))
    return u * (c.v_max / sp) if sp > c.v_max else u


def _pair_dist(x: Array) -> Array:
    """Pair distances (..., N, N), inf on the diagonal."""
    return np.sqrt(pair_sq(x, np.inf))


def min_pair_distance(x: Array) -> float:
    """Smallest distance between two robots at x (N, 2); inf for fewer than two."""
    return float(_pair_dist(x).min()) if x.shape[-2] > 1 else float("inf")


def unsafe_agents(x_new: Array, x_old: Array, model: Model, old: tuple[Array, Array] | None = None) -> NDArray[np.bool_]:
    """Agents whose move x_old -> x_new breaks safety and makes it worse; shapes (..., N, 2) -> (..., N).

    Unsafe: a pair closer than the pair safety distance and closer than before, a clearance below
    c_s and lower than before, or a footprint leaving the bounds. `old` = (pair distances (..., N, N),
    clearances (..., N), exact below c_s) of x_old when the caller has them.
    """
    w = model.world
    if old is None:
        old = (_pair_dist(x_old), _clearance(x_old, model))
    do, co = old
    dn = _pair_dist(x_new)
    bad = np.any((dn < model.pair_min) & (dn < do - 1e-12), axis=-1)
    if w.n_obstacles:
        cn = _clearance(x_new, model, cap=model.clear.c_s)
        bad |= (cn < model.clear.c_s) & (cn < co - 1e-12)
    inb = w.in_bounds(x_new)
    if not bool(inb.all()):
        bad |= ~inb & w.in_bounds(x_old)
    return bad


def step_followers(x: Array, tau: Array, model: Model) -> Array:
    """One discrete control step for agents 1..N-1; see `step_with_clearance`."""
    return step_with_clearance(x, tau, model)[0]


class _StepGuard:
    """`unsafe_agents(trial, x, model)` for trial steps from x of at most `reach` per robot, visiting
    only what one such step can bring to a limit: pairs closer than pair_min + 2 reach, clearances
    below c_s + reach, and the bounds when a footprint is within reach of them (distances and
    clearances are 1-Lipschitz). At large N that is a handful of pairs instead of N^2 (tested equal
    to `unsafe_agents`)."""

    def __init__(self, x: Array, sq: Array, clear: Array, reach: float, model: Model) -> None:
        """sq: squared pair distances of x with an inf diagonal; clear: clearances of x, exact below
        c_s + reach."""
        self.model, self.reach = model, reach
        self.shape = x.shape[:-1]
        n = self.n = x.shape[-2]
        flat = sq.reshape(-1, n, n)
        lim = (model.pair_min + 2 * reach) ** 2
        none = np.zeros(0, dtype=np.intp)
        self.b, self.i, self.j = np.nonzero(flat < lim) if n > 1 and float(flat.min()) < lim else (none, none, none)
        self.d_old = np.sqrt(flat[self.b, self.i, self.j])
        cf = clear.reshape(-1)
        c_lim = model.clear.c_s + reach
        self.rows = np.nonzero(cf < c_lim)[0] if float(cf.min()) < c_lim else none
        self.c_old = cf[self.rows]
        w = model.world
        self.inside = w.all_inside(x, reach)
        self.inb_old = w.in_bounds(x) if not self.inside else None
        self.idle = not self.b.size and not self.rows.size and self.inside

    def unsafe(self, trial: Array) -> NDArray[np.bool_]:
        model, n = self.model, self.n
        bad = np.zeros(int(np.prod(self.shape)), dtype=bool)
        if self.b.size:
            tf = trial.reshape(-1, n, 2)
            dn = np.sqrt(sq_norm(tf[self.b, self.i] - tf[self.b, self.j]))
            hit = (dn < model.pair_min) & (dn < self.d_old - 1e-12)
            bad[(self.b * n + self.i)[hit]] = True
        if self.rows.size:
            cs = model.clear.c_s
            cn = model.world.clearance(trial.reshape(-1, 2)[self.rows], cap=cs)
            bad[self.rows[(cn < cs) & (cn < self.c_old - 1e-12)]] = True
        out = bad.reshape(self.shape)
        if self.inb_old is not None:
            out |= ~model.world.in_bounds(trial) & self.inb_old
        return out

    def pairs_ok(self, x: Array, new: Array) -> NDArray[np.bool_]:
        """Per team (the leading axes): is every pair of `new` (a step of at most `reach` per robot
        from x) at least pair_min apart and closer than r_s? Only the pairs the guard visits can end
        below pair_min; a pair can reach r_s only in a team whose robots are within r_s/2 - reach of
        its leader no more (the same test as `prediction._pairs_ok`, tested equal)."""
        model, n = self.model, self.n
        ok = np.ones(int(np.prod(self.shape[:-1])), dtype=bool)
        if n < 2:
            return ok.reshape(self.shape[:-1])
        if self.b.size:
            nf = new.reshape(-1, n, 2)
            dn = np.sqrt(sq_norm(nf[self.b, self.i] - nf[self.b, self.j]))
            ok[self.b[dn < model.pair_min - 1e-12]] = False
        r_s = model.safety.r_s
        xf = x.reshape(-1, n, 2)
        rad = np.sqrt(sq_norm(xf - xf[:, :1]).max(axis=1))
        wide = np.nonzero(2 * (rad + self.reach) >= r_s)[0]
        if wide.size:
            ok[wide] &= pair_sq(new.reshape(-1, n, 2)[wide]).max(axis=(1, 2)) < r_s * r_s
        return ok.reshape(self.shape[:-1])


def step_with_clearance(x: Array, tau: Array, model: Model, far: NDArray[np.bool_] | None = None) -> tuple[Array, Array]:
    """One discrete control step for agents 1..N-1 and the clearances of x; see `step_checked`."""
    new, clear, _, _ = step_checked(x, tau, model, far)
    return new, clear


def step_checked(
    x: Array, tau: Array, model: Model, far: NDArray[np.bool_] | None = None
) -> tuple[Array, Array, NDArray[np.bool_], NDArray[np.intp]]:
    """One discrete control step for agents 1..N-1 (the leader, row 0, is held where it is);
    x, tau (..., N, 2), leading axes are independent teams.

    Back-off (METHOD): a follower whose trial step would cross a barrier halves its step, up to
    `max_backoff` times, then holds still; repeated until no moving agent is unsafe, so no discrete
    step ever crosses the pair safety distance or c_s. A team that cannot be resolved holds still.
    Also returns the clearances (..., N) of x, exact below `model.obstacle_reach` (and at least
    that where larger, inf when no obstacle is measured).

    far (..., N): robots the caller knows to be at least `model.obstacle_reach` from every obstacle
    (from a lower bound on their clearance); they are not measured, which changes nothing.

    Also returns, per team (the leading axes), whether every pair of the new positions is at least
    the pair safety distance apart and closer than r_s (the prediction's check after each step,
    from the pairs the step already looked at).
    """
    w = model.world
    # exact pruning: an obstacle farther than c_c + one step from a robot neither pushes it (barrier
    # zero) nor blocks its trial step (c_s < c_c); such pairs are left out (clearance inf)
    obs = _obstacles(x, model, model.obstacle_reach, far) if w.n_obstacles else None
    sq = pair_sq(x, np.inf)  # no self-pairs (potential_gradient sets its own diagonal)
    u = follower_velocities(x, tau, model, obs, sq)
    clear = np.full(x.shape[:-1], np.inf)
    if obs is not None and obs[0].size:
        np.minimum.at(clear.reshape(-1), obs[0], obs[1])
    dt = model.control.dt
    # both laws keep every speed within v_max (saturation; the CBF speed octagon), so no trial step
    # is longer than max_move
    guard = _StepGuard(x, sq, clear, model.max_move, model)
    if guard.idle:  # no trial step can reach a limit
        new = x + dt * u
        return new, clear, guard.pairs_ok(x, new), np.zeros(x.shape[:-2], dtype=np.intp)
    h = np.full(x.shape[:-1], dt)
    h[..., 0] = 0.0
    halvings = np.zeros(x.shape[:-1], dtype=int)
    for _ in range(model.control.max_backoff + x.shape[-2] + 1):
        trial = x + h[..., None] * u
        bad = guard.unsafe(trial) & (h > 0)
        if not bad.any():
            return trial, clear, guard.pairs_ok(x, trial), halvings.sum(axis=-1)
        halvings[bad] += 1
        h[bad] = np.where(halvings[bad] > model.control.max_backoff, 0.0, h[bad] / 2)
    trial = x + h[..., None] * u
    unresolved = np.any(guard.unsafe(trial) & (h > 0), axis=-1)
    new = np.where(unresolved[..., None, None], x, trial)
    return new, clear, guard.pairs_ok(x, new), halvings.sum(axis=-1)
