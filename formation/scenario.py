"""TOML scenario format -> core dataclasses, with errors naming the source, the field and the reason.

Pure: `loads(text, source)` parses text; reading the file is the caller's job.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import tomllib
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np
from numpy.typing import NDArray

from formation.control import Model
from formation.geometry import Box, World
from formation.params import MAX_AGENTS, SEED_MAX, ControlParams, Robot, Safety, Weights, check_grid
from formation.planning.astar import AStarOptions
from formation.planning.problem import Problem
from formation.planning.rrtstar import RRTStarOptions
from formation.shapes import SHAPES, Formation, from_offsets, make, validate


class ScenarioError(ValueError):
    """A scenario that cannot be used: says which file, which field and why."""

    def __init__(self, source: str, where: str, reason: str) -> None:
        self.source, self.where, self.reason = source, where, reason
        super().__init__(f"{source}: {where}: {reason}" if where else f"{source}: {reason}")


@dataclass(frozen=True)
class PlannerSettings:
    algorithm: str = "astar"
    time_limit_s: float = 10.0
    seed: int = 0
    astar: AStarOptions = field(default_factory=AStarOptions)
    rrtstar: RRTStarOptions = field(default_factory=RRTStarOptions)


@dataclass(frozen=True)
class Recipe:
    """How a library formation was made, so it can be rebuilt for a smaller team: a library shape
    (`shape`, `spacing`, `yaw`), or explicit offsets (the first m rows are kept)."""

    name: str
    shape: str | None = None
    spacing: float = 1.0
    yaw: float = 0.0
    offsets: tuple[tuple[float, float], ...] = ()

    def build(self, m: int) -> Formation:
        if self.shape is not None:
            return make(self.shape, m, self.spacing, self.yaw, name=self.name)
        if m > len(self.offsets):
            raise ValueError(f"formation {self.name!r} lists {len(self.offsets)} offsets, fewer than {m} agents")
        return from_offsets(self.name, [list(o) for o in self.offsets[:m]])


@dataclass(frozen=True, eq=False)
class Scenario:
    name: str
    description: str
    model: Model
    weights: Weights
    library: tuple[Formation, ...]
    start: tuple[float, float]
    start_formation: str
    goal: tuple[float, float]
    goal_formation: str | None
    goal_tolerance: float
    min_scale: float
    planner: PlannerSettings
    recipes: tuple[Recipe, ...] = ()  # one per library formation, in library order
    digest: str = ""  # of the file's content (`digest`): "" for a scenario built in code

    @property
    def world(self) -> World:
        return self.model.world

    @property
    def n(self) -> int:
        return self.library[0].n

    def start_positions(self) -> NDArray[np.float64]:
        """Where the robots stand when the mission begins (N, 2): the start formation's slots around
        the leader's start."""
        f = self.library[[g.name for g in self.library].index(self.start_formation)]
        return np.asarray(self.start, dtype=float)[None] + f.offsets

    def for_team(self, m: int) -> Scenario:
        """The same mission for a team of m <= n agents (followers lost): every library formation
        rebuilt for m agents, those no longer valid dropped. m = 1 leaves the leader alone in a
        one-slot formation. ValueError when no formation fits m agents."""
        if m == self.n:
            return self
        if not 1 <= m <= self.n:
            raise ValueError(f"a team of {m} agents is not possible for scenario {self.name!r} (1..{self.n})")
        if m == 1:
            solo = from_offsets(self.start_formation, [[0.0, 0.0]])
            return dataclasses.replace(self, library=(solo,), goal_formation=None, recipes=())
        library, why = [], []
        for rc in self.recipes:
            try:
                f = rc.build(m)
                validate(f, self.model.safety, self.world.robot)
                library.append(f)
            except ValueError as e:
                why.append(str(e))
        if not library:
            raise ValueError(f"no formation of scenario {self.name!r} is valid for {m} agents: {'; '.join(why) or 'no recipes'}")
        names = [f.name for f in library]
        start = self.start_formation if self.start_formation in names else names[0]
        goal = self.goal_formation if self.goal_formation in names else None
        return dataclasses.replace(
            self,
            library=tuple(library),
            start_formation=start,
            goal_formation=goal,
            recipes=tuple(rc for rc in self.recipes if rc.name in names),
        )

    def problem(self, start: tuple[float, float] | None = None, followers: Any = None) -> Problem:
        return Problem(
            self.model,
            self.weights,
            self.library,
            start or self.start,
            self.start_formation,
            self.goal,
            self.goal_formation,
            self.goal_tolerance,
            self.min_scale,
            None if followers is None else np.asarray(followers, dtype=float),
        )


_TOP = {"scenario", "world", "team", "safety", "weights", "control", "formations", "mission", "planner"}


class _Reader:
    def __init__(self, source: str) -> None:
        self.source = source

    def fail(self, where: str, reason: str) -> ScenarioError:
        return ScenarioError(self.source, where, reason)

    def fail_in(self, section: str, e: ValueError) -> ScenarioError:
        """A section's check failed (the core's message names the field as `section.field ...` or
        says `section needs a op b`): the error names that field, not the section twice."""
        head, _, rest = str(e).partition(" ")
        if head.startswith(section + ".") and rest:
            return self.fail(head, rest)
        if head == section and rest.startswith("needs "):
            return self.fail(f"{section}.{rest.removeprefix('needs ').split(' ', 1)[0]}", rest)
        return self.fail(section, str(e))

    def table(self, d: dict[str, Any], key: str, where: str, allowed: set[str] | None = None) -> dict[str, Any]:
        v = d.get(key, {})
        if not isinstance(v, dict):
            raise self.fail(f"{where}{key}", f"must be a table, got {type(v).__name__}")
        if allowed is not None:
            extra = sorted(set(v) - allowed)
            if extra:
                raise self.fail(f"{where}{key}.{extra[0]}", f"unknown field (known: {', '.join(sorted(allowed))})")
        return v

    def num(
        self,
        d: dict[str, Any],
        key: str,
        where: str,
        default: float | None = None,
        *,
        lo: float | None = None,
        lo_open: bool = False,
        hi: float | None = None,
    ) -> float:
        if key not in d:
            if default is None:
                raise self.fail(f"{where}{key}", "is required")
            return default
        v = d[key]
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise self.fail(f"{where}{key}", f"must be a finite number, got {v!r}")
        if lo is not None and (v <= lo if lo_open else v < lo):
            raise self.fail(f"{where}{key}", f"must be {'>' if lo_open else '>='} {lo}, got {v}")
        if hi is not None and v > hi:
            raise self.fail(f"{where}{key}", f"must be <= {hi}, got {v}")
        return float(v)

    def integer(self, d: dict[str, Any], key: str, where: str, default: int | None = None, lo: int = 0, hi: int | None = None) -> int:
        if key not in d:
            if default is None:
                raise self.fail(f"{where}{key}", "is required")
            return default
        v = d[key]
        if isinstance(v, bool) or not isinstance(v, int) or v < lo:
            raise self.fail(f"{where}{key}", f"must be an integer >= {lo}, got {v!r}")
        if hi is not None and v > hi:
            raise self.fail(f"{where}{key}", f"must be at most {hi}, got {v}")
        return int(v)

    def vec(self, v: Any, n: int, where: str, positive: bool = False) -> tuple[float, ...]:
        if v is None:
            raise self.fail(where, f"is required (a list of {n} numbers)")
        if not isinstance(v, list) or len(v) != n:
            raise self.fail(where, f"must be a list of {n} numbers, got {v!r}")
        for x in v:
            if isinstance(x, bool) or not isinstance(x, int | float) or not math.isfinite(x):
                raise self.fail(where, f"must contain finite numbers, got {v!r}")
            if positive and x <= 0:
                raise self.fail(where, f"entries must be > 0, got {v!r}")
        return tuple(float(x) for x in v)

    def flag(self, d: dict[str, Any], key: str, where: str, default: bool) -> bool:
        v = d.get(key, default)
        if not isinstance(v, bool):
            raise self.fail(f"{where}{key}", f"must be true or false, got {v!r}")
        return v

    def string(self, d: dict[str, Any], key: str, where: str, default: str | None = None) -> str:
        if key not in d:
            if default is None:
                raise self.fail(f"{where}{key}", "is required")
            return default
        v = d[key]
        if not isinstance(v, str) or not v:
            raise self.fail(f"{where}{key}", f"must be a non-empty string, got {v!r}")
        return v


def _random_boxes(r: _Reader, spec: dict[str, Any], bounds: tuple[tuple[float, float], tuple[float, float]]) -> list[Box]:
    w = "world.random_boxes."
    count = r.integer(spec, "count", w)
    seed = r.integer(spec, "seed", w, 0)
    smin, smax = r.vec(spec.get("size", [1.0, 3.0]), 2, w + "size", positive=True)
    if smax < smin:
        raise r.fail(w + "size", f"must be [min, max] with max >= min, got {[smin, smax]}")
    height = r.num(spec, "height", w, 2.0, lo=0, lo_open=True)
    region_raw = spec.get("region", [list(bounds[0]), list(bounds[1])])
    if not isinstance(region_raw, list) or len(region_raw) != 2:
        raise r.fail(w + "region", "must be [[xmin, ymin], [xmax, ymax]]")
    (rx0, ry0), (rx1, ry1) = (r.vec(region_raw[0], 2, w + "region"), r.vec(region_raw[1], 2, w + "region"))
    if not (rx1 >= rx0 and ry1 >= ry0):
        raise r.fail(w + "region", f"must be [[xmin, ymin], [xmax, ymax]] with max >= min, got {region_raw}")
    keep_raw = spec.get("keep_clear", [])
    if not isinstance(keep_raw, list):
        raise r.fail(w + "keep_clear", f"must be a list of [x, y, r] discs, got {keep_raw!r}")
    keep = [r.vec(k, 3, w + "keep_clear") for k in keep_raw]
    rotate = r.flag(spec, "yaw", w, True)
    rng = np.random.default_rng(seed)
    out: list[Box] = []
    tries = 0
    while len(out) < count and tries < 100 * max(count, 1):
        tries += 1
        sx, sy = rng.uniform(smin, smax, 2)
        cx, cy = rng.uniform(rx0, rx1), rng.uniform(ry0, ry1)
        yaw = float(rng.uniform(0, math.pi)) if rotate else 0.0
        rad = 0.5 * math.hypot(sx, sy)
        if any(math.hypot(cx - kx, cy - ky) < kr + rad for kx, ky, kr in keep):
            continue
        out.append(Box(f"rand-{len(out)}", (float(cx), float(cy), height / 2), (float(sx), float(sy), height), yaw))
    return out


MAX_NAME = 128  # characters of a scenario's name (ObstacleSet.scenario carries it; its decoder's limit)


def _canon(v: Any) -> Any:
    """A TOML value with every number as a float (20 and 20.0 are the same value)."""
    if isinstance(v, dict):
        return {k: _canon(x) for k, x in v.items()}
    if isinstance(v, list):
        return [_canon(x) for x in v]
    if isinstance(v, int) and not isinstance(v, bool):
        return float(v)
    return v


def digest(doc: dict[str, Any]) -> str:
    """A scenario document's fingerprint: the same for the same values however they are written
    (comments, spacing, key order, 20 or 20.0), different when a value differs or a default is
    written out in one copy only. Processes of one fleet compare it to catch a copy edited in one
    place only."""
    canon = json.dumps(_canon(doc), sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(canon.encode()).hexdigest()[:16]


def loads(text: str, source: str = "<scenario>") -> Scenario:
    """Parse a TOML scenario. Raises ScenarioError (a ValueError) naming source, field and reason."""
    r = _Reader(source)
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise r.fail("", f"not valid TOML: {e}") from None
    extra = sorted(set(doc) - _TOP)
    if extra:
        raise r.fail(extra[0], f"unknown section (known: {', '.join(sorted(_TOP))})")
    meta = r.table(doc, "scenario", "", {"name", "description"})
    name = r.string(meta, "name", "scenario.", source.rsplit("/", 1)[-1].removesuffix(".toml"))
    if len(name) > MAX_NAME:
        where = "scenario.name" if "name" in meta else "scenario.name (the file's name, as none is given)"
        raise r.fail(where, f"{len(name)} characters, more than {MAX_NAME}: every process sends it with the obstacle set")
    description = meta.get("description", "")
    if not isinstance(description, str):
        raise r.fail("scenario.description", f"must be a string, got {description!r}")

    team = r.table(doc, "team", "", {"n", "robot_size"})
    n = r.integer(team, "n", "team.", lo=2, hi=MAX_AGENTS)
    robot = Robot(r.vec(team.get("robot_size", list(Robot().size)), 3, "team.robot_size", positive=True))  # type: ignore[arg-type]

    wt = r.table(doc, "world", "", {"bounds", "obstacles", "random_boxes"})
    braw = wt.get("bounds")
    if not isinstance(braw, list) or len(braw) != 2:
        raise r.fail("world.bounds", "is required as [[xmin, ymin], [xmax, ymax]]")
    b0, b1 = r.vec(braw[0], 2, "world.bounds[0]"), r.vec(braw[1], 2, "world.bounds[1]")
    if not (b1[0] > b0[0] and b1[1] > b0[1]):
        raise r.fail("world.bounds", f"max must exceed min, got {braw}")
    bounds = ((b0[0], b0[1]), (b1[0], b1[1]))
    obstacles: list[Box] = []
    oraw = wt.get("obstacles", [])
    if not isinstance(oraw, list):
        raise r.fail("world.obstacles", "must be a list of tables")
    first_of: dict[str, int] = {}  # id -> the index of the obstacle that has it
    for i, o in enumerate(oraw):
        where = f"world.obstacles[{i}]"
        if not isinstance(o, dict):
            raise r.fail(where, "must be a table with id, center, size")
        extra = sorted(set(o) - {"id", "center", "size", "yaw"})
        if extra:
            raise r.fail(f"{where}.{extra[0]}", "unknown field (known: center, id, size, yaw)")
        oid = r.string(o, "id", where + ".", f"box-{i}")
        if oid in first_of:
            given = "" if "id" in o else f" (the default of an obstacle without an id: box-{i})"
            raise r.fail(f"{where}.id", f"{oid!r}{given} is already the id of world.obstacles[{first_of[oid]}] (ids must differ)")
        first_of[oid] = i
        center = r.vec(o.get("center"), 3, where + ".center")
        size = r.vec(o.get("size"), 3, where + ".size", positive=True)
        yaw = r.num(o, "yaw", where + ".", 0.0)
        obstacles.append(Box(oid, center, size, yaw))  # type: ignore[arg-type]
    if "random_boxes" in wt:
        obstacles.extend(
            _random_boxes(
                r, r.table(wt, "random_boxes", "world.", {"count", "seed", "size", "height", "region", "keep_clear", "yaw"}), bounds
            )
        )
    try:
        world = World(bounds, tuple(obstacles), robot)
    except ValueError as e:
        raise r.fail("world", str(e)) from None

    st = r.table(doc, "safety", "", {"r_c", "d_s", "d_c", "r_s", "o_s"})
    d = Safety()
    values = {k: r.num(st, k, "safety.", getattr(d, k), lo=0, lo_open=True) for k in ("r_c", "d_s", "d_c", "r_s", "o_s")}
    try:
        safety = Safety(**values)
    except ValueError as e:
        raise r.fail_in("safety", e) from None
    wraw = r.table(doc, "weights", "", {"formation", "obstacle", "switch", "length"})
    dw = Weights()
    wkw = {k: r.num(wraw, k, "weights.", getattr(dw, k), lo=0) for k in ("formation", "obstacle", "switch", "length")}
    try:
        weights = Weights(**wkw)
    except ValueError as e:
        raise r.fail_in("weights", e) from None
    cfields = {f.name for f in fields(ControlParams)}
    craw = r.table(doc, "control", "", cfields)
    dc = ControlParams()
    ckw: dict[str, Any] = {}
    for k in craw:
        if isinstance(getattr(dc, k), str):
            ckw[k] = r.string(craw, k, "control.")
        elif isinstance(getattr(dc, k), int):
            ckw[k] = r.integer(craw, k, "control.")
        else:
            ckw[k] = r.num(craw, k, "control.")
    try:
        control = ControlParams(**ckw)
    except ValueError as e:
        raise r.fail_in("control", e) from None
    try:
        model = Model(world, safety, control)
    except ValueError as e:
        raise r.fail("safety.d_c", str(e)) from None

    ft = r.table(doc, "formations", "", {"spacing", "allowed", "min_scale", "define"})
    spacing = r.num(ft, "spacing", "formations.", safety.d_c, lo=0, lo_open=True)
    min_scale = r.num(ft, "min_scale", "formations.", 1.0, lo=0, lo_open=True, hi=1.0)
    defined: dict[str, Formation] = {}
    recipe: dict[str, Recipe] = {}
    draw = ft.get("define", [])
    if not isinstance(draw, list):
        raise r.fail("formations.define", "must be a list of tables")
    for i, fd in enumerate(draw):
        where = f"formations.define[{i}]"
        if not isinstance(fd, dict):
            raise r.fail(where, "must be a table")
        extra = sorted(set(fd) - {"name", "shape", "offsets", "spacing", "yaw"})
        if extra:
            raise r.fail(f"{where}.{extra[0]}", "unknown field (known: name, offsets, shape, spacing, yaw)")
        fname = r.string(fd, "name", where + ".")
        if fname in defined:
            raise r.fail(f"{where}.name", f"{fname!r} is defined twice (names must differ)")
        if "offsets" in fd and ({"shape", "spacing", "yaw"} & set(fd)):
            both = sorted({"shape", "spacing", "yaw"} & set(fd))
            raise r.fail(where, f"give either offsets or shape (with spacing, yaw), not both: it has offsets and {', '.join(both)}")
        if fname in SHAPES and fd.get("shape") != fname:
            made = "explicit offsets" if "offsets" in fd else f"shape {fd.get('shape')!r}"
            raise r.fail(
                f"{where}.name",
                f"{fname!r} is the name of a library shape, and this one has {made}: give it a name of its own"
                f" (a library name may be defined only as that shape, to change its spacing or yaw)",
            )
        deg = fd.get("yaw")
        if isinstance(deg, int | float) and abs(deg) > 2 * math.pi:
            raise r.fail(f"{where}.yaw", f"{deg!r} is more than 2π: yaw is in radians ({deg!r}° would be {math.radians(deg):.4f})")
        try:
            if "offsets" in fd:
                offs = fd["offsets"]
                if not isinstance(offs, list) or len(offs) != n:
                    raise r.fail(
                        where + ".offsets",
                        f"must list {n} [dx, dy] pairs (team.n = {n}), got {len(offs) if isinstance(offs, list) else offs!r}",
                    )
                rows = [r.vec(o, 2, f"{where}.offsets") for o in offs]
                f = from_offsets(fname, [list(o) for o in rows])
                recipe[fname] = Recipe(fname, offsets=tuple((o[0], o[1]) for o in rows))
            else:
                shape = r.string(fd, "shape", where + ".")
                sp, yaw = r.num(fd, "spacing", where + ".", spacing, lo=0, lo_open=True), r.num(fd, "yaw", where + ".", 0.0)
                f = make(shape, n, sp, yaw, name=fname)
                recipe[fname] = Recipe(fname, shape, sp, yaw)
        except ScenarioError:
            raise
        except ValueError as e:
            raise r.fail(where, str(e)) from None
        defined[fname] = f
    allowed = ft.get("allowed", sorted(defined) if defined else ["circle", "rectangle", "column"])
    if not isinstance(allowed, list) or not allowed or not all(isinstance(a, str) for a in allowed):
        raise r.fail("formations.allowed", f"must be a non-empty list of formation names, got {allowed!r}")
    library: list[Formation] = []
    for a in allowed:
        if a in defined:
            f = defined[a]
        elif a in SHAPES:
            f = make(a, n, spacing)
            recipe[a] = Recipe(a, a, spacing)
        else:
            raise r.fail(
                "formations.allowed",
                f"unknown formation {a!r} (library shapes: {', '.join(sorted(SHAPES))}; defined: {', '.join(sorted(defined)) or 'none'})",
            )
        try:
            validate(f, safety, robot)
        except ValueError as e:
            raise r.fail(f"formations.allowed ({a})", str(e)) from None
        library.append(f)

    mt = r.table(doc, "mission", "", {"start", "start_formation", "goal", "goal_formation", "goal_tolerance"})
    start = r.vec(mt.get("start"), 2, "mission.start")
    goal = r.vec(mt.get("goal"), 2, "mission.goal")
    (cx0, cy0), (cx1, cy1) = world.centre_box()
    for key, p in (("start", start), ("goal", goal)):
        if not world.in_bounds(np.asarray(p)):
            raise r.fail(
                f"mission.{key}",
                f"the leader at {list(p)} would not stand inside the world bounds {[list(b) for b in bounds]}"
                f" (its centre must be within [{cx0:g}, {cx1:g}] x [{cy0:g}, {cy1:g}] for the robot's footprint)",
            )
    names = [f.name for f in library]
    start_formation = r.string(mt, "start_formation", "mission.", names[0])
    if start_formation not in names:
        raise r.fail("mission.start_formation", f"{start_formation!r} is not an allowed formation ({', '.join(names)})")
    goal_formation = mt.get("goal_formation")
    if goal_formation is not None and goal_formation not in names:
        raise r.fail("mission.goal_formation", f"{goal_formation!r} is not an allowed formation ({', '.join(names)})")

    pt = r.table(doc, "planner", "", {"algorithm", "time_limit_s", "seed", "resolution", "scales", "heuristic_weight", "rrtstar"})
    algorithm = r.string(pt, "algorithm", "planner.", "astar")
    if algorithm not in ("astar", "rrtstar"):
        raise r.fail("planner.algorithm", f"must be 'astar' or 'rrtstar', got {algorithm!r}")
    resolution = r.num(pt, "resolution", "planner.", 0.5, lo=0, lo_open=True)
    try:
        check_grid(bounds, resolution)
    except ValueError as e:
        raise r.fail("planner.resolution", str(e)) from None
    goal_tolerance = r.num(mt, "goal_tolerance", "mission.", resolution, lo=0, lo_open=True)
    rraw = r.table(pt, "rrtstar", "planner.", {f.name for f in fields(RRTStarOptions)})
    if "seed" in rraw:
        raise r.fail("planner.rrtstar.seed", "the seed is set as planner.seed (it seeds RRT*; `formation plan --seed` overrides it)")
    rdef = RRTStarOptions()
    rkw: dict[str, Any] = {}
    for k in rraw:
        cur = getattr(rdef, k)
        if isinstance(cur, bool):
            rkw[k] = r.flag(rraw, k, "planner.rrtstar.", cur)
        elif isinstance(cur, int):
            rkw[k] = r.integer(rraw, k, "planner.rrtstar.")
        else:
            rkw[k] = r.num(rraw, k, "planner.rrtstar.")
    time_limit_s = r.num(pt, "time_limit_s", "planner.", 10.0, lo=0, lo_open=True)
    seed = r.integer(pt, "seed", "planner.", 0, hi=SEED_MAX)
    scales = r.integer(pt, "scales", "planner.", 1, lo=1)
    heuristic_weight = r.num(pt, "heuristic_weight", "planner.", 1.0, lo=1.0)
    try:
        planner = PlannerSettings(
            algorithm,
            time_limit_s,
            seed,
            AStarOptions(resolution=resolution, scales=scales, heuristic_weight=heuristic_weight),
            RRTStarOptions(**rkw, seed=seed),  # the scenario's one seed (planner.seed) is RRT*'s
        )
    except ValueError as e:
        raise r.fail("planner", str(e)) from None
    try:
        if planner.rrtstar.guide_bias > 0:
            check_grid(bounds, planner.rrtstar.guide_resolution, "guide grid")
    except ValueError as e:
        raise r.fail("planner.rrtstar.guide_resolution", str(e)) from None
    return Scenario(
        name,
        description,
        model,
        weights,
        tuple(library),
        (start[0], start[1]),
        start_formation,
        (goal[0], goal[1]),
        goal_formation,
        goal_tolerance,
        min_scale,
        planner,
        tuple(recipe[f.name] for f in library),
        digest(doc),
    )
