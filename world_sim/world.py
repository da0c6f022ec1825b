"""The world process: simulated time and ground truth.

Single-integrator robots with the speed limit, integrated at a fixed rate (50 Hz default) in real
time, `speed` times faster, or in lock step (a tick only when every live agent has answered the
last state, for deterministic tests). A robot whose command is stale is stopped. Obstacles arrive by
put/delete on `world/obstacles/<id>`; every change counts one revision, and the changes that came
in since the last tick are applied together before the next one: one rebuild of the collision
model, one snapshot and one `world/obstacle_set` with the newest revision, and an event per change
(so a burst of hundreds of puts costs a few ticks, not a stall of the simulation; a put of an
obstacle exactly as the world has it is no change). The set is also republished every second, for
late joiners. Collisions (FCL: robot boxes vs obstacle
boxes and vs each other) and the goal are published as events.

Restarts: every start is a new `epoch` (its start time in ms, carried by WorldState and
ObstacleSet) so agents take its ticks and revisions afresh. With a state file the world saves a
snapshot (time, tick, positions, obstacles) every few ticks and on every obstacle change, and a
restarted world resumes from it; without one it starts from the scenario.
"""

from __future__ import annotations

import logging
import math
import os
import queue
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import msgpack
import numpy as np

from formation.geometry import Box, FclWorld, World, warm_box
from formation.mission import collisions, integrate
from formation.scenario import Scenario
from protocol.bus import Bus
from protocol.codec import encode
from protocol.convert import to_box, to_obstacle
from protocol.messages import (
    MAX_OBSTACLES,
    AgentState,
    DecodeError,
    Obstacle,
    ObstacleSet,
    VelocityCommand,
    WorldEvent,
    WorldState,
    obstacle_detail,
)

log = logging.getLogger("formation.world")
APPLY_EVERY_S = 0.5  # wall seconds between the batches of a burst of obstacle changes
QUIET_S = 0.03  # wall seconds without a change after which the changes counted are applied (a burst has ended)
LOG_EACH_CHANGE = 10  # a batch of more changes is logged in one line (each one at debug level)
REFUSED_EVENTS_PER_S = 10  # obstacle_refused events a second at most, in a flood of puts beyond the limit


@dataclass(frozen=True)
class WorldOptions:
    rate_hz: float = 50.0
    speed: float = 1.0  # simulated seconds per wall second
    lockstep: bool = False
    stale_s: float = 0.1  # simulated seconds a command is applied; after that the robot stops
    lockstep_wait_s: float = 2.0  # wall seconds to wait for slow agents in lock step before ticking anyway
    max_time_s: float = math.inf  # simulated seconds, then the world exits
    state_file: Path | None = None  # snapshot kept here; a restarted world resumes from it
    snapshot_every_s: float = 0.2  # simulated seconds between snapshots
    obstacle_set_period_s: float = 1.0  # wall seconds between republications of the obstacle set

    def __post_init__(self) -> None:
        if not (math.isfinite(self.speed) and self.speed > 0):
            raise ValueError(f"--speed must be a finite number > 0 (simulated seconds per wall second), got {self.speed:g}")
        if not (math.isfinite(self.rate_hz) and self.rate_hz > 0):
            raise ValueError(f"--rate must be a finite number > 0 (ticks per simulated second), got {self.rate_hz:g}")


class SnapshotError(ValueError):
    """A state file that cannot be resumed from (names the file and the reason)."""


def _looks_like_text(path: Path) -> bool:
    """Does the file start like text (TOML, JSON, ...) rather than a msgpack snapshot (a binary map)?"""
    try:
        with open(path, "rb") as f:
            raw = f.read(256)
    except OSError:
        return False
    try:
        head = raw.decode("utf-8")
    except UnicodeDecodeError as e:
        if e.start < len(raw) - 3:  # not a character cut at the end of what was read: binary
            return False
        head = raw[: e.start].decode("utf-8")
    return bool(head.strip()) and all(c.isprintable() or c in "\t\r\n" for c in head)


class WorldSim:
    def __init__(self, bus: Bus, sc: Scenario, opts: WorldOptions) -> None:
        self.bus, self.sc, self.opts = bus, sc, opts
        self.dt = 1.0 / opts.rate_hz
        self.x = sc.start_positions()
        self.vel = np.zeros_like(self.x)
        self.n = self.x.shape[0]
        self.t, self.tick = 0.0, 0
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self.cmds: dict[int, tuple[int, np.ndarray]] = {}
        self.obstacles: dict[str, Box] = {b.id: b for b in sc.world.obstacles}
        self.revision = 0
        self.alive: set[int] = set()
        self._touching: set[tuple[int, ...]] = set()
        self.collision_count = 0
        self.goal_reached = False
        self.epoch = int(time.time() * 1000)
        self.resumed = False
        self._snapshot_warned = -1e9
        self._pending: list[tuple[str, str, int]] = []  # (event kind, obstacle id, revision) not yet applied
        self._set: ObstacleSet | None = None
        self._wired: dict[str, tuple[Box, Obstacle]] = {}
        self._changed_at = self._applied_at = -math.inf  # monotonic: the last change counted, the last applied
        self._refused_at, self._refused_quiet = -math.inf, 0  # puts refused at the obstacle limit (their events, rate-limited)
        # events go out in order from a thread of their own: a burst of thousands must not hold up a tick
        self._events: queue.SimpleQueue[WorldEvent | None] = queue.SimpleQueue()
        self._event_thread = threading.Thread(target=self._publish_events, name="events", daemon=True)
        self._event_thread.start()
        if opts.state_file is not None and opts.state_file.exists():
            self._resume(opts.state_file)
        self._rebuild()
        k = bus.keys
        bus.subscribe(k.cmd_all, VelocityCommand, self._on_cmd, inline=True)
        bus.subscribe(k.obstacles_any, Obstacle, self._on_obstacle, on_delete=self._on_obstacle_delete)
        bus.queryable(k.obstacles_all, self._on_get_obstacles)
        bus.queryable(k.obstacle_set, self._on_get_set)
        bus.watch_alive(self._on_alive)

    # --- obstacles ------------------------------------------------------------------------------
    def _rebuild(self) -> None:
        self.world = World(self.sc.world.bounds, tuple(self.obstacles.values()), self.sc.world.robot)
        self.fcl = FclWorld(self.world)

    def _wire(self, box: Box) -> Obstacle:
        """A box as the protocol's Obstacle, made once per box (a full world's set is rebuilt at every change)."""
        got = self._wired.get(box.id)
        if got is None or got[0] != box:
            got = self._wired[box.id] = (box, to_obstacle(box))
        return got[1]

    def obstacle_set(self) -> ObstacleSet:
        """The set at this revision (kept until the next change: it is published every second)."""
        if self._set is None or self._set.revision != self.revision:
            b = self.sc.world.bounds
            obstacles = tuple(self._wire(o) for o in self.obstacles.values())
            bounds = ((b[0][0], b[0][1]), (b[1][0], b[1][1]))
            self._set = ObstacleSet(self.revision, obstacles, bounds, self.epoch, self.sc.name, self.sc.digest)
        return self._set

    # --- snapshots ------------------------------------------------------------------------------
    def save_snapshot(self, state: WorldState | None = None) -> None:
        """Write the state file atomically (a crash mid-write leaves the previous snapshot)."""
        path = self.opts.state_file
        if path is None:
            return
        st = state or self.state()
        doc = {"scenario": self.sc.name, "epoch": self.epoch, "state": st.to_wire(), "obstacle_set": self.obstacle_set().to_wire()}
        tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
        try:
            tmp.write_bytes(msgpack.packb(doc, use_bin_type=True))
            os.replace(tmp, path)
        except OSError as e:  # a full or vanished disk must not stop the simulation
            now = time.monotonic()
            if now - self._snapshot_warned >= 10.0:
                self._snapshot_warned = now
                log.warning("cannot write the snapshot %s (%s); a restart would not resume from here", path, e)

    def _resume(self, path: Path) -> None:
        def bad(reason: str) -> SnapshotError:
            if _looks_like_text(path):  # a scenario or a config file given by mistake: not one to delete
                return SnapshotError(
                    f"state file {path}: {reason}; it looks like a text file, not a snapshot: give --state a path the world may write"
                )
            return SnapshotError(f"state file {path}: {reason}; delete it to start the scenario afresh")

        try:
            doc = msgpack.unpackb(path.read_bytes(), raw=False)
            if not isinstance(doc, dict):
                raise bad("not a snapshot")
            st, obs = WorldState.from_wire(doc["state"]), ObstacleSet.from_wire(doc["obstacle_set"])
        except (OSError, ValueError, KeyError, TypeError, msgpack.UnpackException) as e:
            raise bad(f"unreadable ({type(e).__name__}: {e})") from None
        except DecodeError as e:
            raise bad(str(e)) from None
        if doc.get("scenario") != self.sc.name or len(st.agents) != self.n:
            theirs = f"scenario {doc.get('scenario')!r} with {len(st.agents)} agents"
            raise bad(f"it is of {theirs}, this world runs {self.sc.name!r} with {self.n}")
        for a in st.agents:
            self.x[a.id] = a.p
        self.t, self.tick = st.t, st.tick
        self.collision_count, self.goal_reached = st.collisions, st.goal_reached
        self.obstacles = {o.id: to_box(o) for o in obs.obstacles}
        self.revision = obs.revision + 1
        self.resumed = True
        log.info("resumed from %s: t = %.2f s, tick %d, %d obstacles", path, self.t, self.tick, len(self.obstacles))

    def _changed(self, kind: str, oid: str) -> None:
        """Count a change (under the lock); `_apply_changes` publishes it before the next tick."""
        self.revision += 1
        self._pending.append((kind, oid, self.revision))
        self._changed_at = time.monotonic()
        self._wake.set()

    def _apply_changes(self, force: bool = True) -> None:
        """Apply the obstacle changes counted since the last call (under the lock): rebuild the
        collision model, save a snapshot, publish the set, and one event per change, naming the
        agents an added obstacle overlaps (FCL). Without `force` (the tick's call) a burst is
        applied in batches: once no change came in for QUIET_S, or APPLY_EVERY_S after the last
        batch, so that thousands of puts cost a few rebuilds, not one per tick."""
        if not self._pending:
            return
        now = time.monotonic()
        if not force and now - self._changed_at < QUIET_S and now - self._applied_at < APPLY_EVERY_S:
            return
        pending, self._pending = self._pending, []
        self._applied_at = now
        self._rebuild()
        self.save_snapshot()
        self.bus.put(self.bus.keys.obstacle_set, self.obstacle_set())
        added = [self.obstacles[oid] for kind, oid, _ in pending if kind == "obstacle_added" and oid in self.obstacles]
        under = self.fcl.robots_in(added, self.x)
        quiet = len(pending) > LOG_EACH_CHANGE
        for kind, oid, revision in pending:
            hit = under.get(oid, []) if kind == "obstacle_added" else []
            self.event(kind, tuple(hit), obstacle_detail(oid, revision, hit))
            (log.debug if quiet else log.info)("%s %s (revision %d)", kind, oid, revision)
        if len(pending) > 1:
            log.info("applied %d obstacle changes together (revision %d, %d obstacles)", len(pending), self.revision, len(self.obstacles))

    def _not_an_obstacle_key(self, key: str) -> None:
        self.bus.drop(key, "not an obstacle's key: the id after world/obstacles/ is one key chunk (letters, digits, '_', '-' or '.')")

    def _on_obstacle(self, key: str, o: Obstacle) -> None:
        oid = self.bus.keys.parse_obstacle(key)
        if oid is None:
            return self._not_an_obstacle_key(key)
        if oid != o.id:
            return self.bus.drop(key, f"obstacle id {o.id!r} does not match its key (expected {oid!r})")
        try:
            box = to_box(o)
        except ValueError as e:
            return self.bus.drop(key, str(e))
        warm_box(box, self.sc.world.robot)  # its collision rows made here, not in the tick's rebuild under the lock
        with self._lock:
            if self.obstacles.get(o.id) == box:
                log.debug("obstacle %s put again unchanged", o.id)
                return
            if o.id not in self.obstacles and len(self.obstacles) >= MAX_OBSTACLES:
                return self._refuse(key, o.id)
            self.obstacles[o.id] = box
            self._changed("obstacle_added", o.id)

    def _refuse(self, key: str, oid: str) -> None:
        """A new obstacle beyond the limit (under the lock): counted and logged as a dropped put, and
        told in an `obstacle_refused` event naming it (at most REFUSED_EVENTS_PER_S a second; the
        next one counts the ones not told)."""
        why = f"the world holds {len(self.obstacles):,} obstacles, the limit; remove some first"
        self.bus.drop(key, f"obstacle {oid!r} refused: {why}")
        now = time.monotonic()
        if now - self._refused_at < 1.0 / REFUSED_EVENTS_PER_S:
            self._refused_quiet += 1
            return
        more = f" ({self._refused_quiet} more refused since the last such event)" if self._refused_quiet else ""
        self._refused_at, self._refused_quiet = now, 0
        self.event("obstacle_refused", (), f"{oid}: {why}{more}")

    def _on_obstacle_delete(self, key: str) -> None:
        oid = self.bus.keys.parse_obstacle(key)
        if oid is None:
            return self._not_an_obstacle_key(key)
        with self._lock:
            if oid not in self.obstacles:
                return self.bus.drop(key, f"no obstacle {oid!r} to remove")
            del self.obstacles[oid]
            self._wired.pop(oid, None)
            self._changed("obstacle_removed", oid)

    def _on_get_obstacles(self, query: Any) -> None:
        with query, self._lock:
            self._apply_changes()  # what is served has been applied: saved, published, its events sent
            for o in self.obstacles.values():
                key = self.bus.keys.obstacle(o.id)
                if self.bus.asks_for(query, key):  # only the obstacles asked for (a get of one id found nothing)
                    query.reply(key, encode(to_obstacle(o)))

    def _on_get_set(self, query: Any) -> None:
        with query, self._lock:
            self._apply_changes()
            query.reply(self.bus.keys.obstacle_set, encode(self.obstacle_set()))

    # --- agents ---------------------------------------------------------------------------------
    def _on_cmd(self, key: str, cmd: VelocityCommand) -> None:
        if self.bus.keys.parse_cmd(key) != cmd.id:
            return self.bus.drop(key, f"command for agent {cmd.id} sent on another agent's key")
        if not 0 <= cmd.id < self.n:
            return self.bus.drop(key, f"agent {cmd.id} does not exist (this world has {self.n})")
        with self._lock:
            if cmd.tick > self.tick:  # from a world run before a restart, or a lie: never applied
                return self.bus.drop(key, f"command of agent {cmd.id} for tick {cmd.tick}, which has not happened (now {self.tick})")
            prev = self.cmds.get(cmd.id)
            if prev is None or cmd.tick >= prev[0]:
                self.cmds[cmd.id] = (cmd.tick, np.array(cmd.u, dtype=float))
        self._wake.set()

    def _on_alive(self, role: str, ident: str, alive: bool) -> None:
        if role not in ("leader", "follower") or not ident.isdigit():
            return
        i = int(ident)
        with self._lock:
            if alive and i not in self.alive:
                self.alive.add(i)
                log.info("%s %d joined (%d of %d agents alive)", role, i, len(self.alive), self.n)
                self.event("agent_joined", (i,), f"{role} {i}")
            elif not alive and i in self.alive:
                self.alive.discard(i)
                why = "its robot stops when its last command goes stale"
                if self.goal_reached:
                    why += " (after the goal was reached)"
                log.info("%s %d lost (%d of %d agents alive): %s", role, i, len(self.alive), self.n, why)
                self.event("agent_lost", (i,), f"{role} {i}")
        self._wake.set()

    def event(self, kind: str, agents: tuple[int, ...] = (), detail: str = "") -> None:
        """Publish an event, in order with the others, from the events thread."""
        self._events.put(WorldEvent(self.t, kind, agents, detail))

    def _publish_events(self) -> None:
        while (ev := self._events.get()) is not None:
            try:
                self.bus.put(self.bus.keys.events, ev)
            except Exception:  # a closing session: the events still queued are lost with it
                log.debug("event not published", exc_info=True)

    def flush_events(self, timeout_s: float = 2.0) -> None:
        """Publish the events still queued (bounded), then stop the events thread."""
        self._events.put(None)
        self._event_thread.join(timeout_s)

    # --- simulation -----------------------------------------------------------------------------
    def _answered(self) -> bool:
        return all(i in self.cmds and self.cmds[i][0] >= self.tick for i in self.alive)

    def state(self) -> WorldState:
        pv = zip(self.x.tolist(), self.vel.tolist(), strict=True)
        agents = tuple(AgentState(i, (p[0], p[1]), (v[0], v[1])) for i, (p, v) in enumerate(pv))
        return WorldState(self.t, self.tick, agents, self.opts.stale_s, self.epoch, self.collision_count, self.goal_reached)

    def step(self) -> None:
        stale_ticks = max(1, math.ceil(self.opts.stale_s / self.dt))
        with self._lock:
            self._apply_changes(force=False)
            u = np.zeros_like(self.x)
            for i, (tick, v) in self.cmds.items():
                if self.tick - tick < stale_ticks:  # applied for stale_s at most
                    u[i] = v
            self.x, self.vel = integrate(self.x, u, self.sc.model.control.v_max, self.dt)
            self.tick += 1
            self.t = self.tick * self.dt
            hits = collisions(self.x, self.fcl)
            now = {a for a, _ in hits}
            for agents, detail in hits:
                if agents not in self._touching:
                    self.collision_count += 1
                    self.event("collision", agents, detail)
                    log.warning("collision: %s", detail)
            self._touching = now
            if not self.goal_reached and float(np.linalg.norm(self.x[0] - np.asarray(self.sc.goal))) <= self.sc.goal_tolerance:
                self.goal_reached = True
                detail = f"leader at ({self.x[0, 0]:.2f}, {self.x[0, 1]:.2f}), t = {self.t:.2f} s"
                log.info("goal reached: %s", detail)
                self.event("goal_reached", (0,), detail)
            state = self.state()
            if self.tick % self._snapshot_ticks == 0:
                self.save_snapshot(state)
        self.bus.put(self.bus.keys.state, state, express=True)

    @property
    def _snapshot_ticks(self) -> int:
        return max(1, round(self.opts.snapshot_every_s / self.dt))

    def run(self) -> int:
        period = self.dt / self.opts.speed
        self.bus.put(self.bus.keys.obstacle_set, self.obstacle_set())
        set_at = time.monotonic()
        # tick 0 is the initial state
        with self._lock:
            state = self.state()
        self.bus.put(self.bus.keys.state, state, express=True)
        next_t = time.monotonic() + period
        while not self.bus.stop.is_set() and self.t < self.opts.max_time_s:
            if self.opts.lockstep:
                give_up = time.monotonic() + self.opts.lockstep_wait_s
                while not self.bus.stop.is_set():
                    with self._lock:
                        self._apply_changes()
                        if self._answered():
                            break
                    self._wake.clear()
                    if time.monotonic() > give_up:
                        log.warning(
                            "lock step: agents %s did not answer tick %d in %.1f s; ticking",
                            sorted(self._missing()),
                            self.tick,
                            self.opts.lockstep_wait_s,
                        )
                        break
                    self._wake.wait(0.05)
            delay = next_t - time.monotonic()
            if delay > 0:
                self.bus.stop.wait(delay)
            next_t = max(next_t + period, time.monotonic() - period)
            self.step()
            if time.monotonic() - set_at >= self.opts.obstacle_set_period_s:
                set_at = time.monotonic()
                with self._lock:
                    self._apply_changes()
                    s = self.obstacle_set()
                self.bus.put(self.bus.keys.obstacle_set, s)
        return 0

    def _missing(self) -> set[int]:
        return {i for i in self.alive if i not in self.cmds or self.cmds[i][0] < self.tick}


def run(bus: Bus, sc: Scenario, opts: WorldOptions) -> int:
    try:
        sim = WorldSim(bus, sc, opts)
    except SnapshotError as e:
        log.error("%s", e)
        return 2
    bus.mark_ready()
    log.info(
        "world %r: %d agents, %d obstacles, %.0f Hz x%.1f%s",
        sc.name,
        sim.n,
        len(sim.obstacles),
        opts.rate_hz,
        opts.speed,
        " lock step" if opts.lockstep else "",
    )
    try:
        return sim.run()
    finally:
        sim.flush_events()
