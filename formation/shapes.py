"""Formation shapes: leader-relative slot offsets, validity (paper's three conditions + d_c), scale beta."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
from numpy.typing import NDArray

from formation.params import Robot, Safety

Array = NDArray[np.float64]


def shape_key(name: str, scale: float) -> tuple[str, float]:
    """What tells formations apart (a stretch of a plan is one): the shape and its scale, rounded so
    that scales differing by arithmetic only are one."""
    return name, round(scale, 6)


@dataclass(frozen=True, eq=False)
class Formation:
    """A formation f: offsets[i] is agent i's slot relative to the leader (agent 0, offsets[0] = 0).

    `scale` records the factor applied to the library shape `name` (1 = as designed); the clutter
    bias explores scaled copies.
    """

    name: str
    offsets: Array = field(repr=False)
    scale: float = 1.0

    def __post_init__(self) -> None:
        off = np.asarray(self.offsets, dtype=float)
        if off.ndim != 2 or off.shape[1] != 2 or off.shape[0] < 1:
            raise ValueError(f"formation {self.name!r}: offsets must have shape (N, 2), got {off.shape}")
        if not np.all(np.isfinite(off)):
            raise ValueError(f"formation {self.name!r}: offsets must be finite")
        off = off - off[0]  # leader-relative
        off.setflags(write=False)
        object.__setattr__(self, "offsets", off)

    @property
    def n(self) -> int:
        return int(self.offsets.shape[0])

    @property
    def key(self) -> tuple[str, float]:
        return shape_key(self.name, self.scale)

    @cached_property
    def beta(self) -> float:
        """Scale beta of eq. (1); see `rms_radius` (computed once: the offsets are read-only)."""
        return rms_radius(self.offsets)

    def scaled(self, s: float) -> Formation:
        """The same shape with every offset multiplied by s (scale is cumulative)."""
        if not (math.isfinite(s) and s > 0):
            raise ValueError(f"scale factor must be finite and > 0, got {s}")
        return Formation(self.name, self.offsets * s, self.scale * s)

    def min_pair_distance(self) -> float:
        """Closest pair (m); inf for a one-agent formation (the leader-only baseline)."""
        if self.n < 2:
            return math.inf
        return float(np.min(_pair_distances(self.offsets)[np.triu_indices(self.n, 1)]))

    def max_pair_distance(self) -> float:
        return float(np.max(_pair_distances(self.offsets)))


def rms_radius(offsets: Array) -> float:
    """Scale beta of eq. (1): RMS radius sqrt(mean_i ||tau_i - mean tau||^2) of offsets (N, 2)
    (translation-invariant, unlike a flat np.std)."""
    c = offsets - offsets.mean(axis=0)
    return float(math.sqrt(float(np.mean(np.sum(c * c, axis=1)))))


def _pair_distances(p: Array) -> Array:
    d = p[:, None, :] - p[None, :, :]
    return np.sqrt(np.sum(d * d, axis=-1))


def validate(f: Formation, safety: Safety, robot: Robot | None = None) -> None:
    """Raise ValueError naming the failing pair and condition unless f is a valid formation.

    Conditions (paper, Sec. II-A, with METHOD.md's tightening):
      1. every pair distinct, and ||tau_ij|| >= d_c at scale 1 (barriers inactive at equilibrium;
         Model requires d_c above the pair safety distance, so such pairs are also safe);
         a scaled copy (scale < 1) only needs ||tau_ij|| > the pair safety distance;
      2. every edge inside the proximity graph: ||tau_ij|| < r_s (E_f is the complete graph);
      3. r_s - ||tau_ij|| > d_s + ||tau_ij||.
    """
    d = _pair_distances(f.offsets)
    pair_min = safety.pair_min(robot) if robot is not None else safety.d_s
    scaled = f.scale < 1.0 - 1e-9
    for i in range(f.n):
        for j in range(i + 1, f.n):
            dij = float(d[i, j])
            if dij <= 1e-9:
                raise ValueError(f"formation {f.name!r}: agents {i} and {j} share a slot (condition 1: d_ij > 0)")
            if scaled:
                if dij <= pair_min:
                    raise ValueError(
                        f"formation {f.name!r} at scale {f.scale:.3g}: agents {i} and {j} are {dij:.3f} m apart,"
                        f" not more than the safety distance {pair_min:.3f} m (condition 1 for scaled copies)"
                    )
            elif dij < safety.d_c - 1e-9:
                raise ValueError(
                    f"formation {f.name!r}: agents {i} and {j} are {dij:.3f} m apart, closer than d_c ="
                    f" {safety.d_c} m (condition 1: barriers must be inactive at the formation's equilibrium)"
                )
            if dij >= safety.r_s:
                raise ValueError(
                    f"formation {f.name!r}: agents {i} and {j} are {dij:.3f} m apart, not inside the"
                    f" proximity radius r_s = {safety.r_s} m (condition 2: E_f within E)"
                )
            if not safety.r_s - dij > safety.d_s + dij:
                raise ValueError(
                    f"formation {f.name!r}: agents {i} and {j} are {dij:.3f} m apart; condition 3 needs"
                    f" r_s - d_ij > d_s + d_ij, i.e. d_ij < {(safety.r_s - safety.d_s) / 2:.3f} m"
                )


def scales_for(f: Formation, safety: Safety, robot: Robot, min_scale: float, count: int) -> list[float]:
    """Up to `count` scale factors in [min_scale, 1] (1 first) keeping every pair > the pair safety distance."""
    if f.n < 2:
        return [1.0]
    lo = max(min_scale, safety.pair_min(robot) / f.min_pair_distance() + 1e-6)
    if lo >= 1.0 or count <= 1:
        return [1.0]
    return [float(s) for s in np.linspace(1.0, lo, count)]


# --- the shape library -------------------------------------------------------------------------------


def _finish(name: str, pts: Array, spacing: float, yaw: float) -> Formation:
    """Normalise min pair distance to `spacing`, rotate by yaw, put the leader at the front slot."""
    pts = np.asarray(pts, dtype=float)
    pts = pts - pts.mean(axis=0)
    m = float(np.min(_pair_distances(pts)[np.triu_indices(len(pts), 1)]))
    pts = pts * (spacing / m)
    # leader: front-most (max x), then nearest the centre line, then upper
    order = sorted(range(len(pts)), key=lambda i: (-round(pts[i, 0], 9), round(abs(pts[i, 1]), 9), -pts[i, 1]))
    leader = order[0]
    rest = sorted((i for i in range(len(pts)) if i != leader), key=lambda i: (-round(pts[i, 0], 9), -pts[i, 1]))
    pts = pts[[leader, *rest]]
    c, s = math.cos(yaw), math.sin(yaw)
    pts = pts @ np.array([[c, s], [-s, c]])
    return Formation(name, pts)


def _circle(n: int) -> Array:
    a = 2 * np.pi * np.arange(n) / n
    return np.stack([np.cos(a), np.sin(a)], axis=1)


def _rectangle(n: int) -> Array:
    cols = math.ceil(n / 2)
    return np.array([[-(k // 2), 0.5 - (k % 2)] for k in range(n)], dtype=float) if cols else np.zeros((0, 2))


def _grid(n: int) -> Array:
    rows = math.ceil(math.sqrt(n))
    return np.array([[-(k // rows), (k % rows) - (rows - 1) / 2] for k in range(n)], dtype=float)


def _square(n: int) -> Array:
    corners = np.array([[1, 1], [-1, -1], [1, -1], [-1, 1]], dtype=float)
    if n <= 4:
        return corners[:n] * 0.5
    extra = [0, 0, 0, 0]
    for k in range(n - 4):
        extra[(0, 2, 1, 3)[k % 4]] += 1
    m = max(extra) + 1
    side = float(m)
    h = side / 2
    pts = [[h, h], [-h, h], [-h, -h], [h, -h]]
    sides = [((h, -h), (h, h)), ((h, h), (-h, h)), ((-h, h), (-h, -h)), ((-h, -h), (h, -h))]
    for (a, b), e in zip(sides, extra, strict=True):
        for q in range(1, e + 1):
            t = q / (e + 1)
            pts.append([a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1])])
    return np.array(pts, dtype=float)


def _star(n: int) -> Array:
    if n <= 3:
        return _circle(n)
    a = 2 * np.pi * np.arange(n) / n
    r = np.where(np.arange(n) % 2 == 0, 1.0, 0.5)
    return np.stack([r * np.cos(a), r * np.sin(a)], axis=1)


def _hexagon(n: int) -> Array:
    pts = []
    k = math.ceil(math.sqrt(n)) + 1
    for i in range(-k, k + 1):
        for j in range(-k, k + 1):
            pts.append((i + 0.5 * j, j * math.sqrt(3) / 2))
    pts.sort(key=lambda p: (round(math.hypot(*p), 9), round(math.atan2(p[1], p[0]), 9)))
    return np.array(pts[:n], dtype=float)


def _line(n: int) -> Array:
    return np.array([[0.0, (n - 1) / 2 - k] for k in range(n)])


def _column(n: int) -> Array:
    return np.array([[-float(k), 0.0] for k in range(n)])


def _wedge(n: int) -> Array:
    pts = [[0.0, 0.0]]
    for k in range(1, n):
        r = (k + 1) // 2
        pts.append([-float(r), float(r if k % 2 else -r)])
    return np.array(pts)


SHAPES: dict[str, Callable[[int], Array]] = {
    "circle": _circle,
    "rectangle": _rectangle,
    "square": _square,
    "grid": _grid,
    "star": _star,
    "hexagon": _hexagon,
    "line": _line,
    "column": _column,
    "wedge": _wedge,
}


def make(shape: str, n: int, spacing: float = 1.0, yaw: float = 0.0, name: str | None = None) -> Formation:
    """Build a library shape for n >= 2 agents whose closest pair is `spacing` m apart.

    Shapes: circle, rectangle (two rows along the travel direction +x), square (on a square's
    perimeter), grid (filled, near-square), star, hexagon (compact hexagonal packing), line (abreast,
    across +x), column (single file along +x), wedge. `yaw` rotates the shape (rad).
    """
    if shape not in SHAPES:
        raise ValueError(f"unknown formation shape {shape!r}; known: {', '.join(sorted(SHAPES))}")
    if not isinstance(n, int) or n < 2:
        raise ValueError(f"a formation needs n >= 2 agents, got {n!r}")
    if not (math.isfinite(spacing) and spacing > 0):
        raise ValueError(f"formation spacing must be finite and > 0, got {spacing}")
    return _finish(name or shape, SHAPES[shape](n), spacing, yaw)


def from_offsets(name: str, offsets: Array | list[list[float]]) -> Formation:
    """An explicit formation: offsets (N, 2) in agent order; made leader-relative."""
    return Formation(name, np.asarray(offsets, dtype=float))


# one colour per library shape (RGB), shared by the figures and every process's recording
SHAPE_COLORS: dict[str, tuple[int, int, int]] = {
    "circle": (31, 119, 180),
    "rectangle": (44, 160, 44),
    "square": (148, 103, 189),
    "grid": (140, 86, 75),
    "star": (227, 119, 194),
    "hexagon": (188, 189, 34),
    "line": (23, 190, 207),
    "column": (255, 127, 14),
    "wedge": (230, 180, 0),  # not the red of the leader in the figures
}
_FALLBACK = [(127, 127, 127), (174, 199, 232), (255, 187, 120), (152, 223, 138)]


def shape_color(name: str) -> tuple[int, int, int]:
    """A library shape's colour; any other name one of a few others, the same for the same name."""
    if name in SHAPE_COLORS:
        return SHAPE_COLORS[name]
    return _FALLBACK[sum(map(ord, name)) % len(_FALLBACK)]
