"""What both agent processes keep from the bus: positions, the obstacle set, the team."""

from __future__ import annotations

import dataclasses
import logging
import threading
import time
from collections.abc import Callable

import numpy as np

from formation.control import Model
from formation.geometry import Box, World
from formation.scenario import Scenario
from formation.team import robot_boxes
from protocol.bus import Bus
from protocol.convert import to_box
from protocol.exits import EXIT_BAD_INPUT
from protocol.messages import ObstacleSet, WorldState

STRAY_MOVE_M = 0.02  # a robot outside the team that moved this far is re-placed in the controller's world
NO_WORLD_S = 5.0  # wall seconds without a world state before an agent says so in its log
REMIND_S = 30.0  # ... and again this often while it lasts
MISMATCH_S = 3.0  # wall seconds the world must look like another scenario's (no message saying otherwise) before an agent exits


class View:
    """An agent's picture of the team and the world, updated from world state and the obstacle set.

    `team` lists the agents of the formation (leader first; the current plan's agents); `x` holds
    their positions in that order and `x_all` every robot's by id. Robots outside the team (lost
    followers, which the world keeps where they stopped, and followers closing in on the team) are
    obstacles in `model`'s world, so the barrier controller keeps clear of them; `obstacles` holds
    only the world's obstacle set, and `bare` is the model with only those.
    """

    def __init__(self, sc: Scenario) -> None:
        self.sc = sc
        self.n = sc.n
        self.model: Model = sc.model
        self.bare: Model = sc.model  # the obstacle set alone: for a robot outside the team (every robot its neighbour)
        self.revision = -1
        self.obstacle_epoch = -1
        self.obstacles: dict[str, Box] = {}
        self.team: tuple[int, ...] = tuple(range(self.n))
        self.x_all: np.ndarray | None = None
        self.x: np.ndarray | None = None
        self.epoch = -1
        self.t = 0.0
        self.tick = -1
        self.dt = 0.02
        self.horizon = 0.1  # how long a command may act (the world's command time-to-live): safety is checked over it
        self.lock = threading.Lock()
        self._strays_at: np.ndarray | None = None
        self.state_at: float | None = None  # wall clock (monotonic) of the last usable world state
        # why the world is not this scenario's ("robots" / "bounds" / "content" -> (since, why)); a message that
        # matches clears it, so a lie now and then among the world's own messages ends nothing
        self._mismatch: dict[str, tuple[float, str]] = {}

    def _mismatched(self, what: str, why: str) -> None:
        self._mismatch.setdefault(what, (time.monotonic(), why))

    def _matched(self, what: str) -> None:
        self._mismatch.pop(what, None)

    def mismatch(self, held_s: float = 0.0) -> str | None:
        """Why the world is not this process's scenario, once no message has said otherwise for held_s."""
        now = time.monotonic()
        kept = list(self._mismatch.values())  # (the bus's threads change it meanwhile)
        return next((why for since, why in kept if now - since >= held_s), None)

    @property
    def strays(self) -> tuple[int, ...]:
        """Robots in the world that are not in the team."""
        return tuple(i for i in range(self.n) if i not in self.team)

    def on_state(self, st: WorldState) -> bool:
        """Take a world state; False when it is not usable (an older tick of the same world run, or
        agents missing). A new world epoch (the world restarted) starts the tick count afresh."""
        n = self.n
        if len(st.agents) != n:
            self._mismatched(
                "robots",
                f"the world simulates {len(st.agents)} robots, but this process's scenario {self.sc.name!r} has {n}:"
                " start every process of a fleet with the same scenario",
            )
            return False
        if st.epoch != self.epoch:
            self.epoch, self.tick = st.epoch, -1
        if st.tick <= self.tick:
            return False
        x = np.zeros((n, 2))
        seen = 0
        for a in st.agents:
            if a.id < n:
                x[a.id] = a.p
                seen += 1
        if seen != n:
            return False
        if self.tick >= 0 and st.tick > self.tick and st.t > self.t:
            self.dt = (st.t - self.t) / (st.tick - self.tick)
        self.x_all, self.t, self.tick = x, st.t, st.tick
        self.state_at = time.monotonic()
        self._matched("robots")
        self.x = x[list(self.team)]
        self.horizon = max(self.dt, st.cmd_ttl_s)
        strays = list(self.strays)
        if strays and (self._strays_at is None or float(np.max(np.abs(x[strays] - self._strays_at))) > STRAY_MOVE_M):
            self._rebuild()
        return True

    def set_team(self, team: tuple[int, ...]) -> None:
        if team == self.team:
            return
        self.team = team
        if self.x_all is not None:
            self.x = self.x_all[list(team)]
        self._rebuild()

    def on_obstacle_set(self, s: ObstacleSet) -> bool:
        """Adopt a newer obstacle set (rebuilding the controller's world); False if not newer."""
        mine = self.sc.world.bounds
        if np.allclose(np.asarray(s.bounds, dtype=float), np.asarray(mine, dtype=float), atol=1e-6):
            self._matched("bounds")
        else:
            self._mismatched(
                "bounds",
                f"the world's bounds are {[list(b) for b in s.bounds]}, but this process's scenario {self.sc.name!r} has"
                f" {[list(b) for b in mine]}: start every process of a fleet with the same scenario",
            )
        if s.scenario_digest and self.sc.digest and s.scenario_digest != self.sc.digest:
            self._mismatched(
                "content",
                f"the world runs scenario {s.scenario!r} from a file whose content differs from this process's scenario"
                f" {self.sc.name!r} (digest {s.scenario_digest} against {self.sc.digest}): start every process of a fleet"
                " with the same scenario file",
            )
        else:
            self._matched("content")
        if s.revision <= self.revision and self.revision >= 0 and s.epoch == self.obstacle_epoch:
            return False
        self.obstacle_epoch = s.epoch  # a restarted world counts revisions afresh
        boxes = tuple(to_box(o) for o in s.obstacles)
        self.obstacles = {b.id: b for b in boxes}
        self.revision = s.revision
        self.bare = dataclasses.replace(self.model, world=World(self.sc.world.bounds, boxes, self.sc.world.robot))
        self._rebuild()
        return True

    def stray_boxes(self) -> tuple[Box, ...]:
        """The robots outside the team as obstacle boxes (where they stand now)."""
        if self.x_all is None:
            return ()
        return robot_boxes(self.strays, self.x_all, self.sc.world.robot)

    def _rebuild(self) -> None:
        strays = list(self.strays)
        self._strays_at = None if self.x_all is None or not strays else self.x_all[strays].copy()
        world = World(self.sc.world.bounds, (*self.obstacles.values(), *self.stray_boxes()), self.sc.world.robot)
        self.model = dataclasses.replace(self.model, world=world)

    def changed_since(self, before: dict[str, Box]) -> tuple[Box, ...]:
        """Obstacles added or changed since the snapshot `before` (id -> box)."""
        return tuple(b for oid, b in self.obstacles.items() if before.get(oid) != b)


def supervise(bus: Bus, view: View, log: logging.Logger, doing: Callable[[], str]) -> int:
    """An agent process's main thread until it is told to stop: says in the log what the process
    is doing or waits for (`doing()`, looked at every second, logged when it has changed and held
    for two looks, so a moment's hold is not logged), warns when no world state comes (a world
    that is not running, or runs on another fleet or router) and again every REMIND_S while it
    lasts, and ends the process (exit 2) when the world has looked like another scenario's (its
    robot count, bounds or file content) for MISMATCH_S with no message saying otherwise."""
    started = time.monotonic()
    said, seen, warned_at = "", "", -1e9
    where = f"fleet {bus.keys.fleet!r} on {', '.join(bus.opts.connect) or 'the configured router'}"
    while not bus.stop.wait(1.0):
        if (why := view.mismatch(MISMATCH_S)) is not None:
            log.error("%s", why)
            return EXIT_BAD_INPUT
        now = time.monotonic()
        quiet = now - (view.state_at if view.state_at is not None else started)
        if quiet >= NO_WORLD_S and now - warned_at >= REMIND_S:
            warned_at = now
            since = "yet" if view.state_at is None else "since the last one"
            log.warning("no world state for %.0f s (%s) on %s: is the world running there?", quiet, since, where)
        elif quiet < NO_WORLD_S:
            warned_at = -1e9
        now_doing = doing()
        if now_doing != said and now_doing == seen:
            log.info("%s", now_doing)
            said = now_doing
        seen = now_doing
    return 0
