"""What both agent processes keep from the bus: positions, the obstacle set, the reference."""

from __future__ import annotations

import dataclasses
import threading

import numpy as np

from formation.control import Model
from formation.geometry import Box, World
from formation.scenario import Scenario
from protocol.convert import to_box
from protocol.messages import ObstacleSet, Reference, WorldState


class View:
    """An agent's picture of the team and the world, updated from world state and the obstacle set."""

    def __init__(self, sc: Scenario) -> None:
        self.sc = sc
        self.model: Model = sc.model
        self.revision = -1
        self.obstacles: dict[str, Box] = {}
        self.x: np.ndarray | None = None
        self.t = 0.0
        self.tick = -1
        self.dt = 0.02
        self.horizon = 0.1  # how long a command may act (the world's command time-to-live): safety is checked over it
        self.lock = threading.Lock()

    def on_state(self, st: WorldState) -> bool:
        """Take a world state; False when it is not usable (an older tick, or agents missing)."""
        n = self.sc.n
        if st.tick <= self.tick or len(st.agents) < n:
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
        self.x, self.t, self.tick = x, st.t, st.tick
        self.horizon = max(self.dt, st.cmd_ttl_s)
        return True

    def on_obstacle_set(self, s: ObstacleSet) -> bool:
        """Adopt a newer obstacle set (rebuilding the controller's world); False if not newer."""
        if s.revision <= self.revision and self.revision >= 0:
            return False
        boxes = tuple(to_box(o) for o in s.obstacles)
        world = World(self.sc.world.bounds, boxes, self.sc.world.robot)
        self.model = dataclasses.replace(self.model, world=world)
        self.obstacles = {b.id: b for b in boxes}
        self.revision = s.revision
        return True

    def changed_since(self, before: dict[str, Box]) -> tuple[Box, ...]:
        """Obstacles added or changed since the snapshot `before` (id -> box)."""
        return tuple(b for oid, b in self.obstacles.items() if before.get(oid) != b)


def check_reference(ref: Reference, n: int) -> str | None:
    """Why a reference cannot be used by this team, or None."""
    if len(ref.agents) != n or ref.agents != tuple(range(n)):
        return f"reference {ref.plan_id} is for agents {list(ref.agents)[:8]}..., this team is 0..{n - 1}"
    return None
