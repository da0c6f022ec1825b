"""The team model and the barrier-function follower law (METHOD.md; Han, Huang & Panagou, ACC 2018
style recentred barriers), run by the compiled kernels: one code path for the follower processes
and the planner's prediction (formation.kernels.controller has the law and the back-off)."""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
from numpy.typing import NDArray

from formation.geometry import World
from formation.kernels import arg
from formation.kernels import controller as kernel
from formation.kernels import edge as edge_kernel
from formation.kernels.controller import Params
from formation.params import Clearances, ControlParams, Safety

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
    def kernel_params(self) -> Params:
        """The constants the compiled kernels take (formation.kernels.controller.Params)."""
        c, sf, cl = self.control, self.safety, self.clear
        return Params(
            k=c.k, k_f=c.k_f, k_n=c.k_n, k_c=c.k_c, k_m=c.k_m, k_o=c.k_o, v_max=c.v_max, dt=c.dt, d_c=sf.d_c,
            r_a=c.r_a_frac * sf.r_s, r_s=sf.r_s, pair_min=self.pair_min, c_s=cl.c_s, c_c=cl.c_c, reach=self.obstacle_reach,
            max_move=self.max_move, step_max=c.step_max, max_backoff=c.max_backoff, settle_tol=c.settle_tol,
            settle_steps=c.settle_steps, stall_tol=c.stall_tol, sub_len=c.v_leader * c.dt, v_leader=c.v_leader, o_s=sf.o_s,
            cbf=c.mode == "cbf", cbf_gamma=c.cbf_gamma,
        )  # fmt: skip

    @cached_property
    def obstacle_reach(self) -> float:
        """Clearance beyond which an obstacle plays no part in a control step: c_c + one step (it
        neither pushes a robot, the barrier being zero beyond c_c, nor blocks its trial step)."""
        return self.clear.c_c + self.control.step_max


def pair_sq(x: Array, diagonal: float | None = None) -> Array:
    """Squared distances ||x_i - x_j||^2 (..., N, N) for positions x (..., N, 2), with the diagonal
    set to `diagonal` when given (inf leaves self-pairs out of a minimum)."""
    dx = x[..., :, None, 0] - x[..., None, :, 0]
    dy = x[..., :, None, 1] - x[..., None, :, 1]
    s = dx * dx + dy * dy
    if diagonal is not None:
        idx = np.arange(x.shape[-2])
        s[..., idx, idx] = diagonal
    return s


def _band_value(s: Array, lo: float, hi: float) -> Array:
    a, b = hi * hi, lo * lo
    s = np.maximum(s, b * (1 + 1e-4) + 1e-12)
    return np.where(s < a, ((s - a) / (s - b)) ** 2, 0.0)


def potential(x: Array, tau: Array, model: Model) -> float:
    """V of the barrier law (for gradient checks and diagnostics), x and tau (N, 2):

    V = k_f/2 sum_i ||Y_i0||^2 + k_n/(2(N-1)) sum_{i<j, i,j>=1} ||Y_ij||^2
        + k_c sum V^c(X_ij) + k_m sum V^m(X_ij) + k_o sum_i sum_obs V^o(clearance)
    Decision (METHOD gap): the formation edges are the complete graph, with leader edges weighted
    k_f and follower-follower edges k_n/(N-1), so the rigid-translation mode decays at rate k k_f
    for any N (with equal weights it slows down like 1/N)."""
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
        dist, _ = model.world.clearances(x, grad=False)
        v += c.k_o * float(np.sum(np.where(dist > 0, _band_value(dist * dist, cl.c_s, cl.c_c), 0.0)))
    return v


def _arrays(x: Array, tau: Array) -> tuple[Array, Array]:
    x = arg(x)
    return x, arg(np.broadcast_to(tau, x.shape))


def potential_gradient(x: Array, tau: Array, model: Model) -> Array:
    """grad_i V for every agent i, the leader's row too (the barrier law before its gain and
    saturation); x, tau (N, 2) -> (N, 2)."""
    x, tau = _arrays(x, tau)
    obs, poly, _ = model.world.kernel_arrays
    g = np.empty_like(x)
    kernel.gradient(x, tau, obs, poly, model.kernel_params, g)
    return g


def follower_velocities(x: Array, tau: Array, model: Model) -> Array:
    """u_i = -k grad_i V, saturated at v_max per agent, or with control.mode == "cbf" the nominal
    tracking law filtered by the CBF-QP (formation.kernels.controller.cbf_velocities); row 0 (the leader) is zero. (N, 2)."""
    x, tau = _arrays(x, tau)
    obs, poly, _ = model.world.kernel_arrays
    u = np.empty_like(x)
    kernel.law(x, tau, obs, poly, model.kernel_params, u)
    return u


def step_followers(x: Array, tau: Array, model: Model) -> Array:
    """One discrete control step for agents 1..N-1 (the leader, row 0, is held where it is), as the
    prediction steps a team: the law, then the back-off (METHOD): a follower whose trial step would
    cross a barrier halves its step, up to control.max_backoff times, then holds still; repeated
    until no moving agent is unsafe, so no discrete step ever crosses the pair safety distance or
    c_s. A team that cannot be resolved holds still. x, tau (N, 2)."""
    x, tau = _arrays(x, tau)
    obs, poly, box = model.world.kernel_arrays
    new, clear = np.empty_like(x), np.empty(x.shape[0])
    edge_kernel.team_step(x, tau, obs, poly, box, model.kernel_params, new, clear)
    return new


def _pair_dist(x: Array) -> Array:
    """Pair distances (..., N, N), inf on the diagonal."""
    return np.sqrt(pair_sq(x, np.inf))


def min_pair_distance(x: Array) -> float:
    """Smallest distance between two robots at x (N, 2); inf for fewer than two."""
    return float(_pair_dist(x).min()) if x.shape[-2] > 1 else float("inf")
