"""Executing a plan: the leader's path tracking with pacing, the agents' safe commands, and the
checks that decide when a plan must be replaced. Pure (no clock, no transport); the agent shells
call these with positions from world state.

The tracker mirrors the planner's edge model (formation.planning.prediction): the leader moves in a
straight line to the next waypoint while followers run the barrier law towards leader + that
waypoint's offsets; where the formation changes it waits at the waypoint until the followers have
settled, as the prediction does. Beyond the prediction, the leader paces itself by the followers'
error (each against its slot or its predicted place, whichever is nearer: slows down as they fall
behind, stops when they are far), so the team stays together under real latencies, and it passes
through waypoints where the formation stays the same.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from formation.control import Model
from formation.geometry import FclWorld, World
from formation.kernels import arg
from formation.kernels import controller as kernel
from formation.planning.cost_to_go import MOVES8, grid_dijkstra
from formation.team import REJOIN_DISTANCE_M, has_closed_in, robot_boxes

Array = NDArray[np.float64]


@dataclass(frozen=True)
class Pacing:
    """How the leader keeps the team together (m, s)."""

    slow_error: float = 0.3  # slot error at which the leader starts to slow down
    stop_error: float = 1.0  # slot error at which it stops and waits
    pass_error: float = 0.4  # may pass a waypoint without stopping when the formation does not change
    arrive_tol: float = 0.05  # leader within this of a waypoint counts as there
    settled_error: float = 0.15  # followers within this of their slots count as settled
    stall_s: float = 1.5  # no 1 % progress for this long while waiting counts as settled (if within stall_tol)
    stuck_s: float = 6.0  # waiting (at a waypoint or held on the way) this long without 1 % progress: stuck (replan)


@dataclass(frozen=True)
class TrackStep:
    """What the leader does this tick."""

    u: Array  # leader velocity (2,)
    waypoint: int  # index of the waypoint it is heading to (its offsets are the active slots)
    error: float  # max follower error (m), against its slot or its predicted place (Tracker.track_error)
    state: str  # "executing" | "waiting" | "reached" | "stuck"


class Tracker:
    """Leader path tracking over a reference: waypoints leader positions (W, 2), offsets (W, N, 2)."""

    def __init__(
        self,
        leader: Array,
        offsets: Array,
        model: Model,
        pacing: Pacing | None = None,
        start_index: int = 1,
        predicted: Array | None = None,
    ) -> None:
        """predicted (W, N, 2): where the plan's prediction has each robot at each waypoint, relative
        to the leader (row 0 zero). With it, a follower counts as on track when it is near its slot
        or near where the planner predicted it (a slot inside a wall mid-edge is never reached: the
        prediction has the follower blocked there and the leader going on, so the leader must not
        stop and wait for it)."""
        self.leader = np.asarray(leader, dtype=float).reshape(-1, 2)
        self.offsets = np.asarray(offsets, dtype=float)
        if self.offsets.ndim != 3 or self.offsets.shape[0] != self.leader.shape[0] or self.offsets.shape[2] != 2:
            raise ValueError(f"offsets must be (W, N, 2) for W = {self.leader.shape[0]} waypoints, got {self.offsets.shape}")
        self.predicted = None if predicted is None else np.asarray(predicted, dtype=float)
        if self.predicted is not None and self.predicted.shape != self.offsets.shape:
            raise ValueError(f"predicted must be shaped like offsets {self.offsets.shape}, got {self.predicted.shape}")
        self.model = model
        self.pacing = pacing or Pacing()
        self.index = min(start_index, len(self.leader) - 1)
        self._best = math.inf
        self._since = 0.0

    @property
    def tau(self) -> Array:
        """The active slots (N, 2)."""
        return self.offsets[self.index]

    def track_error(self, x: Array) -> float:
        """The largest follower error, each against its slot or its predicted place, whichever is nearer."""
        if x.shape[0] < 2:
            return 0.0
        d = np.linalg.norm(x[1:] - (x[0] + self.tau[1:]), axis=-1)
        if self.predicted is not None:
            d = np.minimum(d, np.linalg.norm(x[1:] - (x[0] + self.predicted[self.index, 1:]), axis=-1))
        return float(np.max(d))

    def _settle_at(self, i: int) -> bool:
        """Must the team settle at waypoint i? At the goal, and on both sides of a formation change:
        before it (the switch edge starts from a settled team, as predicted) and after it."""
        o = self.offsets
        if i == len(o) - 1:
            return True
        return not np.allclose(o[i], o[i + 1], atol=1e-6) or (i > 0 and not np.allclose(o[i], o[i - 1], atol=1e-6))

    def step(self, x: Array, dt: float) -> TrackStep:
        """Leader command for positions x (N, 2) (row 0 the leader) over a tick of dt seconds."""
        p = self.pacing
        last = len(self.leader) - 1
        while True:
            err = self.track_error(x)  # against the active waypoint, which changes as the index advances
            b = self.leader[self.index]
            dist = float(np.linalg.norm(b - x[0]))
            if dist > p.arrive_tol:
                break
            if not self._settle_at(self.index) and err <= p.pass_error:
                self.index += 1
                self._reset_wait()
                continue
            # waiting at the waypoint for the followers (as the prediction's settle phase)
            self._note_wait(err, dt)
            settled = err <= p.settled_error or (self._since >= p.stall_s and err <= self.model.control.stall_tol)
            if settled and self.index == last:
                return TrackStep(np.zeros(2), self.index, err, "reached")
            if settled:
                self.index += 1
                self._reset_wait()
                continue
            # stuck: no progress for stuck_s while still beyond stall_tol (slow followers that still
            # close in are waited for, however long that takes)
            state = "stuck" if self._since >= p.stuck_s else "waiting"
            return TrackStep(np.zeros(2), self.index, err, state)
        pace = float(np.clip((p.stop_error - err) / (p.stop_error - p.slow_error), 0.0, 1.0))
        if pace > 0.0:
            self._reset_wait()
        else:
            # held on the way by followers beyond stop_error: the same stuck rule as at a waypoint
            # (a follower pinned against an obstacle would otherwise hold the team for ever)
            self._note_wait(err, dt)
            if self._since >= p.stuck_s:
                return TrackStep(np.zeros(2), self.index, err, "stuck")
        v = min(self.model.control.v_leader * pace, dist / dt)
        u = (b - x[0]) / dist * v
        return TrackStep(u, self.index, err, "executing")

    def _note_wait(self, err: float, dt: float) -> None:
        """A tick of waiting: progress is a 1 % drop of the best error since the wait began."""
        if err < self._best * 0.99:
            self._best, self._since = err, 0.0
        else:
            self._since += dt

    def _reset_wait(self) -> None:
        self._best, self._since = math.inf, 0.0


def resume_index(leader: Array, offsets: Array, x_now: Array, x_planned: Array, pacing: Pacing, tol: float = 0.75) -> int | None:
    """Where the tracker starts on a plan (waypoints leader (W, 2), offsets (W, N, 2)) made for the
    team at x_planned (N, 2), when the team now stands at x_now (N, 2), or None: the plan is stale.

    A plan computed while the team kept going (a background replan) starts where the team was when
    it was asked for. If the leader has not moved (arrive_tol), the plan is from here: waypoint 1.
    Otherwise the team joins the plan at the waypoint nearest the leader on the first stretch of
    the plan within `tol` of it (the next one if the leader is past it and the formation does not
    change there), provided the followers are within stop_error of that waypoint's slots, or no
    farther from them than they were from the plan's first slots when it was asked for. Else the
    prediction behind the plan no longer describes the team (say, a plan that waits 10 m back for
    a joining follower while the team is already in the passage): None. A plan that does not begin
    within `tol` of where the leader was when it was asked for is stale too, whether or not the
    leader has moved (a planner's plan begins there; one that does not is not the team's)."""
    last = len(leader) - 1
    if float(np.linalg.norm(leader[0] - x_planned[0])) > tol:
        return None
    if float(np.linalg.norm(x_now[0] - x_planned[0])) <= pacing.arrive_tol:
        return min(1, last)
    near = np.linalg.norm(leader - x_now[0], axis=1) <= tol
    if not near.any():
        return None
    first = int(np.argmax(near))
    run = near[first:]
    end = first + (int(np.argmin(run)) if not run.all() else len(run))
    j = first + int(np.argmin(np.linalg.norm(leader[first:end] - x_now[0], axis=1)))
    if x_now.shape[0] > 1:
        err_now = float(np.max(np.linalg.norm(x_now[1:] - (x_now[0] + offsets[j, 1:]), axis=1)))
        err_asked = float(np.max(np.linalg.norm(x_planned[1:] - (x_planned[0] + offsets[0, 1:]), axis=1)))
        if err_now > max(pacing.stop_error, err_asked + pacing.arrive_tol):
            return None
    past = j < last and float(np.dot(x_now[0] - leader[j], leader[j + 1] - leader[j])) > 0
    if past and np.allclose(offsets[j], offsets[j + 1], atol=1e-6):
        j += 1  # already past it, and no switch there to settle for
    return min(max(1, j), last)


def safe_command(agent: int, u: Array, x: Array, model: Model, dt: float) -> Array:
    """agent's velocity u (2,) backed off (halving, up to control.max_backoff times, then zero) until
    its step over dt, the others held, breaks no barrier (pairs >= the pair safety distance,
    clearance >= c_s, inside the bounds — or at least does not make a violation worse): the
    controller's back-off (formation.kernels.controller.backoff) for one moving robot."""
    x = arg(x)
    vel = np.zeros_like(x)
    vel[agent] = u
    moving = np.zeros(x.shape[0], dtype=bool)
    moving[agent] = True
    out = np.empty_like(x)
    obs, poly, box = model.world.kernel_arrays
    kernel.safe_velocities(x, vel, moving, float(dt), obs, poly, box, model.kernel_params, out)
    return out[agent].copy()


def follower_command(agent: int, x: Array, tau: Array, model: Model, dt: float) -> Array:
    """The follower law for one agent made safe for a step of dt, as the planner predicts it: the
    team's law and the joint back-off of every follower with the leader held (one kernel,
    formation.kernels.controller.follower_command), this agent's row. x, tau (N, 2)."""
    if not 1 <= agent < x.shape[0]:
        raise ValueError(f"follower index must be in 1..{x.shape[0] - 1}, got {agent}")
    obs, poly, box = model.world.kernel_arrays
    ux, uy = kernel.follower_command(agent, arg(x), arg(tau), float(dt), obs, poly, box, model.kernel_params)
    return np.array([ux, uy])


def plan_conflict(
    leader: Array, offsets: Array, start: int, x_now: Array, world: World, model: Model, margin: float = 0.3, spacing: float = 0.1
) -> str | None:
    """Why the rest of a plan (waypoints start.., leader (W, 2), offsets (W, N, 2)) conflicts with the
    obstacles of `world` (the caller passes the added or changed ones), or None. Slots are sampled
    along every remaining leader segment (spacing m apart), from the team's current positions on, and
    must keep the barrier's activation clearance c_c plus `margin` (room for followers' lag)."""
    if world.n_obstacles == 0 or start >= len(leader):
        return None
    c_c = model.clear.c_c + margin
    pts = [x_now]
    prev = x_now[0]
    for i in range(start, len(leader)):
        seg = leader[i] - prev
        k = max(1, math.ceil(float(np.linalg.norm(seg)) / spacing))
        for j in range(1, k + 1):
            pts.append(prev + seg * (j / k) + offsets[i])
        prev = leader[i]
    allp = np.concatenate([np.asarray(p).reshape(-1, 2) for p in pts])
    cl = world.clearance(allp, cap=c_c)
    if float(cl.min()) < c_c:
        q = allp[int(np.argmin(cl))]
        d = float(cl.min())
        ob = world.nearest_obstacle(q)
        what = f"obstacle {ob.id!r} at ({ob.center[0]:.2f}, {ob.center[1]:.2f})"
        near = f"overlaps {what} by {-d:.2f} m" if d < 0 else f"passes within {d:.2f} m of {what}"
        return f"the plan {near} (a robot's slot at ({q[0]:.2f}, {q[1]:.2f}))"
    return None


def integrate(x: Array, u: Array, v_max: float, dt: float) -> tuple[Array, Array]:
    """Single-integrator step with the speed limit: (new positions, applied velocities), (N, 2)."""
    u = np.where(np.isfinite(u), u, 0.0)
    sp = np.linalg.norm(u, axis=-1, keepdims=True)
    u = np.where(sp > v_max, u * (v_max / np.where(sp > v_max, sp, 1.0)), u)
    return x + u * dt, u


def collisions(x: Array, fcl_world: FclWorld) -> list[tuple[tuple[int, ...], str]]:
    """Ground truth by FCL: every robot box intersecting an obstacle box and every pair of robot
    boxes intersecting, as (agents, detail)."""
    out: list[tuple[tuple[int, ...], str]] = []
    for i in range(x.shape[0]):
        if fcl_world.collides(x[i]):
            out.append(((i,), f"agent {i} at ({x[i, 0]:.2f}, {x[i, 1]:.2f}) hits an obstacle"))
    size = np.asarray(fcl_world.world.robot.size[:2])
    d = np.abs(x[:, None, :] - x[None, :, :])
    close = np.argwhere(np.all(d < size + 1e-9, axis=-1))  # AABB prefilter; FCL decides
    for i, j in close:
        if i < j and fcl_world.robots_collide(x[i], x[j]):
            out.append(((int(i), int(j)), f"agents {i} and {j} touch at ({x[i, 0]:.2f}, {x[i, 1]:.2f})"))
    return out


def obstacles_on_robots(x: Array, world: World) -> list[tuple[str, list[int]]]:
    """(obstacle id, robots it overlaps) for every obstacle some robot box at x (N, 2) penetrates."""
    d, _ = world.clearances(x, grad=False)
    return [(b.id, [int(i) for i in np.flatnonzero(d[:, k] <= 0.0)]) for k, b in enumerate(world.obstacles) if bool((d[:, k] <= 0.0).any())]


def near_path(leader: Array, start: int, centre: Array, radius: float) -> bool:
    """Does the rest of the leader path (from waypoint start) pass within radius of centre (2,)?"""
    pts = leader[max(0, start - 1) :]
    if len(pts) == 0:
        return False
    if len(pts) == 1:
        return float(np.linalg.norm(pts[0] - centre)) <= radius
    a, b = pts[:-1], pts[1:]
    ab = b - a
    t = np.clip(np.sum((centre - a) * ab, axis=1) / np.maximum(np.sum(ab * ab, axis=1), 1e-12), 0.0, 1.0)
    d = np.linalg.norm(a + t[:, None] * ab - centre, axis=1)
    return bool(d.min() <= radius)


# --- a follower outside the team closing in on it ---------------------------------------------------
CLOSE_IN_LOOKAHEAD_M = 0.5  # how far along its route ahead of its nearest point such a follower heads
_LOOKAHEADS = (CLOSE_IN_LOOKAHEAD_M, 0.375, 0.25, 0.125)  # ... or less, where the straight way there cuts a corner
ROUTE_RES_M = 0.25  # the grid of its route
ROUTE_END_M = REJOIN_DISTANCE_M - 0.5  # the route ends this near a team mate (it stops at REJOIN_DISTANCE_M)
ROUTE_STALE_M = 1.0  # the route is made again when a robot has moved, or this one is off it, by this much


def nearest_on_path(path: Array, p: Array) -> float:
    """The arc length along the polyline `path` (W, 2) of its point nearest p (2,)."""
    if len(path) < 2:
        return 0.0
    a, b = path[:-1], path[1:]
    ab = b - a
    seg = np.linalg.norm(ab, axis=1)
    t = np.clip(np.sum((p - a) * ab, axis=1) / np.maximum(seg * seg, 1e-12), 0.0, 1.0)
    i = int(np.argmin(np.linalg.norm(a + t[:, None] * ab - p, axis=1)))
    return float(np.sum(seg[:i]) + t[i] * seg[i])


def point_on_path(path: Array, s: float) -> Array:
    """The point of the polyline `path` (W, 2) at arc length s (clipped to its ends)."""
    if len(path) < 2:
        return np.asarray(path[0], dtype=float).copy()
    seg = np.linalg.norm(path[1:] - path[:-1], axis=1)
    ends = np.concatenate([[0.0], np.cumsum(seg)])
    s = min(max(s, 0.0), float(ends[-1]))
    i = min(int(np.searchsorted(ends, s, side="right")) - 1, len(seg) - 1)
    f = 0.0 if seg[i] <= 0 else (s - ends[i]) / seg[i]
    return np.asarray(path[i] + f * (path[i + 1] - path[i]), dtype=float)


def grid_route(world: World, start: Array, near: Array, radius: float, c_min: float, res: float = ROUTE_RES_M) -> Array | None:
    """The shortest 8-connected grid route (points start + res (i, j)) for one robot from start (2,)
    to within `radius` of one of the points `near` (K, 2), through grid points where its box is
    inside the bounds with a clearance of at least c_min (the start's own point is always open, the
    robot standing there); a diagonal move needs both of its points open. As (W, 2) from start, or
    None when no such route exists."""
    (x0, y0), (x1, y1) = world.bounds
    ix0, ix1 = min(0, math.floor((x0 - start[0]) / res)), max(0, math.ceil((x1 - start[0]) / res))
    iy0, iy1 = min(0, math.floor((y0 - start[1]) / res)), max(0, math.ceil((y1 - start[1]) / res))
    gx, gy = np.meshgrid(np.arange(ix0, ix1 + 1), np.arange(iy0, iy1 + 1), indexing="ij")
    pts = start + res * np.stack([gx.ravel(), gy.ravel()], axis=1).astype(float)
    free = world.in_bounds(pts)
    if world.n_obstacles:
        free &= ~world.closer_than(pts, c_min)
    home = (-ix0, -iy0)
    free_grid = free.reshape(gx.shape)
    free_grid[home] = True
    goal = (np.min(np.linalg.norm(pts[:, None, :] - near[None], axis=2), axis=1) <= radius).reshape(gx.shape) & free_grid
    dist = grid_dijkstra(free_grid, goal, res, 1.0, (np.zeros(gx.shape), np.zeros(gx.shape)))
    if not math.isfinite(float(dist[home])):
        return None
    cell, out = home, [np.asarray(start, dtype=float).copy()]
    nx, ny = gx.shape
    while dist[cell] > 0:
        cell = min(
            ((cell[0] + dx, cell[1] + dy) for dx, dy in MOVES8 if 0 <= cell[0] + dx < nx and 0 <= cell[1] + dy < ny),
            key=lambda c: float(dist[c]),
        )
        out.append(pts[cell[0] * ny + cell[1]])
    return np.array(out)


class CloseIn:
    """Robot `agent`, outside the team, closing in on it: along a grid route (`grid_route`) to
    within ROUTE_END_M of a team mate, so that it goes round what stands between, at v_max; it
    stops once a team mate is within `formation.team.REJOIN_DISTANCE_M`. The route goes round the
    obstacles and the other robots outside the team, which stand (the team's robots are
    neighbours, met by the safe command). It keeps the barrier's activation clearance c_c where it
    can (c_s where only that fits) and is made again when the obstacles change (a new `model`), a
    robot has moved ROUTE_STALE_M since, or the robot is that far off it (pushed by a neighbour), or
    it is at the route's end without having closed in (the team moved a little). Without any route
    it heads straight at the nearest team mate. Every command is made safe for a step of dt like any
    other (it holds where the way is blocked)."""

    def __init__(self, agent: int) -> None:
        self.agent = agent
        self.route: Array | None = None
        self._world: World | None = None  # the obstacles and the other robots the route goes round
        # model, team, and where this robot, the team and the others stood when the route was made
        self._made_for: tuple[Model, tuple[int, ...], Array, Array, Array] | None = None

    def command(self, x: Array, team: tuple[int, ...], model: Model, dt: float) -> Array:
        """The velocity for x (n, 2; every robot by id) and the plan's team (agent ids, the leader first)."""
        me, mates = x[self.agent], x[list(team)]
        if has_closed_in(x, self.agent, team):
            return np.zeros(2)
        others = [i for i in range(x.shape[0]) if i != self.agent and i not in team]
        if self._stale(x, team, others, model):
            self._made_for = (model, team, me.copy(), mates.copy(), x[others].copy())
            # the other robots outside the team stand where they are (a lost follower's robot stays
            # where it stopped): the route goes round them too
            w = model.world
            if others:
                w = World(w.bounds, (*w.obstacles, *robot_boxes(others, x, w.robot)), w.robot)
            self._world = w
            # c_s + half a diagonal grid step: the straight way between two grid points of the route
            # then keeps c_s (clearance is 1-Lipschitz); c_s alone as the last resort
            c_s = model.clear.c_s
            for c_min in (model.clear.c_c, c_s + ROUTE_RES_M / math.sqrt(2.0), c_s):
                self.route = grid_route(w, me, mates, ROUTE_END_M, c_min)
                if self.route is not None:
                    break
        if self.route is None or self._world is None:
            target = mates[int(np.argmin(np.linalg.norm(mates - me, axis=1)))]
        else:
            target = self._ahead(me, self.route, self._world, model.clear.c_s)
        d = target - me
        u = model.control.v_max * d / max(float(np.linalg.norm(d)), 1e-12)
        return safe_command(self.agent, u, x, model, dt)

    @staticmethod
    def _ahead(me: Array, route: Array, world: World, c_s: float) -> Array:
        """The point the robot at me heads for: CLOSE_IN_LOOKAHEAD_M along the route ahead of its
        nearest point, or less where the straight way there would come closer than c_s (or than the
        robot stands now) to an obstacle: across a bend of the route beside a box the straight way
        cuts the corner, and the safe command would hold the robot there for good. Where every
        straight way does, the one that keeps the most clearance."""
        s = nearest_on_path(route, me)
        ahead = np.array([point_on_path(route, s + a) for a in _LOOKAHEADS])
        if not world.n_obstacles:
            return ahead[0]
        t = np.linspace(0.0, 1.0, 11)[1:]  # points at most 0.05 m apart along each straight way
        pts = me[None, None] + t[None, :, None] * (ahead - me)[:, None, :]  # (candidates, points, 2)
        c = world.clearance(np.vstack([me[None], pts.reshape(-1, 2)]))  # here, then along each way
        low = c[1:].reshape(len(ahead), len(t)).min(axis=1)
        floor = min(c_s, float(c[0]))
        fine = np.flatnonzero(low >= floor)
        return ahead[int(fine[0]) if fine.size else int(np.argmax(low))]

    def _stale(self, x: Array, team: tuple[int, ...], others: list[int], model: Model) -> bool:
        if self._made_for is None:
            return True
        made_model, made_team, me_at, at, others_at = self._made_for
        if made_model is not model or made_team != team:  # (the same team: the same others)
            return True
        moved = np.linalg.norm(np.concatenate([x[list(team)] - at, x[others] - others_at]), axis=1)
        if float(np.max(moved)) > ROUTE_STALE_M:
            return True
        if self.route is None:
            # none to be had from where it stood (say, inside an obstacle that landed on it): again
            # once it has moved that far (heading straight at the team), else when the world or the team changes
            return float(np.linalg.norm(x[self.agent] - me_at)) > ROUTE_STALE_M
        s = nearest_on_path(self.route, x[self.agent])
        at_end = s >= float(np.sum(np.linalg.norm(np.diff(self.route, axis=0), axis=1))) - 1e-6
        return at_end or float(np.linalg.norm(point_on_path(self.route, s) - x[self.agent])) > ROUTE_STALE_M
