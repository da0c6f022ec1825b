"""Typed messages of wire protocol v1 (PROTOCOL.md) with validation on decode.

Every payload is a MessagePack map with `"v": 1` and `"type"`. `from_wire` checks types, lengths,
finiteness and ranges and raises `DecodeError` naming the field and the reason; unknown fields are
ignored (receivers must accept additions). Fields marked *added* extend PROTOCOL.md compatibly.
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar

from formation.params import MAX_AGENTS, SEED_MAX  # the core's limit: every scenario's team fits the wire

VERSION = 1
MAX_OBSTACLES = 10_000  # what a world holds (it refuses a put beyond), and so an ObstacleSet
MAX_REQUEST_OBSTACLES = MAX_OBSTACLES + MAX_AGENTS  # a PlanRequest's: the world's and the robots outside the team
MAX_WAYPOINTS = 100_000
MAX_FORMATIONS = 64
MAX_STR = 4096
MAX_COORD = 1e6  # metres; anything beyond is a lie or a unit error
LEADER_STATES = ("idle", "planning", "executing", "holding", "reached", "failed")
PLAN_ERROR_CODES = (
    "invalid_request",
    "unsupported_version",
    "infeasible_start",
    "infeasible_goal",
    "no_path",
    "timeout",
    "busy",
    "internal",
)
ALGORITHMS = ("astar", "rrtstar")

Vec = tuple[float, ...]


class DecodeError(ValueError):
    """A message that was refused: `code` is a PlanError code, `str()` says what and why, and
    `request_id` is the refused request's own id when its head named one ("" otherwise)."""

    def __init__(self, reason: str, code: str = "invalid_request", request_id: str = "") -> None:
        super().__init__(reason)
        self.code = code
        self.request_id = request_id


# --- field readers -------------------------------------------------------------------------------


def _get(d: dict[str, Any], key: str, where: str, default: Any = ...) -> Any:
    if key in d and d[key] is not None:
        return d[key]
    if default is ...:
        raise DecodeError(f"{where}{key}: missing")
    return default


def _num(v: Any, where: str, lo: float = -MAX_COORD, hi: float = MAX_COORD, lo_open: bool = False) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise DecodeError(f"{where}: expected a number, got {type(v).__name__}")
    f = float(v)
    if not math.isfinite(f):
        raise DecodeError(f"{where}: must be finite, got {f}")
    if f < lo or f > hi or (lo_open and f == lo):
        raise DecodeError(f"{where}: {f} is out of range {'(' if lo_open else '['}{lo}, {hi}]")
    return f


def _int(v: Any, where: str, lo: int = 0, hi: int = 2**62) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        raise DecodeError(f"{where}: expected an integer, got {type(v).__name__}")
    if v < lo or v > hi:
        raise DecodeError(f"{where}: {v} is out of range [{lo}, {hi}]")
    return int(v)


def _str(v: Any, where: str, choices: tuple[str, ...] | None = None, max_len: int = MAX_STR) -> str:
    if not isinstance(v, str):
        raise DecodeError(f"{where}: expected a string, got {type(v).__name__}")
    if len(v) > max_len:
        raise DecodeError(f"{where}: string longer than {max_len} characters")
    if choices is not None and v not in choices:
        raise DecodeError(f"{where}: {v!r} is not one of {list(choices)}")
    return v


def _list(v: Any, where: str, max_len: int, exact: int | None = None) -> list[Any]:
    if not isinstance(v, list | tuple):
        raise DecodeError(f"{where}: expected a list, got {type(v).__name__}")
    if exact is not None and len(v) != exact:
        raise DecodeError(f"{where}: expected {exact} entries, got {len(v)}")
    if len(v) > max_len:
        raise DecodeError(f"{where}: {len(v)} entries, more than the limit {max_len}")
    return list(v)


def _vec(v: Any, where: str, n: int, positive: bool = False) -> Vec:
    items = _list(v, where, n, exact=n)
    return tuple(_num(x, f"{where}[{i}]", lo=0.0 if positive else -MAX_COORD, lo_open=positive) for i, x in enumerate(items))


def _fast_vec(x: Any, n: int) -> Vec | None:
    """The common case without building error texts: a list of n ints/floats within ±MAX_COORD
    (NaN fails the comparison). None sends the caller to the checking path for the exact error."""
    if type(x) is not list or len(x) != n:
        return None
    if n == 2:  # points and offsets: most of every message
        a, b = x
        if type(a) is float and type(b) is float and -MAX_COORD <= a <= MAX_COORD and -MAX_COORD <= b <= MAX_COORD:
            return (a, b)
    for c in x:
        t = type(c)
        if (t is not float and t is not int) or not (-MAX_COORD <= c <= MAX_COORD):
            return None
    return tuple(map(float, x))


def _fast_pairs(items: list[Any]) -> tuple[Vec, ...] | None:
    """A list of [x, y] floats within ±MAX_COORD as a tuple of pairs, in two passes without a call
    per pair (a Reference or PlanReply for 50 robots holds some 20 000 of them); None sends the
    caller to the pair-by-pair path."""
    if not all(type(x) is list and len(x) == 2 for x in items):
        return None
    out = [(a, b) for a, b in items]
    m = MAX_COORD
    if all(type(a) is float and type(b) is float and -m <= a <= m and -m <= b <= m for a, b in out):
        return tuple(out)
    return None


def _vecs(v: Any, where: str, n: int, max_len: int, exact: int | None = None) -> tuple[Vec, ...]:
    items = _list(v, where, max_len, exact)
    if n == 2:
        pairs = _fast_pairs(items)
        if pairs is not None:
            return pairs
    out = []
    for i, x in enumerate(items):
        fast = _fast_vec(x, n)
        out.append(fast if fast is not None else _vec(x, f"{where}[{i}]", n))
    return tuple(out)


def _map(v: Any, where: str) -> dict[str, Any]:
    if not isinstance(v, dict):
        raise DecodeError(f"{where}: expected a map, got {type(v).__name__}")
    return v


def _bounds(v: Any, where: str) -> tuple[Vec, Vec]:
    lo, hi = _vecs(v, where, 2, 2, exact=2)
    if not (lo[0] < hi[0] and lo[1] < hi[1]):
        raise DecodeError(f"{where}: min corner {list(lo)} must be below max corner {list(hi)}")
    return lo, hi


def _floats(d: dict[str, Any], where: str, names: tuple[str, ...], positive: bool = True, required: bool = True) -> dict[str, float]:
    out = {}
    for k in names:
        if k in d or required:
            out[k] = _num(_get(d, k, where), f"{where}{k}", lo=0.0, lo_open=positive)
    return out


class Message:
    TYPE: ClassVar[str]
    # A periodic stream (world state, commands): a receiver whose queue is full gets the next one,
    # so Zenoh may drop it. Everything else is rare and nobody may miss it: a put blocks instead.
    STREAM: ClassVar[bool] = False

    def to_wire(self) -> dict[str, Any]:
        raise NotImplementedError

    @classmethod
    def from_wire(cls, d: dict[str, Any]) -> Message:
        raise NotImplementedError

    def _head(self) -> dict[str, Any]:
        return {"v": VERSION, "type": self.TYPE}


def _l(v: tuple[Vec, ...]) -> list[list[float]]:
    return list(map(list, v))


# --- world ----------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Obstacle(Message):
    TYPE: ClassVar[str] = "Obstacle"
    id: str
    center: Vec
    size: Vec
    yaw: float = 0.0

    def to_wire(self) -> dict[str, Any]:
        return {**self._head(), "id": self.id, "center": list(self.center), "size": list(self.size), "yaw": self.yaw}

    @classmethod
    def from_wire(cls, d: dict[str, Any], where: str = "") -> Obstacle:
        oid = _str(_get(d, "id", where), f"{where}id", max_len=128)
        if not oid:
            raise DecodeError(f"{where}id: must not be empty")
        shape = d.get("shape", "box")
        if shape != "box":
            raise DecodeError(f"{where}shape: {shape!r} is not a shape this build knows (protocol v1 has 'box' only)")
        size = _vec(_get(d, "size", where), f"{where}size", 3, positive=True)
        if max(size) > 1e4:
            raise DecodeError(f"{where}size: {list(size)} is larger than 10 km")
        return cls(oid, _vec(_get(d, "center", where), f"{where}center", 3), size, _num(d.get("yaw", 0.0), f"{where}yaw", -1e3, 1e3))


def _obstacles(v: Any, where: str, limit: int = MAX_OBSTACLES) -> tuple[Obstacle, ...]:
    out = tuple(Obstacle.from_wire(_map(o, f"{where}[{i}]"), f"{where}[{i}].") for i, o in enumerate(_list(v, where, limit)))
    ids = [o.id for o in out]
    if len(set(ids)) != len(ids):
        raise DecodeError(f"{where}: obstacle ids repeat")
    return out


@dataclass(frozen=True)
class ObstacleSet(Message):
    TYPE: ClassVar[str] = "ObstacleSet"
    revision: int
    obstacles: tuple[Obstacle, ...]
    bounds: tuple[Vec, Vec]
    epoch: int = 0  # added: the world run this revision counts in (WorldState.epoch)
    scenario: str = ""  # added: the world's scenario, its name and its content's digest ("" unknown)
    scenario_digest: str = ""

    def to_wire(self) -> dict[str, Any]:
        return {
            **self._head(),
            "revision": self.revision,
            "obstacles": [o.to_wire() for o in self.obstacles],
            "bounds": _l(self.bounds),
            "epoch": self.epoch,
            "scenario": self.scenario,
            "scenario_digest": self.scenario_digest,
        }

    @classmethod
    def from_wire(cls, d: dict[str, Any]) -> ObstacleSet:
        return cls(
            _int(_get(d, "revision", ""), "revision"),
            _obstacles(_get(d, "obstacles", ""), "obstacles"),
            _bounds(_get(d, "bounds", ""), "bounds"),
            _int(d.get("epoch", 0), "epoch"),
            _str(d.get("scenario", ""), "scenario", max_len=128),
            _str(d.get("scenario_digest", ""), "scenario_digest", max_len=64),
        )


@dataclass(frozen=True)
class AgentState:
    id: int
    p: Vec
    vel: Vec


def _fast_agent(a: Any) -> AgentState | None:
    """The common case of a WorldState agent without building error texts; None sends the caller
    to `_agent` for the exact error."""
    if type(a) is not dict:
        return None
    i, p, vel = a.get("id"), _fast_vec(a.get("p"), 2), _fast_vec(a.get("vel"), 2)
    if type(i) is not int or not (0 <= i < MAX_AGENTS) or p is None or vel is None:
        return None
    return AgentState(i, p, vel)


def _agent(a: Any, w: str) -> AgentState:
    a = _map(a, w.rstrip("."))
    ident = _int(_get(a, "id", w), f"{w}id", 0, MAX_AGENTS - 1)
    return AgentState(ident, _vec(_get(a, "p", w), f"{w}p", 2), _vec(_get(a, "vel", w), f"{w}vel", 2))


@dataclass(frozen=True)
class WorldState(Message):
    TYPE: ClassVar[str] = "WorldState"
    STREAM: ClassVar[bool] = True
    t: float
    tick: int
    agents: tuple[AgentState, ...]
    cmd_ttl_s: float = 0.1  # added: simulated seconds a command is applied before it counts as stale
    epoch: int = 0  # added: the world's run; a restarted world counts up, and its ticks start afresh
    # added: the world's running totals, so a receiver that missed an event still knows
    collisions: int = 0  # collision contacts since the scenario started (kept across a world restart)
    goal_reached: bool = False  # the leader has been within the goal tolerance

    def to_wire(self) -> dict[str, Any]:
        return {
            **self._head(),
            "t": self.t,
            "tick": self.tick,
            "agents": [{"id": a.id, "p": list(a.p), "vel": list(a.vel)} for a in self.agents],
            "cmd_ttl_s": self.cmd_ttl_s,
            "epoch": self.epoch,
            "collisions": self.collisions,
            "goal_reached": self.goal_reached,
        }

    @classmethod
    def from_wire(cls, d: dict[str, Any]) -> WorldState:
        agents = [_fast_agent(a) or _agent(a, f"agents[{i}].") for i, a in enumerate(_list(_get(d, "agents", ""), "agents", MAX_AGENTS))]
        ids = [a.id for a in agents]
        if len(set(ids)) != len(ids):
            raise DecodeError("agents: ids repeat")
        return cls(
            _num(_get(d, "t", ""), "t", 0.0),
            _int(_get(d, "tick", ""), "tick"),
            tuple(agents),
            _num(d.get("cmd_ttl_s", 0.1), "cmd_ttl_s", 0.0, 10.0),
            _int(d.get("epoch", 0), "epoch"),
            _int(d.get("collisions", 0), "collisions"),
            _bool(d.get("goal_reached", False), "goal_reached"),
        )


@dataclass(frozen=True)
class WorldEvent(Message):
    TYPE: ClassVar[str] = "WorldEvent"
    t: float
    kind: str
    agents: tuple[int, ...] = ()
    detail: str = ""

    def to_wire(self) -> dict[str, Any]:
        return {**self._head(), "t": self.t, "kind": self.kind, "agents": list(self.agents), "detail": self.detail}

    @classmethod
    def from_wire(cls, d: dict[str, Any]) -> WorldEvent:
        agents = tuple(_int(a, f"agents[{i}]", 0, MAX_AGENTS - 1) for i, a in enumerate(_list(d.get("agents", []), "agents", MAX_AGENTS)))
        return cls(
            _num(_get(d, "t", ""), "t", 0.0), _str(_get(d, "kind", ""), "kind", max_len=64), agents, _str(d.get("detail", ""), "detail")
        )


def obstacle_detail(oid: str, revision: int, under: Sequence[int] = ()) -> str:
    """The detail of the world's obstacle_added / obstacle_removed event: "obstacle 'ID', revision R"
    and, for an obstacle put onto robots, "; it overlaps agents [..]"."""
    detail = f"obstacle {oid!r}, revision {revision}"
    return detail + f"; it overlaps agents {list(under)}" if under else detail


_OBSTACLE_DETAIL = re.compile(r"""obstacle (['"])(.+?)\1, revision (\d+)(?:;|$)""")  # repr quotes the id


def parse_obstacle_detail(detail: str) -> tuple[str, int] | None:
    """(obstacle id, revision) of an obstacle event's detail (`obstacle_detail`), or None."""
    m = _OBSTACLE_DETAIL.match(detail)
    return (m.group(2), int(m.group(3))) if m else None


@dataclass(frozen=True)
class VelocityCommand(Message):
    TYPE: ClassVar[str] = "VelocityCommand"
    STREAM: ClassVar[bool] = True
    id: int
    tick: int
    u: Vec
    plan_id: str = ""  # added: the reference this command tracks ("" when holding without one)

    def to_wire(self) -> dict[str, Any]:
        return {**self._head(), "id": self.id, "tick": self.tick, "u": list(self.u), "plan_id": self.plan_id}

    @classmethod
    def from_wire(cls, d: dict[str, Any]) -> VelocityCommand:
        return cls(
            _int(_get(d, "id", ""), "id", 0, MAX_AGENTS - 1),
            _int(_get(d, "tick", ""), "tick"),
            _vec(_get(d, "u", ""), "u", 2),
            _str(d.get("plan_id", ""), "plan_id", max_len=128),
        )


# --- leader ---------------------------------------------------------------------------------------


@dataclass(frozen=True)
class RefWaypoint:
    leader: Vec
    formation: str
    offsets: tuple[Vec, ...]
    scale: float = 1.0  # added
    followers: tuple[Vec, ...] = ()  # added: where the plan predicts agents 1..N-1 here (empty: not sent)


@dataclass(frozen=True)
class Reference(Message):
    TYPE: ClassVar[str] = "Reference"
    plan_id: str
    obstacle_revision: int
    agents: tuple[int, ...]
    waypoints: tuple[RefWaypoint, ...]
    plan_time_s: float = 0.0  # added: how long the planner took

    def to_wire(self) -> dict[str, Any]:
        wps: list[dict[str, Any]] = []
        for w in self.waypoints:
            wp: dict[str, Any] = {"leader": list(w.leader), "formation": w.formation, "offsets": _l(w.offsets), "scale": w.scale}
            if w.followers:
                wp["followers"] = _l(w.followers)
            wps.append(wp)
        return {
            **self._head(),
            "plan_id": self.plan_id,
            "obstacle_revision": self.obstacle_revision,
            "agents": list(self.agents),
            "waypoints": wps,
            "plan_time_s": self.plan_time_s,
        }

    @classmethod
    def from_wire(cls, d: dict[str, Any]) -> Reference:
        agents = tuple(_int(a, f"agents[{i}]", 0, MAX_AGENTS - 1) for i, a in enumerate(_list(_get(d, "agents", ""), "agents", MAX_AGENTS)))
        if not agents or agents[0] != 0 or len(set(agents)) != len(agents):
            raise DecodeError("agents: must be distinct ids starting with the leader 0")
        wps = []
        for i, w in enumerate(_list(_get(d, "waypoints", ""), "waypoints", MAX_WAYPOINTS)):
            wps.append(_fast_waypoint(w, len(agents)) or _waypoint(w, f"waypoints[{i}].", len(agents)))
        if not wps:
            raise DecodeError("waypoints: must not be empty")
        return cls(
            _str(_get(d, "plan_id", ""), "plan_id", max_len=128),
            _int(_get(d, "obstacle_revision", ""), "obstacle_revision"),
            agents,
            tuple(wps),
            _num(d.get("plan_time_s", 0.0), "plan_time_s", 0.0, 1e6),
        )


def _fast_waypoint(w: Any, n: int) -> RefWaypoint | None:
    """The common case of a Reference waypoint without building error texts (a Reference carries
    hundreds); None sends the caller to `_waypoint` for the exact error."""
    if type(w) is not dict:
        return None
    leader = _fast_vec(w.get("leader"), 2)
    form, offs, scale = w.get("formation"), w.get("offsets"), w.get("scale", 1.0)
    if leader is None or type(form) is not str or len(form) > 128 or type(offs) is not list or len(offs) != n:
        return None
    if (type(scale) is not float and type(scale) is not int) or not (0.0 < scale <= 1e3):
        return None
    fol = w.get("followers")
    if fol is not None and (type(fol) is not list or len(fol) != n - 1):
        return None
    out = []
    for o in offs if fol is None else offs + fol:
        v = _fast_vec(o, 2)
        if v is None:
            return None
        out.append(v)
    return RefWaypoint(leader, form, tuple(out[:n]), float(scale), tuple(out[n:]))


def _waypoint(w: Any, p: str, n: int) -> RefWaypoint:
    w = _map(w, p.rstrip("."))
    return RefWaypoint(
        _vec(_get(w, "leader", p), f"{p}leader", 2),
        _str(_get(w, "formation", p), f"{p}formation", max_len=128),
        _vecs(_get(w, "offsets", p), f"{p}offsets", 2, MAX_AGENTS, exact=n),
        _num(w.get("scale", 1.0), f"{p}scale", 0.0, 1e3, lo_open=True),
        () if w.get("followers") is None else _vecs(w["followers"], f"{p}followers", 2, MAX_AGENTS, exact=n - 1),
    )


@dataclass(frozen=True)
class LeaderStatus(Message):
    TYPE: ClassVar[str] = "LeaderStatus"
    t: float
    state: str
    plan_id: str = ""
    waypoint: int = 0  # index of the waypoint the leader is heading to: its offsets are the active slots
    formation: str = ""
    detail: str = ""
    error: float = 0.0  # added: the team's formational error g_f now

    def to_wire(self) -> dict[str, Any]:
        return {
            **self._head(),
            "t": self.t,
            "state": self.state,
            "plan_id": self.plan_id,
            "waypoint": self.waypoint,
            "formation": self.formation,
            "detail": self.detail,
            "error": self.error,
        }

    @classmethod
    def from_wire(cls, d: dict[str, Any]) -> LeaderStatus:
        return cls(
            _num(_get(d, "t", ""), "t", 0.0),
            _str(_get(d, "state", ""), "state", LEADER_STATES),
            _str(d.get("plan_id", ""), "plan_id", max_len=128),
            _int(d.get("waypoint", 0), "waypoint", 0, MAX_WAYPOINTS),
            _str(d.get("formation", ""), "formation", max_len=128),
            _str(d.get("detail", ""), "detail"),
            _num(d.get("error", 0.0), "error", 0.0),
        )


# --- planner --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class FormationSpec:
    name: str
    offsets: tuple[Vec, ...]


SAFETY_FIELDS = ("r_c", "d_s", "d_c", "r_s", "o_s")
CONTROL_FIELDS = ("k", "k_f", "k_n", "k_c", "k_m", "k_o", "v_max", "v_leader", "dt", "settle_tol", "stall_tol")


@dataclass(frozen=True)
class PlanRequest(Message):
    TYPE: ClassVar[str] = "PlanRequest"
    request_id: str
    algorithm: str
    n_agents: int
    start: Vec
    start_formation: str
    goal: Vec
    formations: tuple[FormationSpec, ...]
    obstacles: tuple[Obstacle, ...]
    bounds: tuple[Vec, Vec]
    robot_size: Vec
    safety: dict[str, float]
    weights: dict[str, float]
    resolution: float
    time_limit_s: float
    seed: int = 0
    followers: tuple[Vec, ...] | None = None
    goal_formation: str | None = None
    min_scale: float = 1.0
    control: dict[str, float] = field(default_factory=dict)  # added: the followers' controller gains
    goal_tolerance: float | None = None  # added; default: resolution
    planner_options: dict[str, float] = field(default_factory=dict)  # added: AStarOptions / RRTStarOptions fields
    t: float | None = None  # added: the requester's simulated time (s), where a planner's recording puts the search

    def to_wire(self) -> dict[str, Any]:
        d: dict[str, Any] = {
            **self._head(),
            "request_id": self.request_id,
            "algorithm": self.algorithm,
            "n_agents": self.n_agents,
            "start": list(self.start),
            "start_formation": self.start_formation,
            "goal": list(self.goal),
            "formations": [{"name": f.name, "offsets": _l(f.offsets)} for f in self.formations],
            "min_scale": self.min_scale,
            "obstacles": [o.to_wire() for o in self.obstacles],
            "bounds": _l(self.bounds),
            "robot_size": list(self.robot_size),
            "safety": dict(self.safety),
            "weights": dict(self.weights),
            "resolution": self.resolution,
            "time_limit_s": self.time_limit_s,
            "seed": self.seed,
            "control": dict(self.control),
            "planner_options": dict(self.planner_options),
        }
        if self.followers is not None:
            d["followers"] = _l(self.followers)
        if self.goal_formation is not None:
            d["goal_formation"] = self.goal_formation
        if self.goal_tolerance is not None:
            d["goal_tolerance"] = self.goal_tolerance
        if self.t is not None:
            d["t"] = self.t
        return d

    @classmethod
    def from_wire(cls, d: dict[str, Any]) -> PlanRequest:
        n = _int(_get(d, "n_agents", ""), "n_agents", 1, MAX_AGENTS)
        forms = []
        for i, f in enumerate(_list(_get(d, "formations", ""), "formations", MAX_FORMATIONS)):
            f = _map(f, f"formations[{i}]")
            w = f"formations[{i}]."
            offsets = _vecs(_get(f, "offsets", w), f"{w}offsets", 2, MAX_AGENTS, exact=n)
            if offsets and max(abs(offsets[0][0]), abs(offsets[0][1])) > 1e-9:
                got = list(offsets[0])
                raise DecodeError(f"{w}offsets[0]: the leader's slot must be [0, 0] (offsets are relative to the leader), got {got}")
            forms.append(FormationSpec(_str(_get(f, "name", w), f"{w}name", max_len=128), offsets))
        if not forms:
            raise DecodeError("formations: must not be empty")
        followers = None
        if d.get("followers") is not None:
            followers = _vecs(d["followers"], "followers", 2, MAX_AGENTS, exact=n - 1)
        safety = _map(_get(d, "safety", ""), "safety")
        weights = _map(_get(d, "weights", ""), "weights")
        control = _map(d.get("control", {}), "control")
        wfloats = _floats(weights, "weights.", ("formation", "obstacle"), positive=False)
        wfloats.update(_floats(weights, "weights.", ("switch", "length"), positive=False, required=False))
        gt = d.get("goal_tolerance")
        return cls(
            request_id=_str(_get(d, "request_id", ""), "request_id", max_len=128),
            algorithm=_str(_get(d, "algorithm", ""), "algorithm", ALGORITHMS),
            n_agents=n,
            start=_vec(_get(d, "start", ""), "start", 2),
            start_formation=_str(_get(d, "start_formation", ""), "start_formation", max_len=128),
            goal=_vec(_get(d, "goal", ""), "goal", 2),
            formations=tuple(forms),
            obstacles=_obstacles(_get(d, "obstacles", ""), "obstacles", MAX_REQUEST_OBSTACLES),
            bounds=_bounds(_get(d, "bounds", ""), "bounds"),
            robot_size=_vec(_get(d, "robot_size", ""), "robot_size", 3, positive=True),
            safety=_floats(safety, "safety.", SAFETY_FIELDS),
            weights=wfloats,
            resolution=_num(_get(d, "resolution", ""), "resolution", 0.0, 1e3, lo_open=True),
            time_limit_s=_num(_get(d, "time_limit_s", ""), "time_limit_s", 0.0, 3600.0, lo_open=True),
            seed=_int(d.get("seed", 0), "seed", 0, SEED_MAX),
            followers=followers,
            goal_formation=None if d.get("goal_formation") is None else _str(d["goal_formation"], "goal_formation", max_len=128),
            min_scale=_num(d.get("min_scale", 1.0), "min_scale", 0.0, 1.0, lo_open=True),
            control=_floats(control, "control.", CONTROL_FIELDS, required=False),
            goal_tolerance=None if gt is None else _num(gt, "goal_tolerance", 0.0, 1e3, lo_open=True),
            planner_options={
                k: _num(v, f"planner_options.{k}", 0.0, 1e9)
                for k, v in _map(d.get("planner_options", {}), "planner_options").items()
                if isinstance(k, str) and len(k) <= 64
            },
            t=None if d.get("t") is None else _num(d["t"], "t", 0.0, 1e9),
        )


@dataclass(frozen=True)
class PlanWaypoint:
    leader: Vec
    formation: str
    scale: float
    offsets: tuple[Vec, ...]
    followers: tuple[Vec, ...]


@dataclass(frozen=True)
class PlanReply(Message):
    TYPE: ClassVar[str] = "PlanReply"
    request_id: str
    algorithm: str
    waypoints: tuple[PlanWaypoint, ...]
    cost: dict[str, float]
    stats: dict[str, float]
    status: str = "ok"

    def to_wire(self) -> dict[str, Any]:
        wps = [
            {"leader": list(w.leader), "formation": w.formation, "scale": w.scale, "offsets": _l(w.offsets), "followers": _l(w.followers)}
            for w in self.waypoints
        ]
        return {
            **self._head(),
            "request_id": self.request_id,
            "status": self.status,
            "algorithm": self.algorithm,
            "waypoints": wps,
            "cost": dict(self.cost),
            "stats": dict(self.stats),
        }

    @classmethod
    def from_wire(cls, d: dict[str, Any]) -> PlanReply:
        wps = []
        n = None
        for i, w in enumerate(_list(_get(d, "waypoints", ""), "waypoints", MAX_WAYPOINTS)):
            w = _map(w, f"waypoints[{i}]")
            p = f"waypoints[{i}]."
            offs = _vecs(_get(w, "offsets", p), f"{p}offsets", 2, MAX_AGENTS, exact=n)
            n = len(offs)
            wps.append(
                PlanWaypoint(
                    _vec(_get(w, "leader", p), f"{p}leader", 2),
                    _str(_get(w, "formation", p), f"{p}formation", max_len=128),
                    _num(_get(w, "scale", p), f"{p}scale", 0.0, 1e3, lo_open=True),
                    offs,
                    _vecs(_get(w, "followers", p), f"{p}followers", 2, MAX_AGENTS, exact=n - 1),
                )
            )
        if not wps:
            raise DecodeError("waypoints: must not be empty")
        cost = {k: _num(v, f"cost.{k}", 0.0, 1e12) for k, v in _map(_get(d, "cost", ""), "cost").items() if isinstance(k, str)}
        stats = {
            k: _num(v, f"stats.{k}", 0.0, 1e15)
            for k, v in _map(_get(d, "stats", ""), "stats").items()
            if isinstance(k, str) and v is not None
        }
        return cls(
            _str(_get(d, "request_id", ""), "request_id", max_len=128),
            _str(_get(d, "algorithm", ""), "algorithm", ALGORITHMS),
            tuple(wps),
            cost,
            stats,
        )


@dataclass(frozen=True)
class PlanError(Message):
    TYPE: ClassVar[str] = "PlanError"
    request_id: str
    code: str
    message: str
    retry_after_s: float | None = None  # with `busy`: when to ask again

    def to_wire(self) -> dict[str, Any]:
        d = {**self._head(), "request_id": self.request_id, "code": self.code, "message": self.message}
        if self.retry_after_s is not None:
            d["retry_after_s"] = self.retry_after_s
        return d

    @classmethod
    def from_wire(cls, d: dict[str, Any]) -> PlanError:
        retry = d.get("retry_after_s")
        return cls(
            _str(d.get("request_id", ""), "request_id", max_len=128),
            _str(_get(d, "code", ""), "code", PLAN_ERROR_CODES),
            _str(_get(d, "message", ""), "message"),
            None if retry is None else _num(retry, "retry_after_s", 0.0, 3600.0),
        )


# --- every process (added) ----------------------------------------------------------------------


def _bool(v: Any, where: str) -> bool:
    if not isinstance(v, bool):
        raise DecodeError(f"{where}: expected true or false, got {type(v).__name__}")
    return v


def _counts(v: Any, where: str) -> dict[str, int]:
    d = _map(v, where)
    if len(d) > MAX_OBSTACLES:
        raise DecodeError(f"{where}: {len(d)} entries, more than the limit {MAX_OBSTACLES}")
    return {_str(k, f"{where} key"): _int(n, f"{where}[{k}]") for k, n in d.items()}


CLAIMS = ("", "checking", "pending", "held", "yielded")  # Health.claim


def _claim(v: Any) -> str:
    """Health.claim: one this version does not know (a newer one's) counts as holding the role, so
    the asker gives way rather than dropping the reply and taking the role beside it."""
    s = _str(v, "claim", max_len=32)
    return s if s in CLAIMS else "held"


@dataclass(frozen=True)
class Health(Message):
    """A process's own account (reply to a get on its health key): who it is, how long it has
    run, and the messages it refused (dropped) or let newer ones overtake (skipped), per key."""

    TYPE: ClassVar[str] = "Health"
    role: str
    id: str
    pid: int
    uptime_s: float
    dropped: dict[str, int] = field(default_factory=dict)
    skipped: dict[str, int] = field(default_factory=dict)
    ready: bool = False  # set up: everything it listens to is declared
    # one world, leader, follower per id (Bus.refuse_duplicate): "checking" while the process waits
    # for a token of its role to go, "pending" while it contends for the role, "held" once it keeps
    # it, "yielded" once it has given way (it waits for a rival to hold, then exits), "" for roles
    # several may run; a value
    # this version does not know is read as "held"
    claim: str = ""
    nonce: str = ""  # random, per process: decides between two started at the same moment

    def to_wire(self) -> dict[str, Any]:
        return {
            **self._head(),
            "role": self.role,
            "id": self.id,
            "pid": self.pid,
            "uptime_s": self.uptime_s,
            "dropped": dict(self.dropped),
            "skipped": dict(self.skipped),
            "ready": self.ready,
            "claim": self.claim,
            "nonce": self.nonce,
        }

    @classmethod
    def from_wire(cls, d: dict[str, Any]) -> Health:
        return cls(
            _str(_get(d, "role", ""), "role", max_len=64),
            _str(_get(d, "id", ""), "id", max_len=128),
            _int(_get(d, "pid", ""), "pid"),
            _num(_get(d, "uptime_s", ""), "uptime_s", 0.0),
            _counts(d.get("dropped", {}), "dropped"),
            _counts(d.get("skipped", {}), "skipped"),
            _bool(d.get("ready", False), "ready"),
            _claim(d.get("claim", "")),
            _str(d.get("nonce", ""), "nonce", max_len=64),
        )


TYPES: dict[str, type[Message]] = {
    c.TYPE: c
    for c in (
        Obstacle,
        ObstacleSet,
        WorldState,
        WorldEvent,
        VelocityCommand,
        Reference,
        LeaderStatus,
        PlanRequest,
        PlanReply,
        PlanError,
        Health,
    )
}
