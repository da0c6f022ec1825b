"""The numpy CBF-QP safety filter of commit 0469354, frozen as the compiled kernels' oracle (tests only).

As it was: Decentralised CBF-QP safety filter (Wang, Ames & Egerstedt, "Safety barrier certificates for
collision-free multirobot systems", T-RO 2017), the controller's second mode.

Each follower i solves   min ||u - u_nom||^2   subject to
  -2 X_ij^T u <= (gamma/2) h_ij^3,  h_ij = ||X_ij||^2 - d^2        (every neighbour j; half the responsibility)
  -2 c_ik g_ik^T u <= gamma h_ik^3,  h_ik = c_ik^2 - c_s^2          (every near obstacle k, full responsibility;
                                                                     c = box clearance, g its gradient)
  n_m^T u <= v_max cos(pi/8)                                         (the speed disc, as an inscribed octagon)
with the exact small-QP solver below. Decision (METHOD gap): the speed bound is the inscribed regular
octagon, so every constraint is linear and u = 0 is always feasible in a safe state.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from tests.oracle.control import Model

Array = NDArray[np.float64]

_OCT = np.array([[math.cos(k * math.pi / 4), math.sin(k * math.pi / 4)] for k in range(8)])


def solve_qp_2d(u_nom: Array, a: Array, b: Array, eps: float = 1e-9) -> tuple[Array, NDArray[np.bool_]]:
    """Exact solution of min ||u - u_nom||^2 s.t. a u <= b, for many independent 2-D problems.

    u_nom (M, 2), a (M, C, 2), b (M, C) (rows with a = 0 and b = inf are padding). The optimum of a
    strictly convex QP in the plane is u_nom itself, its projection onto one active constraint line,
    or a vertex where two meet; we enumerate those candidates, keep the feasible ones and take the
    nearest. Returns (u (M, 2), feasible (M,)); infeasible problems return u = 0.
    """
    m, c = b.shape
    an = np.sum(a * a, axis=-1)  # (M, C)
    cand = [u_nom[:, None, :]]
    with np.errstate(invalid="ignore", divide="ignore"):
        viol = np.einsum("mcd,md->mc", a, u_nom) - b
        proj = u_nom[:, None, :] - (viol / np.where(an > 0, an, 1.0))[..., None] * a
        proj = np.where((an > 0)[..., None] & np.isfinite(b)[..., None], proj, np.nan)
        cand.append(proj)
        if c >= 2:
            i, j = np.triu_indices(c, 1)
            a1, a2, b1, b2 = a[:, i], a[:, j], b[:, i], b[:, j]
            det = a1[..., 0] * a2[..., 1] - a1[..., 1] * a2[..., 0]
            ok = (np.abs(det) > 1e-12) & np.isfinite(b1) & np.isfinite(b2)
            d = np.where(ok, det, 1.0)
            vx = (b1 * a2[..., 1] - b2 * a1[..., 1]) / d
            vy = (a1[..., 0] * b2 - a2[..., 0] * b1) / d
            vert = np.stack([vx, vy], axis=-1)
            cand.append(np.where(ok[..., None], vert, np.nan))
    allc = np.concatenate(cand, axis=1)  # (M, Q, 2)
    lhs = np.einsum("mcd,mqd->mqc", a, np.nan_to_num(allc, nan=0.0))
    feas = np.all(lhs <= b[:, None, :] + eps * (1.0 + np.abs(b[:, None, :])), axis=-1) & ~np.isnan(allc[..., 0])
    dist = np.where(feas, np.sum((allc - u_nom[:, None, :]) ** 2, axis=-1), np.inf)
    k = np.argmin(dist, axis=1)
    found = np.isfinite(dist[np.arange(m), k])
    u = np.where(found[:, None], allc[np.arange(m), k], 0.0)
    return u, found


def nominal_velocities(x: Array, tau: Array, model: Model) -> Array:
    """The nominal tracking law u_nom_i = k k_f (leader + tau_i - x_i), saturated at v_max; (N, 2)."""
    c = model.control
    u = c.k * c.k_f * ((x[0] + tau) - x)
    u[0] = 0.0
    sp = np.linalg.norm(u, axis=1, keepdims=True)
    return np.where(sp > c.v_max, u * (c.v_max / np.where(sp > 0, sp, 1.0)), u)


def cbf_velocities(x: Array, tau: Array, model: Model, gamma: float = 5.0, rotate_rad: float = 0.3) -> Array:
    """Filtered follower velocities (N, 2) (row 0, the leader, is zero).

    Deadlock breaking (METHOD): when the filter cuts a follower's speed below 10 % of its nominal
    speed, the nominal velocity is rotated by `rotate_rad` (always the same way, so symmetric swaps
    resolve) and the QP solved again.
    """
    n = x.shape[0]
    u_nom = nominal_velocities(x, tau, model)
    d_safe = model.pair_min
    rows_a, rows_b = [], []
    # neighbours
    dx = x[:, None, :] - x[None, :, :]  # X_ij
    h = np.sum(dx * dx, axis=-1) - d_safe * d_safe
    a_pair = -2.0 * dx
    b_pair = 0.5 * gamma * np.maximum(h, 0.0) ** 3
    b_pair[np.arange(n), np.arange(n)] = np.inf
    rows_a.append(a_pair)
    rows_b.append(b_pair)
    # obstacles
    if model.world.n_obstacles:
        dist, g = model.world.clearances(x)
        cs = model.clear.c_s
        h_o = dist * dist - cs * cs
        rows_a.append(-2.0 * dist[..., None] * g)
        rows_b.append(np.where(dist < 10 * model.clear.c_c, gamma * np.maximum(h_o, 0.0) ** 3, np.inf))
    # speed octagon
    rows_a.append(np.broadcast_to(_OCT, (n, 8, 2)))
    rows_b.append(np.full((n, 8), model.control.v_max * math.cos(math.pi / 8)))
    a = np.concatenate(rows_a, axis=1)
    b = np.concatenate(rows_b, axis=1)
    u, _ = solve_qp_2d(u_nom, a, b)
    slow = (np.linalg.norm(u, axis=1) < 0.1 * np.linalg.norm(u_nom, axis=1)) & (np.linalg.norm(u_nom, axis=1) > 1e-6)
    if slow.any():
        cr, sr = math.cos(rotate_rad), math.sin(rotate_rad)
        rot = u_nom[slow] @ np.array([[cr, sr], [-sr, cr]])
        u2, _ = solve_qp_2d(rot, a[slow], b[slow])
        u[slow] = u2
    u[0] = 0.0
    return u
