"""Obstacles as boxes and exact robot-box clearance. FCL (eq. 2's DistanceCheck) is the source of truth;
the analytic path (Minkowski polygons, measured by the compiled formation.kernels.geometry) is what
the planner uses and is tested against FCL."""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field

import fcl
import numpy as np
from numpy.typing import NDArray

from formation.kernels import arg
from formation.kernels import geometry as kernels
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
        object.__setattr__(self, "center", tuple(float(v) for v in self.center))  # hashable: worlds cache each box's rows
        object.__setattr__(self, "size", tuple(float(v) for v in self.size))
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

    def outside(self, bounds: tuple[tuple[float, float], tuple[float, float]]) -> bool:
        """Does the footprint lie wholly outside these bounds (beyond one of their sides)?"""
        xy = self.corners_xy()
        lo, hi = xy.min(axis=0), xy.max(axis=0)
        (x0, y0), (x1, y1) = bounds
        return bool(hi[0] < x0 or lo[0] > x1 or hi[1] < y0 or lo[1] > y1)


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


@functools.lru_cache(maxsize=1 << 15)
def _footprint_rows(b: Box, hx: float, hy: float, rz1: float) -> tuple[Array, Array]:
    """A box's row of the kernels' obstacle table (OBS_COLS,) and its Minkowski polygon (_MAXV,
    POLY_COLS), for a robot of half sizes hx, hy and height rz1 (read-only, shared by every World
    that holds the box: the world, the leader and the recorder rebuild theirs on every change)."""
    obs = np.zeros(kernels.OBS_COLS)
    poly = np.zeros((_MAXV, kernels.POLY_COLS))
    poly[:, 7] = np.inf  # padding: no offset
    rob = np.array([[hx, hy], [-hx, hy], [-hx, -hy], [hx, -hy]])
    rz0 = 0.0
    pts = (b.corners_xy()[:, None, :] + rob[None, :, :]).reshape(-1, 2)
    if b.yaw == 0.0:  # an axis-aligned sum is its bounding rectangle: _convex_hull's corners and order, without its Python loop
        (x0, y0), (x1, y1) = (round(float(v), 12) for v in pts.min(axis=0)), (round(float(v), 12) for v in pts.max(axis=0))
        hull = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])
    else:
        hull = _convex_hull(pts)
    m = len(hull)
    verts = np.concatenate([hull, np.repeat(hull[:1], _MAXV - m, axis=0)])  # padded with the first vertex
    e = np.roll(hull, -1, axis=0) - hull
    nrm = np.stack([e[:, 1], -e[:, 0]], axis=1)
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    edges = np.roll(verts, -1, axis=0) - verts
    l2 = np.sum(edges * edges, axis=-1)
    poly[:, 0:2] = verts
    poly[:, 2:4] = edges
    poly[:, 4] = np.where(l2 > 0, 1.0 / np.where(l2 > 0, l2, 1.0), 0.0)
    poly[:m, 5:7] = nrm
    poly[:m, 7] = np.sum(nrm * hull, axis=1)
    oz0, oz1 = b.center[2] - b.size[2] / 2, b.center[2] + b.size[2] / 2
    dz = max(0.0, oz0 - rz1, rz0 - oz1)
    obs[1:3] = b.center[:2]
    quarter = (b.yaw / (math.pi / 2)) % 1.0
    if min(quarter, 1 - quarter) < 1e-12:  # yaw = 0 (mod pi/2): the Minkowski sum is a box (closed form)
        swap = round(b.yaw / (math.pi / 2)) % 2 == 1
        sx, sy = (b.size[1], b.size[0]) if swap else (b.size[0], b.size[1])
        obs[0] = 1.0
        obs[3:5] = (sx / 2 + hx, sy / 2 + hy)
    obs[5:7] = verts.min(axis=0)
    obs[7:9] = verts.max(axis=0)
    obs[9], obs[10], obs[11] = dz, dz * dz, m
    obs.setflags(write=False)
    poly.setflags(write=False)
    return obs, poly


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
    # the world as the compiled kernels take it (formation.kernels.geometry's obs, poly and box)
    _obs: Array = field(init=False, repr=False)  # (OBS_COLS, K)
    _poly: Array = field(init=False, repr=False)  # (K, 8, POLY_COLS)
    _box: Array = field(init=False, repr=False)  # (4,) the box of allowed robot centres

    def __post_init__(self) -> None:
        (x0, y0), (x1, y1) = self.bounds
        if not all(math.isfinite(v) for v in (x0, y0, x1, y1)) or not (x1 > x0 and y1 > y0):
            raise ValueError(f"world bounds must be finite [[xmin, ymin], [xmax, ymax]] with max > min, got {self.bounds}")
        ids = [b.id for b in self.obstacles]
        if len(set(ids)) != len(ids):
            dup = sorted({i for i in ids if ids.count(i) > 1})
            raise ValueError(f"obstacle ids must be unique, repeated: {dup}")
        k = len(self.obstacles)
        hx, hy = self.robot.size[0] / 2, self.robot.size[1] / 2
        obs = np.zeros((k, kernels.OBS_COLS))
        poly = np.zeros((k, _MAXV, kernels.POLY_COLS))
        for i, b in enumerate(self.obstacles):  # each box's rows computed once per robot size (a world of 10 000 is rebuilt often)
            obs[i], poly[i] = _footprint_rows(b, hx, hy, self.robot.size[2])
        box = np.array([x0 + hx, y0 + hy, x1 - hx, y1 - hy])
        obs = np.ascontiguousarray(obs.T)  # (OBS_COLS, K): the kernels read a quantity across obstacles in order
        for name, val in (("_obs", obs), ("_poly", poly), ("_box", box)):
            val.setflags(write=False)
            object.__setattr__(self, name, val)

    @property
    def n_obstacles(self) -> int:
        return len(self.obstacles)

    @property
    def kernel_arrays(self) -> tuple[Array, Array, Array]:
        """(obs, poly, box): this world as the compiled kernels take it (formation.kernels.geometry)."""
        return self._obs, self._poly, self._box

    def in_bounds(self, p: Array) -> NDArray[np.bool_]:
        """Whole robot footprint inside the bounds, for points (..., 2)."""
        p = np.asarray(p)
        return np.all((p >= self._box[:2]) & (p <= self._box[2:]), axis=-1)

    def centre_box(self) -> tuple[tuple[float, float], tuple[float, float]]:
        """The box of robot centres whose footprint is inside the bounds: ((x0, y0), (x1, y1))."""
        x0, y0, x1, y1 = self._box.tolist()
        return (x0, y0), (x1, y1)

    def all_inside(self, p: Array, margin: float) -> bool:
        """Is every robot footprint at points p (..., 2) at least `margin` inside the bounds?"""
        return bool(((p >= self._box[:2] + margin) & (p <= self._box[2:] - margin)).all())

    def clearances(self, p: Array, grad: bool = True) -> tuple[Array, Array]:
        """Per-obstacle clearance of robot boxes at points p (M, 2) and its gradient: (d (M, K),
        grad (M, K, 2)); d < 0 means penetration (its depth in the plane); grad is the unit
        direction that increases d fastest (zeros when grad=False)."""
        obs, poly, _ = self.kernel_arrays
        d, g = kernels.clearance_matrix(_points(p), obs, poly)
        return d, (g if grad else np.zeros_like(g))

    def nearest_obstacle(self, p: Array) -> Box:
        """The obstacle nearest to (or deepest into) a robot at p (2,); the world has obstacles."""
        d, _ = self.clearances(np.asarray(p, dtype=float).reshape(1, 2), grad=False)
        return self.obstacles[int(np.argmin(d[0]))]

    def closer_than(self, p: Array, c: float) -> NDArray[np.bool_]:
        """Where a robot box at p (M, 2) has a clearance below c (c < 0: penetrates some obstacle by
        more than -c)."""
        obs, poly, _ = self.kernel_arrays
        out: NDArray[np.bool_] = kernels.closer_than(_points(p), obs, poly, float(c))
        return out

    def boxes_clear(self, lo: Array, hi: Array, margin: float) -> NDArray[np.bool_]:
        """For axis-aligned regions [lo, hi] (M, 2) of robot centres: True where every robot in the
        region is certainly more than `margin` from every obstacle (the region's distance to each
        obstacle's bounding box, with the vertical gap, bounds the clearance from below); False
        means not certain. Bounds are not considered."""
        out: NDArray[np.bool_] = kernels.boxes_clear(_points(lo), _points(hi), self.kernel_arrays[0], float(margin))
        return out

    def clearance(self, p: Array, cap: float | None = None) -> Array:
        """Minimum clearance over obstacles for robots at p (M, 2) -> (M,); inf with no obstacles.
        With `cap`, min(clearance, cap), exact below the cap (obstacles whose bounding box is no
        nearer than the cap are not measured)."""
        obs, poly, _ = self.kernel_arrays
        out: Array = kernels.clearances(_points(p), obs, poly, math.inf if cap is None else float(cap))
        return out


def _points(p: Array) -> Array:
    return arg(np.asarray(p, dtype=float).reshape(-1, 2))


def sq_norm(a: Array) -> Array:
    """Squared norms over the last axis of length 2 (per coordinate: numpy reduces a length-2 axis slowly)."""
    return a[..., 0] * a[..., 0] + a[..., 1] * a[..., 1]


# --- FCL reference ----------------------------------------------------------------------------------


def _rotz(yaw: float) -> Array:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@functools.lru_cache(maxsize=1 << 15)
def _fcl_object(b: Box) -> fcl.CollisionObject:
    """A box's FCL object (never moved once made: every FclWorld that holds the box shares it)."""
    return fcl.CollisionObject(fcl.Box(*b.size), fcl.Transform(_rotz(b.yaw), np.array(b.center, dtype=float)))


@functools.lru_cache(maxsize=1 << 15)
def _aabb(b: Box) -> tuple[float, ...]:
    """A box's 3-D bounding box (lo x, y, z, hi x, y, z), grown by 1e-9 m: the broadphase's."""
    c, grow = b.corners_xy(), 1e-9
    lo, hi = c.min(axis=0), c.max(axis=0)
    z0, z1 = b.center[2] - b.size[2] / 2, b.center[2] + b.size[2] / 2
    return (lo[0] - grow, lo[1] - grow, z0 - grow, hi[0] + grow, hi[1] + grow, z1 + grow)


def warm_box(b: Box, robot: Robot) -> None:
    """Make a box's rows for a World and its FCL objects now (cached: a World or FclWorld built
    with it later finds them made)."""
    _footprint_rows(b, robot.size[0] / 2, robot.size[1] / 2, robot.size[2])
    _fcl_object(b)
    _aabb(b)


class FclWorld:
    """FCL mirror of a World: the reference for collision and distance (eq. 2)."""

    def __init__(self, world: World) -> None:
        self.world = world
        self._obs = [_fcl_object(b) for b in world.obstacles]
        self._robot_geom = fcl.Box(*world.robot.size)
        # the obstacles' 3-D bounding boxes (lo (K, 3), hi (K, 3)), slightly grown: the broadphase
        rows = np.array([_aabb(b) for b in world.obstacles]).reshape(-1, 6)
        self._aabb = (rows[:, :3], rows[:, 3:])
        self._manager = fcl.DynamicAABBTreeCollisionManager()
        if self._obs:
            self._manager.registerObjects(self._obs)
            self._manager.setup()

    def _robot(self, p: Array) -> fcl.CollisionObject:
        z = self.world.robot.size[2] / 2
        return fcl.CollisionObject(self._robot_geom, fcl.Transform(np.eye(3), np.array([p[0], p[1], z], dtype=float)))

    def first_collision(self, teams: list[Array] | Array) -> tuple[int, int] | None:
        """(team index, robot index) of the first robot box intersecting an obstacle box, for teams
        of robot positions (N, 2) each (a list, or one (T, N, 2) array), or None. A broadphase
        first, as FCL's own: only a robot whose box's bounding box meets an obstacle's (3-D, closed)
        can intersect it, and only those are given to FCL, in order."""
        if not self._obs or not len(teams):
            return None
        if isinstance(teams, np.ndarray) and teams.ndim == 3:
            counts = [teams.shape[1]] * teams.shape[0]
            pts = np.asarray(teams, dtype=float).reshape(-1, 2)
        else:
            counts = [len(t) for t in teams]
            pts = np.concatenate([np.asarray(t, dtype=float).reshape(-1, 2) for t in teams])
        sx, sy, sz = self.world.robot.size
        lo, hi = self._aabb
        rz0, rz1 = 0.0, sz
        z_meet = (lo[:, 2] <= rz1) & (hi[:, 2] >= rz0)  # (K,)
        meet = np.zeros(pts.shape[0], dtype=bool)
        for k in np.nonzero(z_meet)[0].tolist():
            meet |= (
                (pts[:, 0] - sx / 2 <= hi[k, 0])
                & (pts[:, 0] + sx / 2 >= lo[k, 0])
                & (pts[:, 1] - sy / 2 <= hi[k, 1])
                & (pts[:, 1] + sy / 2 >= lo[k, 1])
            )
        starts = np.cumsum([0, *counts])
        for q in np.nonzero(meet)[0].tolist():
            if self.collides(pts[q]):
                t = int(np.searchsorted(starts, q, side="right")) - 1
                return t, q - int(starts[t])
        return None

    def robots_in(self, boxes: list[Box], pts: Array) -> dict[str, list[int]]:
        """For each of these boxes (obstacles of this world) the robots at pts (N, 2) whose boxes
        intersect it (FCL, after a bounding-box test of every pair at once); boxes no robot meets
        are absent."""
        if not boxes or len(pts) == 0:
            return {}
        sx, sy, sz = self.world.robot.size
        ab = np.array([_aabb(b) for b in boxes])  # (K, 6)
        p = np.asarray(pts, dtype=float)
        meet = (
            (p[None, :, 0] - sx / 2 <= ab[:, None, 3])
            & (p[None, :, 0] + sx / 2 >= ab[:, None, 0])
            & (p[None, :, 1] - sy / 2 <= ab[:, None, 4])
            & (p[None, :, 1] + sy / 2 >= ab[:, None, 1])
            & (ab[:, None, 2] <= sz)
            & (ab[:, None, 5] >= 0.0)
        )
        out: dict[str, list[int]] = {}
        for k, i in zip(*np.nonzero(meet), strict=True):
            req, res = fcl.CollisionRequest(), fcl.CollisionResult()
            if fcl.collide(_fcl_object(boxes[k]), self._robot(p[i]), req, res):
                out.setdefault(boxes[k].id, []).append(int(i))
        return out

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
