"""Between wire messages and the core's objects: obstacles, plan requests/replies, references."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

from formation.control import Model
from formation.geometry import Box, World
from formation.params import ControlParams, Robot, Safety, Weights, check_grid
from formation.planning.astar import AStarOptions
from formation.planning.problem import PlanResult, Problem
from formation.planning.rrtstar import RRTStarOptions
from formation.scenario import Scenario
from formation.shapes import Formation, from_offsets, validate
from protocol.messages import (
    CONTROL_FIELDS,
    FormationSpec,
    Obstacle,
    PlanError,
    PlanReply,
    PlanRequest,
    PlanWaypoint,
    Reference,
    RefWaypoint,
)


def to_box(o: Obstacle) -> Box:
    return Box(o.id, (o.center[0], o.center[1], o.center[2]), (o.size[0], o.size[1], o.size[2]), o.yaw)


def to_obstacle(b: Box) -> Obstacle:
    return Obstacle(b.id, tuple(float(v) for v in b.center), tuple(float(v) for v in b.size), float(b.yaw))


def formation_spec(f: Formation) -> FormationSpec:
    return FormationSpec(f.name, tuple((float(a), float(b)) for a, b in f.offsets))


def _same_slots(a: np.ndarray, b: np.ndarray) -> bool:
    """Are offsets a and b (N, 2) the same slots, the leader's first, the followers' in any order?"""
    if a.shape != b.shape or not np.allclose(a[0], b[0]):
        return False
    fa, fb = np.round(a[1:], 6), np.round(b[1:], 6)
    return bool(np.allclose(fa[np.lexsort(fa.T[::-1])], fb[np.lexsort(fb.T[::-1])]))


def plan_request(
    sc: Scenario,
    request_id: str,
    obstacles: tuple[Obstacle, ...],
    start: tuple[float, float],
    followers: Any,
    start_formation: Formation | None = None,
    algorithm: str | None = None,
    time_limit_s: float | None = None,
) -> PlanRequest:
    """The request the leader sends for scenario sc from where the team stands. A start formation
    that is not in the library (a scaled copy mid-plan) travels as an extra formation; one that is,
    with its slots in another order (a plan assigns slots to agents), goes by its library name: the
    planner assigns the start's slots itself."""
    forms = [formation_spec(f) for f in sc.library]
    start_name = sc.start_formation
    if start_formation is not None:
        if any(f.name == start_formation.name and _same_slots(f.offsets, start_formation.offsets) for f in sc.library):
            start_name = start_formation.name
        else:
            start_name = f"{start_formation.name}-current"
            forms.append(FormationSpec(start_name, formation_spec(start_formation).offsets))
    algo = algorithm or sc.planner.algorithm
    opts: Any = sc.planner.astar if algo == "astar" else sc.planner.rrtstar
    planner_options = {
        k: float(v) if isinstance(v, bool) else v
        for k, v in dataclasses.asdict(opts).items()
        if isinstance(v, int | float) and math.isfinite(v)  # an unlimited one (refine_s = inf) travels as absent: the default
    }
    m = sc.model
    return PlanRequest(
        request_id=request_id,
        algorithm=algo,
        n_agents=sc.n,
        start=(float(start[0]), float(start[1])),
        start_formation=start_name,
        goal=sc.goal,
        formations=tuple(forms),
        obstacles=obstacles,
        bounds=(tuple(sc.world.bounds[0]), tuple(sc.world.bounds[1])),
        robot_size=tuple(sc.world.robot.size),
        safety={k: getattr(m.safety, k) for k in ("r_c", "d_s", "d_c", "r_s", "o_s")},
        weights={
            "formation": sc.weights.formation,
            "obstacle": sc.weights.obstacle,
            "switch": sc.weights.switch,
            "length": sc.weights.length,
        },
        resolution=sc.planner.astar.resolution,
        time_limit_s=time_limit_s or sc.planner.time_limit_s,
        seed=sc.planner.seed,
        followers=None if followers is None else tuple((float(a), float(b)) for a, b in np.asarray(followers).reshape(-1, 2)),
        goal_formation=sc.goal_formation,
        min_scale=sc.min_scale,
        control={k: float(getattr(m.control, k)) for k in CONTROL_FIELDS},
        goal_tolerance=sc.goal_tolerance,
        planner_options=planner_options,
    )


class RequestError(ValueError):
    """A request the planner cannot take: `code` is the PlanError code."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(message)
        self.code = code


def problem_from_request(req: PlanRequest) -> tuple[Problem, AStarOptions | RRTStarOptions]:
    """The core problem and planner options of a decoded request; RequestError(invalid_request)
    naming the field and the reason when it is not a usable problem."""
    try:
        robot = Robot(req.robot_size)  # type: ignore[arg-type]
        safety = Safety(**req.safety)
        control_kw: dict[str, Any] = dict(req.control)
        control = dataclasses.replace(ControlParams(), **control_kw)
        w = req.weights
        weights = Weights(w["formation"], w["obstacle"], w.get("switch", Weights().switch), w.get("length", Weights().length))
    except (TypeError, ValueError) as e:
        raise RequestError("invalid_request", f"parameters: {e}") from None
    (x0, y0), (x1, y1) = req.bounds
    # the largest grid a request may ask for: beyond it, the answer is invalid_request, not an out-of-memory service
    try:
        if req.algorithm == "astar":
            check_grid(((x0, y0), (x1, y1)), req.resolution)
    except ValueError as e:
        raise RequestError("invalid_request", f"resolution {e}") from None
    try:
        world = World(((x0, y0), (x1, y1)), tuple(to_box(o) for o in req.obstacles), robot)
    except ValueError as e:
        raise RequestError("invalid_request", f"obstacles: {e}") from None
    try:
        model = Model(world, safety, control)
    except ValueError as e:
        raise RequestError("invalid_request", f"parameters: {e}") from None
    library = []
    for i, f in enumerate(req.formations):
        try:
            form = from_offsets(f.name, np.asarray(f.offsets, dtype=float))
            validate(form, safety, robot)
        except ValueError as e:
            raise RequestError("invalid_request", f"formations[{i}] ({f.name!r}): {e}") from None
        library.append(form)
    opts_in = dict(req.planner_options)
    base: AStarOptions | RRTStarOptions = AStarOptions() if req.algorithm == "astar" else RRTStarOptions()
    fields = {f.name: f.type for f in dataclasses.fields(base)}
    kw: dict[str, Any] = {}
    for k, v in opts_in.items():
        if k not in fields:
            continue  # options of the other planner, or of a newer version: ignored
        cur = getattr(base, k)
        kw[k] = bool(v) if isinstance(cur, bool) else int(v) if isinstance(cur, int) else float(v)  # booleans travel as 0 / 1
    kw["resolution" if req.algorithm == "astar" else "seed"] = req.resolution if req.algorithm == "astar" else req.seed
    try:
        opts = dataclasses.replace(base, **kw)
        problem = Problem(
            model,
            weights,
            tuple(library),
            req.start,  # type: ignore[arg-type]
            req.start_formation,
            req.goal,  # type: ignore[arg-type]
            req.goal_formation,
            req.goal_tolerance if req.goal_tolerance is not None else max(req.resolution, 0.5),
            req.min_scale,
            None if req.followers is None else np.asarray(req.followers, dtype=float),
        )
    except (TypeError, ValueError) as e:
        raise RequestError("invalid_request", str(e)) from None
    try:
        if isinstance(opts, RRTStarOptions) and opts.guide_bias > 0:
            check_grid(((x0, y0), (x1, y1)), opts.guide_resolution, "guide grid")
    except ValueError as e:
        raise RequestError("invalid_request", f"guide_resolution {e}") from None
    return problem, opts


STATUS_CODES = {
    "no_path": "no_path",
    "timeout": "timeout",
    "cancelled": "timeout",
    "infeasible_start": "infeasible_start",
    "infeasible_goal": "infeasible_goal",
}


def _pairs(a: Any) -> tuple[tuple[float, float], ...]:
    """(k, 2) numbers as a tuple of float pairs (through tolist: no numpy scalar per element)."""
    return tuple(map(tuple, np.asarray(a, dtype=float).reshape(-1, 2).tolist()))


def reply_from_result(request_id: str, result: PlanResult) -> PlanReply | PlanError:
    if not result.ok:
        return PlanError(request_id, STATUS_CODES.get(result.status, "internal"), result.message or result.status)
    wps = tuple(
        PlanWaypoint(
            (float(w.leader[0]), float(w.leader[1])),
            w.formation,
            float(w.scale),
            _pairs(w.offsets),
            _pairs(w.followers),
        )
        for w in result.waypoints
    )
    c, s = result.cost, result.stats
    cost = {"total": c.total, "length": c.length, "formation": c.formation, "obstacle": c.obstacle, "switches": c.switches}
    stats = {"time_s": s.time_s, "nodes_expanded": s.nodes_expanded, "edges_evaluated": s.edges_evaluated}
    return PlanReply(request_id, result.algorithm, wps, {k: v for k, v in cost.items() if math.isfinite(v)}, stats)


def reference_from_reply(plan_id: str, revision: int, reply: PlanReply, agents: tuple[int, ...] | None = None) -> Reference:
    """The Reference of a plan for the team `agents` (ids in slot order, leader first; default 0..N-1)."""
    n = len(reply.waypoints[0].offsets)
    if agents is not None and len(agents) != n:
        raise ValueError(f"a plan for {n} agents cannot drive the team {list(agents)}")
    wps = tuple(RefWaypoint(w.leader, w.formation, w.offsets, w.scale, w.followers) for w in reply.waypoints)
    plan_time = reply.stats.get("service_s", reply.stats.get("time_s", 0.0))  # the planner's whole time for the request
    return Reference(plan_id, revision, agents if agents is not None else tuple(range(n)), wps, float(plan_time))


def predicted_offsets(ref: Reference) -> np.ndarray | None:
    """Where the plan's prediction has every robot at each waypoint, relative to the waypoint's
    leader: (W, N, 2), row 0 zero; None for a team of one or a Reference without the prediction."""
    n = len(ref.agents)
    if n < 2 or any(len(w.followers) != n - 1 for w in ref.waypoints):
        return None
    lead = np.array([w.leader for w in ref.waypoints], dtype=float)
    fol = np.array([w.followers for w in ref.waypoints], dtype=float) - lead[:, None, :]
    return np.concatenate([np.zeros((len(lead), 1, 2)), fol], axis=1)


def reference_arrays(ref: Reference) -> tuple[np.ndarray, np.ndarray]:
    """Leader positions (W, 2) and offsets (W, N, 2) of a reference."""
    return np.array([w.leader for w in ref.waypoints], dtype=float), np.array([w.offsets for w in ref.waypoints], dtype=float)


def check_reference(ref: Reference, n: int) -> str | None:
    """Why a reference cannot be used by a team of at most n agents (ids 0..n-1), or None."""
    if not ref.agents or ref.agents[0] != 0 or max(ref.agents) >= n:
        return f"reference {ref.plan_id} is for agents {list(ref.agents)[:8]}, this team has ids 0..{n - 1}"
    return None
