"""The numpy robot-box clearance (Minkowski polygons) of commit 0469354, frozen as the compiled
kernels' oracle (tests only)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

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
    _dz2: Array = field(init=False, repr=False)  # (K,) its square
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
        dz2 = dz * dz
        dz2.setflags(write=False)
        object.__setattr__(self, "_dz2", dz2)

    @property
    def n_obstacles(self) -> int:
        return len(self.obstacles)

    def in_bounds(self, p: Array) -> NDArray[np.bool_]:
        """Whole robot footprint inside the bounds, for points (..., 2)."""
        p = np.asarray(p)
        return np.all((p >= self._in_lo) & (p <= self._in_hi), axis=-1)

    def centre_box(self) -> tuple[tuple[float, float], tuple[float, float]]:
        """The box of robot centres whose footprint is inside the bounds: ((x0, y0), (x1, y1))."""
        lo, hi = self._in_lo.tolist(), self._in_hi.tolist()
        return (lo[0], lo[1]), (hi[0], hi[1])

    def all_inside(self, p: Array, margin: float) -> bool:
        """Is every robot footprint at points p (..., 2) at least `margin` inside the bounds?"""
        return bool(((p >= self._in_lo + margin) & (p <= self._in_hi - margin)).all())

    def clearances(
        self, p: Array, grad: bool = True, only: NDArray[np.intp] | None = None, cap: float | Array | None = None
    ) -> tuple[Array, Array]:
        """Per-obstacle clearance of robot boxes at points p (M, 2) and its gradient.

        Returns (d (M, K), grad (M, K, 2)) for all obstacles, or for the indices `only` in that
        order: d < 0 means penetration (its depth in the plane); grad is the unit direction that
        increases d fastest (zeros when grad=False). With `cap`, only (point, obstacle) pairs whose
        bounding boxes are closer than cap are evaluated; the others get d = inf (so d is exact
        wherever it is below cap); cap may also be one value per point (M,). Axis-aligned obstacles
        take a closed form (the Minkowski sum is a box); rotated ones the convex-polygon distance.
        """
        p = np.asarray(p, dtype=float).reshape(-1, 2)
        sel = self._all if only is None else only
        m, k = p.shape[0], sel.size
        d = np.full((m, k), np.inf)
        g = np.zeros((m, k, 2))
        mi, ci = self._candidates(p, sel, cap)
        if mi.size:
            dd, gg = self.measure(p[mi], sel[ci], grad)
            d[mi, ci] = dd
            if grad:
                g[mi, ci] = gg
        return d, g

    def nearest_obstacle(self, p: Array) -> Box:
        """The obstacle nearest to (or deepest into) a robot at p (2,); the world has obstacles."""
        d, _ = self.clearances(np.asarray(p, dtype=float).reshape(1, 2), grad=False)
        return self.obstacles[int(np.argmin(d[0]))]

    def near(self, p: Array, cap: float, grad: bool = False) -> tuple[NDArray[np.intp], Array, Array]:
        """The (point, obstacle) pairs whose bounding boxes are closer than cap, for points p (M, 2):
        point indices (ascending), clearances and gradients (zeros when grad=False). Every clearance
        below cap is among them."""
        p = np.asarray(p, dtype=float).reshape(-1, 2)
        mi, ci = self._candidates(p, self._all, cap)
        d, g = self.measure(p[mi], ci, grad)
        return mi, d, g

    def _candidates(self, p: Array, sel: NDArray[np.intp], cap: float | Array | None) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
        """(point index, index into sel) of the pairs to measure: all, or with `cap` those whose
        bounding boxes are closer than cap (the team's box first, then, if many, each point's)."""
        m, k = p.shape[0], sel.size
        cols = np.arange(k)
        if k == 0 or m == 0:
            return cols[:0], cols[:0]
        if cap is not None:
            lo, hi = p.min(axis=0), p.max(axis=0)
            mlo, mhi = (self._mlo, self._mhi) if sel is self._all else (self._mlo[sel], self._mhi[sel])
            gap = np.maximum(np.maximum(mlo - hi, lo - mhi), 0.0)
            top = float(cap) if isinstance(cap, float) else float(np.max(cap))
            near = sq_norm(gap) + (self._dz2 if sel is self._all else self._dz2[sel]) if self._any_dz else sq_norm(gap)
            cols = cols[near < top * top]
            if not cols.size:
                return cols, cols
            if m * cols.size > 64:
                c2 = np.asarray(cap, dtype=float)[:, None] ** 2 if np.ndim(cap) else float(cap) ** 2
                mi, cj = np.nonzero(self._box_gap2(p, sel[cols]) < c2)
                return mi, cols[cj]
        grid = np.broadcast_to(cols, (m, cols.size))
        return np.repeat(np.arange(m), cols.size), grid.reshape(-1)

    def closer_than(self, p: Array, c: float) -> NDArray[np.bool_]:
        """Where a robot box at p (M, 2) has a clearance below c (c < 0: penetrates some obstacle by
        more than -c), for many points: obstacle by obstacle, only the points within c of its
        Minkowski bounding box are measured (the clearance is at least the distance to it, and at
        least the vertical gap)."""
        p = np.asarray(p, dtype=float).reshape(-1, 2)
        out = np.zeros(p.shape[0], dtype=bool)
        for k in range(self.n_obstacles):
            if self._dz[k] > 0 and self._dz[k] >= c:
                continue  # above or below the robots: clearance >= the vertical gap >= c
            lo, hi = self._mlo[k] - c, self._mhi[k] + c
            inside = np.nonzero((p[:, 0] > lo[0]) & (p[:, 0] < hi[0]) & (p[:, 1] > lo[1]) & (p[:, 1] < hi[1]) & ~out)[0]
            if inside.size:
                d, _ = self.measure(p[inside], np.full(inside.size, k), grad=False)
                out[inside[d < c]] = True
        return out

    def boxes_clear(self, lo: Array, hi: Array, margin: float) -> NDArray[np.bool_]:
        """For axis-aligned regions [lo, hi] (M, 2) of robot centres: True where every robot in the
        region is certainly more than `margin` from every obstacle (the region's distance to each
        obstacle's bounding box, with the vertical gap, bounds the clearance from below); False
        means not certain. Bounds are not considered."""
        if not self.n_obstacles:
            return np.ones(lo.shape[0], dtype=bool)
        gap = np.maximum(np.maximum(self._mlo[None] - hi[:, None], lo[:, None] - self._mhi[None]), 0.0)  # (M, K, 2)
        d2 = sq_norm(gap) + self._dz2 if self._any_dz else sq_norm(gap)
        out: NDArray[np.bool_] = d2.min(axis=1) > margin * margin
        return out

    def _box_gap2(self, p: Array, ob: NDArray[np.intp]) -> Array:
        """Squared distance (M, len(ob)) from points p (M, 2) to the obstacles' bounding boxes (of the
        Minkowski polygons), with the vertical gap: a lower bound of each clearance squared."""
        gap = np.maximum(np.maximum(self._mlo[ob] - p[:, None], p[:, None] - self._mhi[ob]), 0.0)
        return sq_norm(gap) + self._dz2[ob] if self._any_dz else sq_norm(gap)

    def measure(self, pts: Array, ob: NDArray[np.intp], grad: bool = True) -> tuple[Array, Array]:
        """Clearance (Q,) and gradient (Q, 2) (zeros when grad=False) of points pts (Q, 2) against
        obstacles ob (Q,), pair by pair."""
        d = np.empty(ob.size)
        g = np.zeros((ob.size, 2))
        if not ob.size:
            return d, g
        kind = self._is_aabb[ob]
        for want_aabb in (True, False):
            keep = kind == want_aabb
            if keep.all():
                dd, gg = self._sd(pts, ob, want_aabb, grad)
                return dd, (gg if grad else g)
            if keep.any():
                dd, gg = self._sd(pts[keep], ob[keep], want_aabb, grad)
                d[keep] = dd
                if grad:
                    g[keep] = gg
        return d, g

    def _sd(self, pts: Array, ob: NDArray[np.intp], aabb: bool, grad: bool) -> tuple[Array, Array]:
        """Clearance and gradient of points pts (Q, 2) against obstacles ob (Q,), pair by pair, all
        of one kind (axis-aligned or polygon)."""
        if aabb:
            rel = pts - self._c[ob]
            q = np.abs(rel) - self._h[ob]
            qp = np.maximum(q, 0.0)
            out = np.sqrt(sq_norm(qp))
            d = out + np.minimum(np.maximum(q[..., 0], q[..., 1]), 0.0)
            g = np.zeros(())
            if grad:
                sgn = np.where(rel >= 0, 1.0, -1.0)
                g_out = sgn * qp / np.where(out > 0, out, 1.0)[..., None]  # no 0/0: out = 0 divides by 1
                g_in = sgn * np.where((q[..., 0] >= q[..., 1])[..., None], _E_X, _E_Y)
                g = np.where((out > 0)[..., None], g_out, g_in)
        else:
            d, g = _polygon_sd(pts, ob, self, grad)
        if self._any_dz:
            dz = self._dz[ob]
            d3 = np.sqrt(np.maximum(d, 0.0) ** 2 + dz * dz)
            if grad:
                scale = np.where(d3 > 0, np.maximum(d, 0.0) / np.where(d3 > 0, d3, 1.0), 0.0)
                g = np.where((dz > 0)[..., None], g * scale[..., None], g)
            d = np.where(dz > 0, d3, d)
        return d, g

    def clearance(self, p: Array, only: NDArray[np.intp] | None = None, cap: float | None = None) -> Array:
        """Minimum clearance over obstacles (or the indices `only`) for robots at p (M, 2) -> (M,);
        inf with no obstacles. With `cap`, the result is min(clearance, cap), computed from the
        (point, obstacle) pairs within cap only (exact below the cap)."""
        p = np.asarray(p, dtype=float).reshape(-1, 2)
        if cap is None and only is None and self.n_obstacles > 2 and p.shape[0] * self.n_obstacles > 512:
            # exact, from the pairs that can hold the minimum: a point's clearance to an obstacle is at
            # least the distance to the obstacle's bounding box, so after measuring the nearest box's
            # obstacle exactly (u), only obstacles whose box is nearer than u need measuring
            u = self.measure(p, np.argmin(self._box_gap2(p, self._all), axis=1), False)[0]
            d, _ = self.clearances(p, grad=False, cap=np.maximum(u, 0.0) + 1e-9)
            return d.min(axis=1)
        d, _ = self.clearances(p, grad=False, only=only, cap=cap)
        out = d.min(axis=1) if d.shape[1] else np.full(d.shape[0], np.inf)
        return out if cap is None else np.minimum(out, cap)


_E_X, _E_Y = np.array([1.0, 0.0]), np.array([0.0, 1.0])


def _dot(a: Array, b: Array) -> Array:
    """Dot products over the last axis of length 2 (per coordinate: numpy reduces a length-2 axis slowly)."""
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1]


def sq_norm(a: Array) -> Array:
    """Squared norms over the last axis of length 2 (per coordinate, like `_dot`)."""
    return a[..., 0] * a[..., 0] + a[..., 1] * a[..., 1]


def _polygon_sd(pts: Array, ob: NDArray[np.intp], w: World, grad: bool) -> tuple[Array, Array]:
    """Signed distance and gradient from points pts (Q, 2) to the Minkowski polygons of obstacles
    ob (Q,), pair by pair."""
    verts, edges = w._verts[ob], w._edges[ob]  # (Q, V, 2)
    rel = pts[:, None, :] - verts
    t = np.clip(_dot(rel, edges) * w._inv_len2[ob], 0.0, 1.0)
    diff = rel - t[..., None] * edges
    dist2 = sq_norm(diff)
    q = np.arange(ob.size)
    j = np.argmin(dist2, axis=1)  # nearest edge
    d_out = np.sqrt(dist2[q, j])
    normals = w._normals[ob]
    sd_edges = _dot(normals, pts[:, None, :]) - w._offs[ob]
    e = np.argmax(sd_edges, axis=1)  # edge of the least penetration
    sd_max = sd_edges[q, e]
    inside = sd_max <= 0.0
    d = np.where(inside, sd_max, d_out)
    g = np.zeros(())
    if grad:
        g_out = diff[q, j] / np.where(d_out > 0, d_out, 1.0)[:, None]  # no 0/0: d_out = 0 divides by 1
        g = np.where(inside[:, None], normals[q, e], g_out)
    return d, g
