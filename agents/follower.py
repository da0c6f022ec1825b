"""A follower process (agent K >= 1): the core's barrier controller, run on every world state.

It tracks `leader + offset` of the waypoint the leader is heading to (from the leader's status),
with neighbours taken from world state, so a formation switch moves each follower to the slot the
planner assigned it (slots are assigned to minimise travel when the plan is made) while the
barriers keep it clear of neighbours and obstacles. It holds still when the leader, its status or
its reference is lost.

A follower outside the plan's team (one that came back too far from the team to be taken in)
closes in on the team by itself, along a grid route round the obstacles (`formation.mission.CloseIn`),
until a team mate is within `formation.team.REJOIN_DISTANCE_M`; the leader waits for it meanwhile and then takes it in (agents/leader.py).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

import numpy as np

from agents.common import View, supervise
from formation.mission import CloseIn, follower_command
from formation.scenario import Scenario
from protocol.bus import Bus
from protocol.convert import check_reference, reference_arrays
from protocol.messages import LeaderStatus, ObstacleSet, Reference, VelocityCommand, WorldState

log = logging.getLogger("formation.follower")
LEADER_TIMEOUT_S = 1.0  # wall seconds without a leader status before the follower holds


class Follower:
    def __init__(self, bus: Bus, sc: Scenario, agent: int) -> None:
        if not 1 <= agent < sc.n:
            raise ValueError(f"follower id must be in 1..{sc.n - 1} for scenario {sc.name!r} (N = {sc.n}), got {agent}")
        self.bus, self.sc, self.id = bus, sc, agent
        self.view = View(sc)
        self.ref: Reference | None = None
        self.offsets: np.ndarray | None = None
        self.status: LeaderStatus | None = None
        self.status_at = -1e9
        self.leader_alive = False
        self.holding_reason = "waiting for the leader"
        self.doing = ""  # what it did at the last world state, for the log (`agents.common.supervise`)
        self.outside: tuple[int, ...] | None = None  # the plan's team, while this follower is not in it
        self.closing = CloseIn(agent)
        self._lock = threading.Lock()
        self.commands = 0
        k = bus.keys
        self.cmd_key = k.cmd(agent)
        bus.subscribe(k.obstacle_set, ObstacleSet, lambda _k, m: self._locked(lambda: self.view.on_obstacle_set(m)))
        bus.subscribe(k.reference, Reference, lambda _k, m: self._on_reference(m))
        bus.subscribe(k.status, LeaderStatus, lambda _k, m: self._on_status(m))
        bus.watch_alive(self._on_alive)
        s = bus.get_one(k.obstacle_set, ObstacleSet, timeout_s=2.0)
        if s is not None:
            self._locked(lambda: self.view.on_obstacle_set(s))
        r = bus.get_one(k.reference, Reference, timeout_s=1.0)
        if r is not None:
            self._on_reference(r)
        bus.subscribe_latest(k.state, WorldState, lambda _k, m: self._on_state(m))

    def _locked(self, fn: Callable[[], object]) -> None:
        with self._lock:
            fn()

    def _on_alive(self, role: str, ident: str, alive: bool) -> None:
        if role == "leader":
            self.leader_alive = alive
            if not alive and self.status is not None and self.status.state == "reached":
                log.info("leader stopped after the goal was reached: holding")
            elif not alive:
                log.warning("leader lost: holding")

    def _on_reference(self, ref: Reference) -> None:
        why = check_reference(ref, self.sc.n)
        if why:
            return self.bus.drop(self.bus.keys.reference, why)
        _, offs = reference_arrays(ref)
        with self._lock:
            self.ref, self.offsets = ref, offs
        log.info("reference %s: %d waypoints", ref.plan_id, len(ref.waypoints))

    def _on_status(self, st: LeaderStatus) -> None:
        with self._lock:
            self.status, self.status_at = st, time.monotonic()
            missed = bool(st.plan_id) and (self.ref is None or self.ref.plan_id != st.plan_id)
        if missed:  # published while this follower was away (a cut link, a late start): ask the leader
            self.bus.ask(self.bus.keys.reference, Reference, self._on_asked_reference)

    def _on_asked_reference(self, ref: Reference) -> None:
        """A reference asked for: taken only while it is the plan the leader's status names and not
        already held (an answer overtaken by a newer plan is not taken over it)."""
        with self._lock:
            held = self.ref.plan_id if self.ref is not None else None
            wanted = self.status is not None and ref.plan_id == self.status.plan_id and ref.plan_id != held
        if wanted:
            self._on_reference(ref)

    def target(self) -> np.ndarray | None:
        """Active slots (N, 2), or None (hold) with the reason in holding_reason; `outside` is then
        the plan's team when this follower is not in it (and closes in on it)."""
        st, ref = self.status, self.ref
        self.outside = None
        if not self.leader_alive:
            self.holding_reason = "no leader"
            return None
        if st is None or time.monotonic() - self.status_at > LEADER_TIMEOUT_S:
            self.holding_reason = "no leader status"
            return None
        if st.state not in ("executing", "holding", "reached", "planning") or ref is None or self.offsets is None:
            self.holding_reason = f"leader {st.state}"
            return None
        if st.plan_id != ref.plan_id:
            self.holding_reason = f"reference {st.plan_id} not received yet"
            return None
        if self.id not in ref.agents:
            self.holding_reason = f"not in the team of plan {ref.plan_id}"
            self.outside = ref.agents
            return None
        self.view.set_team(ref.agents)
        return self.offsets[min(st.waypoint, len(self.offsets) - 1)]

    def _on_state(self, ws: WorldState) -> None:
        with self._lock:
            if not self.view.on_state(ws):
                return
            x = self.view.x
            assert x is not None
            tau = self.target()
            u = np.zeros(2)
            if tau is not None:
                x = self.view.x  # the team's positions: the team may have changed with the plan
                assert x is not None
                u = follower_command(self.view.team.index(self.id), x, tau, self.view.model, self.view.horizon)
                self.doing = f"following plan {self.ref.plan_id if self.ref else '?'}"
            elif self.outside is not None and self.view.x_all is not None:
                u = self.closing.command(self.view.x_all, self.outside, self.view.bare, self.view.horizon)
                self.doing = f"closing in on the team {list(self.outside)} ({self.holding_reason})"
            else:
                self.doing = f"holding: {self.holding_reason}"
            tick = self.view.tick
            plan_id = self.ref.plan_id if tau is not None and self.ref is not None else ""
        self.bus.put(self.cmd_key, VelocityCommand(self.id, tick, (float(u[0]), float(u[1])), plan_id))
        self.commands += 1


def run(bus: Bus, sc: Scenario, agent: int) -> int:
    f = Follower(bus, sc, agent)
    bus.mark_ready()
    log.info("follower %d of %r ready", agent, sc.name)
    return supervise(bus, f.view, log, lambda: f.doing)
