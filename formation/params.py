"""Parameter sets of the method: safety radii, cost weights, robot footprint and controller gains."""

from __future__ import annotations

import math
from dataclasses import dataclass

# Sizes beyond which a team or a planning grid is refused with an error instead of exhausting memory
# (a scenario, a plan request on the wire). The wire format carries at most MAX_AGENTS agents.
MAX_AGENTS = 1000
SEED_MAX = 2**32 - 1  # RRT*'s seed travels as an unsigned 32-bit integer (PlanRequest.seed)
MAX_GRID_CELLS = 4_000_000  # cells of the A* grid (the heuristic's Dijkstra spans the whole world)


def check_grid(bounds: tuple[tuple[float, float], tuple[float, float]], resolution: float, what: str = "grid") -> None:
    """ValueError when a planning grid at `resolution` over these bounds has more than MAX_GRID_CELLS cells."""
    (x0, y0), (x1, y1) = bounds
    cells = ((x1 - x0) / resolution) * ((y1 - y0) / resolution)
    if cells > MAX_GRID_CELLS:
        raise ValueError(f"{resolution} m gives a {cells:,.0f}-cell {what} over these bounds; the limit is {MAX_GRID_CELLS:,} cells")


def _require(cond: bool, what: str) -> None:
    if not cond:
        raise ValueError(what)


@dataclass(frozen=True)
class Robot:
    """A robot is an axis-aligned box on the ground (the paper: 0.435 x 0.456 x 0.32 m)."""

    size: tuple[float, float, float] = (0.435, 0.456, 0.32)

    def __post_init__(self) -> None:
        _require(len(self.size) == 3, f"robot size must have 3 entries, got {len(self.size)}")
        for v in self.size:
            _require(math.isfinite(v) and v > 0, f"robot size entries must be finite and > 0, got {self.size}")

    @property
    def diagonal(self) -> float:
        """Footprint diagonal (m): two equal axis-aligned boxes whose centres are this far apart never overlap."""
        return math.hypot(self.size[0], self.size[1])


@dataclass(frozen=True)
class Safety:
    """The paper's safety parameters (m). Requires d_c > d_s >= 2 r_c and o_s > 0."""

    r_c: float = 0.25
    d_s: float = 0.5
    d_c: float = 1.0
    r_s: float = 20.0
    o_s: float = 30.0

    def __post_init__(self) -> None:
        for name in ("r_c", "d_s", "d_c", "r_s", "o_s"):
            v = getattr(self, name)
            _require(math.isfinite(v) and v > 0, f"safety.{name} must be finite and > 0, got {v}")
        _require(self.d_c > self.d_s, f"safety needs d_c > d_s, got d_c={self.d_c} d_s={self.d_s}")
        _require(self.d_s >= 2 * self.r_c, f"safety needs d_s >= 2 r_c, got d_s={self.d_s} r_c={self.r_c}")
        _require(self.r_s > self.d_c, f"safety needs r_s > d_c, got r_s={self.r_s} d_c={self.d_c}")

    def pair_min(self, robot: Robot) -> float:
        """Effective minimum centre distance between two robots.

        Decision (METHOD gap): the paper's d_s = 0.5 m is smaller than the diagonal of its own robot
        boxes (0.630 m), so two robots 0.5 m apart diagonally would overlap. We use
        max(d_s, footprint diagonal), which makes "pair >= d_s" imply "boxes disjoint".
        """
        return max(self.d_s, robot.diagonal)


@dataclass(frozen=True)
class Weights:
    """Edge cost c = length * L + formation * g_f + obstacle * g_o + switch * [shape changed]."""

    formation: float = 0.88  # lambda_1
    obstacle: float = 0.33  # lambda_2
    switch: float = 0.5
    length: float = 1.0

    def __post_init__(self) -> None:
        for name in ("formation", "obstacle", "switch", "length"):
            v = getattr(self, name)
            _require(math.isfinite(v) and v >= 0, f"weights.{name} must be finite and >= 0, got {v}")
        _require(self.length > 0, "weights.length must be > 0 (it keeps the heuristic admissible)")


@dataclass(frozen=True)
class ControlParams:
    """Gains of the barrier-function follower law u_i = -k grad_i V (METHOD.md)."""

    k: float = 1.0  # overall gain
    k_f: float = 4.0  # leader-follower formation edges (1/s)
    k_n: float = 1.0  # follower-follower formation edges, divided by N-1
    k_c: float = 1.0  # inter-agent collision barrier
    k_m: float = 1.0  # connectivity barrier
    k_o: float = 1.0  # obstacle barrier
    v_max: float = 1.0  # follower speed limit (m/s)
    v_leader: float = 0.8  # leader speed used when predicting an edge (m/s), < v_max so followers keep up
    dt: float = 0.1  # control period (s)
    r_a_frac: float = 0.9  # connectivity barrier becomes active at r_a = r_a_frac * r_s
    max_backoff: int = 4  # halvings of a trial step before the agent holds still
    settle_tol: float = 0.05  # slot error (m) at which a prediction counts as settled
    settle_steps: int = 60  # extra steps allowed for settling after the leader stops
    stall_tol: float = 0.75  # slot error (m) after settling beyond which an edge is blocked
    mode: str = "barrier"  # "barrier": the gradient law; "cbf": nominal tracking + CBF-QP safety filter
    cbf_gamma: float = 5.0  # class-K gain of the CBF constraints (mode "cbf")

    def __post_init__(self) -> None:
        for name in ("k", "k_f", "v_max", "v_leader", "dt", "settle_tol", "stall_tol"):
            v = getattr(self, name)
            _require(math.isfinite(v) and v > 0, f"control.{name} must be finite and > 0, got {v}")
        for name in ("k_n", "k_c", "k_m", "k_o"):
            v = getattr(self, name)
            _require(math.isfinite(v) and v >= 0, f"control.{name} must be finite and >= 0, got {v}")
        _require(0 < self.r_a_frac < 1, f"control.r_a_frac must be in (0, 1), got {self.r_a_frac}")
        _require(self.mode in ("barrier", "cbf"), f"control.mode must be 'barrier' or 'cbf', got {self.mode!r}")
        _require(math.isfinite(self.cbf_gamma) and self.cbf_gamma > 0, f"control.cbf_gamma must be > 0, got {self.cbf_gamma}")
        _require(self.v_leader <= self.v_max, "control.v_leader must not exceed control.v_max")
        _require(self.max_backoff >= 0 and self.settle_steps >= 0, "control step counts must be >= 0")

    @property
    def step_max(self) -> float:
        """Longest distance (m) any robot moves in one control step."""
        return self.v_max * self.dt


@dataclass(frozen=True)
class Clearances:
    """Obstacle barrier thresholds on box-to-obstacle clearance (m).

    Decision (METHOD gap): the paper gives no obstacle thresholds. The barrier acts on the exact
    clearance between the robot box and an obstacle box. Safe threshold c_s = half a control step
    (+1 mm), so a straight step between two safe points cannot touch a convex obstacle (distance to
    a convex set is convex along a segment); activation c_c = c_s + (d_c - d_s) / 2 (a robot and an
    obstacle share the band that two robots split).
    """

    c_s: float
    c_c: float

    @staticmethod
    def of(safety: Safety, control: ControlParams) -> Clearances:
        c_s = 0.5 * control.step_max + 1e-3
        return Clearances(c_s=c_s, c_c=c_s + 0.5 * (safety.d_c - safety.d_s))
