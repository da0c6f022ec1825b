"""The shape of every v1 payload, for msgspec to check while it parses (protocol.codec).

Each message type is a TypedDict of its wire fields with their MessagePack types: msgspec refuses a
value of the wrong type at the first byte that shows it, skips a field it does not know without
building it (receivers ignore additions, PROTOCOL.md), and bounds every list of maps by the count
protocol.messages allows. So a payload's nesting is the schema's (an unknown field's value is skipped,
however deep), and what gets built is what a valid message of that size holds. What the schema does
not say (ranges, exact lengths, finiteness, required fields, the words of an error) is
`from_wire`'s, on the dicts this returns. Every field may be absent or nil here, as `from_wire` has
always read them; short vectors are bounded at three entries and pairs at two, so no field of
numbers can be long.
"""

from __future__ import annotations

from typing import Annotated, TypedDict

from msgspec import Meta

from formation.params import MAX_AGENTS
from protocol.messages import MAX_FORMATIONS, MAX_OBSTACLES, MAX_REQUEST_OBSTACLES, MAX_WAYPOINTS

Vec = Annotated[list[float], Meta(max_length=3)]  # a point, a size, a velocity: from_wire checks the exact length
Pair = Annotated[list[float], Meta(max_length=2)]
Pairs = Annotated[list[Pair], Meta(max_length=MAX_AGENTS)]
Ids = Annotated[list[int], Meta(max_length=MAX_AGENTS)]
Numbers = Annotated[dict[str, float], Meta(max_length=64)]


Scalar = int | float | bool | str | None


class Head(TypedDict, total=False):
    """What every payload has: its version and type, any scalar here so that a wrong one is told
    as such (codec checks them before `from_wire` sees the rest)."""

    v: Scalar
    type: Scalar


class Refused(Head, total=False):
    """What a refused payload is read for, skipping the rest: why (its version or type) and whose
    (a request's id, for the error that answers it)."""

    request_id: Scalar


class Obstacle(Head, total=False):
    id: str | None
    center: Vec | None
    size: Vec | None
    yaw: float | None
    shape: str | None


Obstacles = Annotated[list[Obstacle], Meta(max_length=MAX_OBSTACLES)]
Bounds = Annotated[list[Pair], Meta(max_length=2)]


class ObstacleSet(Head, total=False):
    revision: int | None
    obstacles: Obstacles | None
    bounds: Bounds | None
    epoch: int | None
    scenario: str | None
    scenario_digest: str | None


class Agent(TypedDict, total=False):
    id: int | None
    p: Vec | None
    vel: Vec | None


class WorldState(Head, total=False):
    t: float | None
    tick: int | None
    agents: Annotated[list[Agent], Meta(max_length=MAX_AGENTS)] | None
    cmd_ttl_s: float | None
    epoch: int | None
    collisions: int | None
    goal_reached: bool | None


class WorldEvent(Head, total=False):
    t: float | None
    kind: str | None
    agents: Ids | None
    detail: str | None


class VelocityCommand(Head, total=False):
    id: int | None
    tick: int | None
    u: Vec | None
    plan_id: str | None


class Waypoint(TypedDict, total=False):
    """A waypoint of a Reference or a PlanReply (the same fields)."""

    leader: Vec | None
    formation: str | None
    offsets: Pairs | None
    scale: float | None
    followers: Pairs | None


class Reference(Head, total=False):
    plan_id: str | None
    obstacle_revision: int | None
    agents: Ids | None
    waypoints: Annotated[list[Waypoint], Meta(max_length=MAX_WAYPOINTS)] | None
    plan_time_s: float | None


class LeaderStatus(Head, total=False):
    t: float | None
    state: str | None
    plan_id: str | None
    waypoint: int | None
    formation: str | None
    detail: str | None
    error: float | None


class FormationSpec(TypedDict, total=False):
    name: str | None
    offsets: Pairs | None


class PlanRequest(Head, total=False):
    request_id: str | None
    algorithm: str | None
    n_agents: int | None
    start: Vec | None
    start_formation: str | None
    goal: Vec | None
    formations: Annotated[list[FormationSpec], Meta(max_length=MAX_FORMATIONS)] | None
    obstacles: Annotated[list[Obstacle], Meta(max_length=MAX_REQUEST_OBSTACLES)] | None
    bounds: Bounds | None
    robot_size: Vec | None
    safety: Numbers | None
    weights: Numbers | None
    resolution: float | None
    time_limit_s: float | None
    seed: int | None
    followers: Pairs | None
    goal_formation: str | None
    min_scale: float | None
    control: Numbers | None
    goal_tolerance: float | None
    planner_options: Numbers | None
    t: float | None


class PlanReply(Head, total=False):
    request_id: str | None
    status: str | None
    algorithm: str | None
    waypoints: Annotated[list[Waypoint], Meta(max_length=MAX_WAYPOINTS)] | None
    cost: Numbers | None
    stats: Annotated[dict[str, float | None], Meta(max_length=64)] | None


class PlanError(Head, total=False):
    request_id: str | None
    code: str | None
    message: str | None
    retry_after_s: float | None


Counts = Annotated[dict[str, int], Meta(max_length=MAX_OBSTACLES)]


class Health(Head, total=False):
    role: str | None
    id: str | None
    pid: int | None
    uptime_s: float | None
    dropped: Counts | None
    skipped: Counts | None
    ready: bool | None
    claim: str | None
    nonce: str | None


MESSAGES: tuple[type, ...] = (Obstacle, ObstacleSet, WorldState, WorldEvent, VelocityCommand, Reference, LeaderStatus)
MESSAGES += (PlanRequest, PlanReply, PlanError, Health)
SCHEMAS: dict[str, type] = {c.__name__: c for c in MESSAGES}
