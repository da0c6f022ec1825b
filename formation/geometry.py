"""Obstacles as boxes and exact robot-box clearance. FCL (eq. 2's DistanceCheck) is the source of truth;
the vectorised analytic path below (Minkowski polygons) is what the planner uses and is tested against FCL."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import fcl
import numpy as np
from numpy.typing import NDArray

from formation.params import Robot

Array = NDArray[np.float64]


@dataclass(frozen=True)
class Box:
    """An obstacle box: centre (x, y, z), size (sx, sy, sz) > 0, rotated by yaw (rad) about z."""

    id: str
    center: tuple[float, float, float]
    size: tuple[float, float, float]
    yaw: float = 0.0

    def __post_init__(self) -> None:
        if len(self.center) != 3 or not all(math.isfinite(v) for v in self.center):
            raise ValueError(f"obstacle {self.id!r}: center must be 3 finite numbers, got {self.center}")
        if len(self.size) != 3 or not all(math.isfinite(v) and v > 0 for v in self.size):
            raise ValueError(f"obstacle {self.id!r}: size must be 3 finite numbers > 0, got {self.size}")
        if not math.isfinite(self.yaw):
            raise ValueError(f"obstacle {self.id!r}: yaw must be finite, got {self.yaw}")

    def corners_xy(self) -> Array:
        """Footprint corners (4, 2), counter-clockwise."""
        hx, hy = self.size[0] / 2, self.size[1] / 2
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        local = np.array([[hx, hy], [-hx, hy], [-hx, -hy], [hx, -hy]])
        return local @ np.array([[c, s], [-s, c]]) + np.array(self.center[:2])


def _convex_hull(p: Array) -> Array:
    """Counter-clockwise hull (Andrew's monotone chain)."""
    pts = sorted({(round(float(x), 12), round(float(y), 12)) for x, y in p})

    def cross(o: tuple[float, float], a: tuple[float, float], b: tuple[float, float]) -> float:
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    lower: list[tuple[float, float]] = []
    for q in pts:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], q) <= 1e-15:
            lower.pop()
        lower.append(q)
    upper: list[tuple[float, float]] = []
    for q in reversed(pts):
        while len(upper) >= 2 and cross(upper[-2], upper[-1], q) <= 1e-15:
            upper.pop()
        upper.append(q)
    return np.array(lower[:-1] + upper[:-1])


_MAXV = 8  # a rectangle (+) an axis-aligned rectangle has at most 8 vertices


@dataclass(frozen=True, eq=False)
class World:
    """Bounds [[xmin, ymin], [xmax, ymax]], obstacle boxes and the robot footprint.

    Clearance of a robot at p = signed distance from p to the Minkowski sum obstacle (+) robot
    footprint (exact for box prisms standing on the ground; combined with the z gap when they do
    not overlap in height).
    """

    bounds: tuple[tuple[float, float], tuple[float, float]]
    obstacles: tuple[Box, ...]
    robot: Robot = field(default_factory=Robot)
    _verts: Array = field(init=False, repr=False)  # (K, 8, 2) padded CCW
    _normals: Array = field(init=False, repr=False)  # (K, 8, 2) outward unit normals (0 for padding)
    _offs: Array = field(init=False, repr=False)  # (K, 8) normal . vertex (+inf for padding)
    _dz: Array = field(init=False, repr=False)  # (K,) vertical gap robot/obstacle (0 if they overlap)
    _any_dz: bool = field(init=False, repr=False)
    _is_aabb: NDArray[np.bool_] = field(init=False, repr=False)  # (K,) yaw = 0 (mod pi/2): closed form
    _c: Array = field(init=False, repr=False)  # (K, 2) centres
    _h: Array = field(init=False, repr=False)  # (K, 2) Minkowski half-sizes (axis-aligned ones)
    _mlo: Array = field(init=False, repr=False)  # (K, 2) Minkowski polygon bounding box
    _mhi: Array = field(init=False, repr=False)
    _all: NDArray[np.intp] = field(init=False, repr=False)
    _edges: Array = field(init=False, repr=False)  # (K, 8, 2) polygon edge vectors
    _inv_len2: Array = field(init=False, repr=False)  # (K, 8) 1/|edge|^2, 0 for padding
    _in_lo: Array = field(init=False, repr=False)  # box of allowed robot centres
    _in_hi: Array = field(init=False, repr=False)

    def __post_init__(self) -> None:
        (x0, y0), (x1, y1) = self.bounds
        if not all(math.isfinite(v) for v in (x0, y0, x1, y1)) or not (x1 > x0 and y1 > y0):
            raise ValueError(f"world bounds must be finite [[xmin, ymin], [xmax, ymax]] with max > min, got {self.bounds}")
        ids = [b.id for b in self.obstacles]
        if len(set(ids)) != len(ids):
            dup = sorted({i for i in ids if ids.count(i) > 1})
            raise ValueError(f"obstacle ids must be unique, repeated: {dup}")
        k = len(self.obstacles)
        verts = np.zeros((k, _MAXV, 2))
        normals = np.zeros((k, _MAXV, 2))
        offs = np.full((k, _MAXV), np.inf)
        dz = np.zeros(k)
        hx, hy = self.robot.size[0] / 2, self.robot.size[1] / 2
        rob = np.array([[hx, hy], [-hx, hy], [-hx, -hy], [hx, -hy]])
        rz0, rz1 = 0.0, self.robot.size[2]
        for i, b in enumerate(self.obstacles):
            hull = _convex_hull((b.corners_xy()[:, None, :] + rob[None, :, :]).reshape(-1, 2))
            m = len(hull)
            verts[i, :m] = hull
            verts[i, m:] = hull[0]
            e = np.roll(hull, -1, axis=0) - hull
            nrm = np.stack([e[:, 1], -e[:, 0]], axis=1)
            nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
            normals[i, :m] = nrm
            offs[i, :m] = np.sum(nrm * hull, axis=1)
            oz0, oz1 = b.center[2] - b.size[2] / 2, b.center[2] + b.size[2] / 2
            dz[i] = max(0.0, oz0 - rz1, rz0 - oz1)
        is_aabb = np.zeros(k, dtype=bool)
        centres = np.zeros((k, 2))
        halves = np.zeros((k, 2))
        for i, b in enumerate(self.obstacles):
            centres[i] = b.center[:2]
            quarter = (b.yaw / (math.pi / 2)) % 1.0
            if min(quarter, 1 - quarter) < 1e-12:
                swap = round(b.yaw / (math.pi / 2)) % 2 == 1
                sx, sy = (b.size[1], b.size[0]) if swap else (b.size[0], b.size[1])
                is_aabb[i] = True
                halves[i] = (sx / 2 + hx, sy / 2 + hy)
        arrays = {
            "_verts": verts,
            "_normals": normals,
            "_offs": offs,
            "_dz": dz,
            "_is_aabb": is_aabb,
            "_c": centres,
            "_h": halves,
            "_mlo": verts.min(axis=1) if k else np.zeros((0, 2)),
            "_mhi": verts.max(axis=1) if k else np.zeros((0, 2)),
            "_all": np.arange(k, dtype=np.intp),
            "_edges": (edges := np.roll(verts, -1, axis=1) - verts),
            "_inv_len2": np.where((l2 := np.sum(edges * edges, axis=-1)) > 0, 1.0 / np.where(l2 > 0, l2, 1.0), 0.0),
            "_in_lo": np.array([x0 + hx, y0 + hy]),
            "_in_hi": np.array([x1 - hx, y1 - hy]),
        }
        for name, val in arrays.items():
            val.setflags(write=False)
            object.__setattr__(self, name, val)
        object.__setattr__(self, "_any_dz", bool(np.any(dz > 0)))

    @property
    def n_obstacles(self) -> int:
        return len(self.obstacles)

    def with_obstacles(self, obstacles: tuple[Box, ...]) -> World:
        return World(self.bounds, obstacles, self.robot)

    def in_bounds(self, p: Array) -> NDArray[np.bool_]:
        """Whole robot footprint inside the bounds, for points (..., 2)."""
        p = np.asarray(p)
        return np.all((p >= self._in_lo) & (p <= self._in_hi), axis=-1)

    def nearby(self, lo: Array, hi: Array, margin: float) -> NDArray[np.intp]:
        """Obstacles that can be within `margin` of a robot whose centre lies in the box [lo, hi]
        (every obstacle with clearance < margin at such a point is included)."""
        gap = np.maximum(0.0, np.maximum(self._mlo - hi, lo - self._mhi))
        near = (gap[:, 0] ** 2 + gap[:, 1] ** 2 + self._dz**2) < margin * margin
        return self._all[near]

    def clearances(self, p: Array, grad: bool = True, only: NDArray[np.intp] | None = None) -> tuple[Array, Array]:
        """Per-obstacle clearance of robot boxes at points p (M, 2) and its gradient.

        Returns (d (M, K), grad (M, K, 2)) for all obstacles, or for the indices `only` in that
        order: d < 0 means penetration (its depth in the plane); grad is the unit direction that
        increases d fastest (zeros when grad=False). Axis-aligned obstacles take a closed form (the
        Minkowski sum is a box); rotated ones the convex-polygon distance.
        """
        p = np.asarray(p, dtype=float).reshape(-1, 2)
        sel = self._all if only is None else only
        m, k = p.shape[0], sel.size
        d = np.empty((m, k))
        g = np.zeros((m, k, 2))
        if k == 0:
            return d, g
        flags = self._is_aabb[sel]
        ia = np.nonzero(flags)[0]  # positions within sel
        ip = np.nonzero(~flags)[0]
        if ia.size:
            oa = sel[ia]
            rel = p[:, None, :] - self._c[oa][None]
            q = np.abs(rel) - self._h[oa][None]
            qp = np.maximum(q, 0.0)
            out = np.sqrt(np.sum(qp * qp, axis=-1))
            qmax = np.max(q, axis=-1)
            d[:, ia] = out + np.minimum(qmax, 0.0)
            if grad:
                sgn = np.where(rel >= 0, 1.0, -1.0)
                with np.errstate(invalid="ignore", divide="ignore"):
                    g_out = sgn * qp / np.where(out > 0, out, 1.0)[..., None]
                axis_x = (q[..., 0] >= q[..., 1])[..., None]
                g_in = sgn * np.where(axis_x, np.array([1.0, 0.0]), np.array([0.0, 1.0]))
                g[:, ia] = np.where((out > 0)[..., None], g_out, g_in)
        if ip.size:
            op = sel[ip]
            dp, gp = _polygon_sd(p, self._verts[op], self._edges[op], self._inv_len2[op], self._normals[op], self._offs[op], grad)
            d[:, ip] = dp
            g[:, ip] = gp
        if self._any_dz:
            dz = self._dz[sel][None, :]
            d3 = np.sqrt(np.maximum(d, 0.0) ** 2 + dz * dz)
            if grad:
                scale = np.where(d3 > 0, np.maximum(d, 0.0) / np.where(d3 > 0, d3, 1.0), 0.0)
                g = np.where((dz > 0)[..., None], g * scale[..., None], g)
            d = np.where(dz > 0, d3, d)
        return d, g

    def clearance(self, p: Array, only: NDArray[np.intp] | None = None, cap: float | None = None) -> Array:
        """Minimum clearance over obstacles (or the indices `only`) for robots at p (M, 2) -> (M,);
        inf with no obstacles. With `cap`, the result is min(clearance, cap), computed from the
        obstacles within cap of the points' bounding box only (exact below the cap)."""
        p = np.asarray(p, dtype=float).reshape(-1, 2)
        if cap is not None and only is None and self.n_obstacles:
            only = self.nearby(p.min(axis=0), p.max(axis=0), cap)
        d, _ = self.clearances(p, grad=False, only=only)
        out = d.min(axis=1) if d.shape[1] else np.full(d.shape[0], np.inf)
        return out if cap is None else np.minimum(out, cap)


def _polygon_sd(p: Array, verts: Array, edges: Array, inv_len2: Array, normals: Array, offs: Array, grad: bool) -> tuple[Array, Array]:
    """Signed distance from points p (M, 2) to convex polygons (K, V, 2) (padded CCW), with gradient.

    edges (K, V, 2) = next vertex - vertex, inv_len2 (K, V) = 1/|edge|^2 (0 for padding edges).
    """
    m, k = p.shape[0], verts.shape[0]
    rel = p[:, None, None, :] - verts[None]  # (M, K, V, 2)
    t = np.clip(np.einsum("mkvc,kvc->mkv", rel, edges) * inv_len2[None], 0.0, 1.0)
    diff = rel - t[..., None] * edges[None]
    dist2 = np.einsum("mkvc,mkvc->mkv", diff, diff)
    j = np.argmin(dist2, axis=-1)  # nearest edge (M, K)
    d_out = np.sqrt(np.take_along_axis(dist2, j[..., None], axis=-1)[..., 0])
    sd_edges = np.einsum("kvc,mc->mkv", normals, p) - offs[None]
    sd_max = np.max(sd_edges, axis=-1)
    inside = sd_max <= 0.0
    d = np.where(inside, sd_max, d_out)
    g = np.zeros((m, k, 2))
    if grad:
        dj = np.take_along_axis(diff, j[..., None, None], axis=2)[:, :, 0, :]
        with np.errstate(invalid="ignore", divide="ignore"):
            g_out = dj / np.where(d_out > 0, d_out, 1.0)[..., None]
        e = np.argmax(sd_edges, axis=-1)
        g_in = normals[np.arange(k)[None, :], e]
        g = np.where(inside[..., None], g_in, g_out)
    return d, g


# --- FCL reference ----------------------------------------------------------------------------------


def _rotz(yaw: float) -> Array:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


class FclWorld:
    """FCL mirror of a World: the reference for collision and distance (eq. 2)."""

    def __init__(self, world: World) -> None:
        self.world = world
        self._obs = [
            fcl.CollisionObject(fcl.Box(*b.size), fcl.Transform(_rotz(b.yaw), np.array(b.center, dtype=float))) for b in world.obstacles
        ]
        self._robot_geom = fcl.Box(*world.robot.size)
        self._manager = fcl.DynamicAABBTreeCollisionManager()
        if self._obs:
            self._manager.registerObjects(self._obs)
            self._manager.setup()

    def _robot(self, p: Array) -> fcl.CollisionObject:
        z = self.world.robot.size[2] / 2
        return fcl.CollisionObject(self._robot_geom, fcl.Transform(np.eye(3), np.array([p[0], p[1], z], dtype=float)))

    def collides(self, p: Array) -> bool:
        """Does a robot box at p (2,) intersect any obstacle box?"""
        if not self._obs:
            return False
        data = fcl.CollisionData(request=fcl.CollisionRequest())
        self._manager.collide(self._robot(p), data, fcl.defaultCollisionCallback)
        return bool(data.result.is_collision)

    def distance(self, p: Array) -> float:
        """Minimum robot-box to obstacle-box distance at p (2,); <= 0 when colliding (FCL reports -1)."""
        if not self._obs:
            return math.inf
        if self.collides(p):
            return 0.0
        rob = self._robot(p)
        best = math.inf
        for o in self._obs:
            best = min(best, float(fcl.distance(o, rob, fcl.DistanceRequest(), fcl.DistanceResult())))
        return best

    def robots_collide(self, a: Array, b: Array) -> bool:
        """Do robot boxes at a and b (2,) intersect?"""
        return bool(fcl.collide(self._robot(a), self._robot(b), fcl.CollisionRequest(), fcl.CollisionResult()))
