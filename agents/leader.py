"""The leader process (agent 0): asks the planner, broadcasts the reference, tracks the path.

It waits for the world, the planner and a follower (then up to 10 s for the others), fetches the
obstacle set, asks the planner (off the Zenoh threads) and publishes the Reference; on every world
state it steps the core's Tracker (which paces the leader by the followers' slot error) and
answers with its own velocity. It replans when the obstacle set changes in a way that affects the
plan (holding still while the plan conflicts), when the formation is stuck, and every
`replan_period_s` from where the team stands, retrying with backoff when the planner fails or is
away. It publishes its status on every change and at >= 2 Hz.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from agents.common import View, supervise
from formation.geometry import Box, World
from formation.mission import Pacing, Tracker, TrackStep, near_path, plan_conflict, resume_index, safe_command
from formation.scenario import Scenario
from formation.shapes import from_offsets
from formation.team import closest_formation, gap_to, has_closed_in, robot_boxes, team_of, within_reach
from protocol.bus import Bus
from protocol.codec import decode_as, encode
from protocol.convert import plan_request, predicted_offsets, reference_arrays, reference_from_reply, to_obstacle
from protocol.messages import (
    DecodeError,
    LeaderStatus,
    ObstacleSet,
    PlanError,
    PlanReply,
    PlanRequest,
    Reference,
    VelocityCommand,
    WorldState,
)

log = logging.getLogger("formation.leader")
HARD_FAILURES = ("no_path", "infeasible_start", "infeasible_goal")  # the planner's answer, not a transient fault
WORLD_JUMP_M = 1.0  # a restarted world that puts a robot this far from where it was: replan from there
REACH_MARGIN_M = 0.5  # a follower must be this much inside r_s of the team to be taken into it
STRAY_CHECK_S = 0.25  # world seconds between looks at the followers closing in on the team
CLOSE_IN_PROGRESS_M = 0.25  # a follower closing in must come this much nearer within the patience


@dataclass(frozen=True)
class LeaderOptions:
    replan_period_s: float = 0.0  # simulated seconds between replans from where the team stands; 0 = off
    algorithm: str | None = None  # default: the scenario's
    retry_s: tuple[float, ...] = (0.5, 1.0, 2.0, 4.0, 8.0)  # backoff after a failed request (wall s)
    removal_radius: float = 3.0  # a removed obstacle this close to the rest of the path triggers a replan
    status_period_s: float = 0.3  # at most: status goes out on every change and at least every 0.3 s (+ a world tick), >= 2.5 Hz
    join_wait_s: float = 10.0  # wall seconds the first plan waits for missing followers, then plans without them
    give_up_after: int = 3  # consecutive no_path / infeasible answers before the leader reports `failed` (and holds)
    # a request the planner ran out of time on is asked again with twice the time, up to this many
    # times the scenario's limit: the planner is deterministic, and the same request with the same
    # time (the team holds meanwhile) would run out again
    max_time_factor: float = 4.0
    # world seconds the team waits for a follower closing in on it without coming nearer, then goes on
    # (and still takes it in if it arrives later)
    rejoin_patience_s: float = 10.0
    # wall seconds RRT* refines its first solution while the team holds (the scenario's
    # planner.rrtstar.refine_s when smaller); inf: until the time limit, as offline
    refine_s: float = 2.0

    def __post_init__(self) -> None:
        if not self.replan_period_s >= 0:
            raise ValueError(f"--replan-period must be >= 0 seconds (0: only on changes), got {self.replan_period_s:g}")
        if not self.refine_s >= 0:
            raise ValueError(f"--refine must be >= 0 seconds (inf: until the time limit), got {self.refine_s:g}")


def live_request(req: PlanRequest, refine_s: float) -> PlanRequest:
    """A request of a running team, which holds while it is answered: RRT* refines its first
    solution for at most refine_s (or the scenario's planner.rrtstar.refine_s, which the request
    carries, when that is smaller), not until the time limit."""
    refine = min(req.planner_options.get("refine_s", math.inf), refine_s)
    if req.algorithm != "rrtstar" or not math.isfinite(refine):
        return req
    return dataclasses.replace(req, planner_options={**req.planner_options, "refine_s": refine})


class Leader:
    def __init__(self, bus: Bus, sc: Scenario, opts: LeaderOptions) -> None:
        self.bus, self.sc, self.opts = bus, sc, opts
        self.view = View(sc)
        self.state = "idle"
        self.detail = "waiting for the world and the followers"
        self.ref: Reference | None = None
        self.tracker: Tracker | None = None
        self.followers_alive: set[int] = set()
        self.world_alive = False
        self.planner_alive = False
        self._lock = threading.RLock()
        self._time_factor = 1.0  # the scenario's time limit times this, for the next request
        self._plan_wanted = threading.Event()
        # the request to send (or out now, once `_taken`): its reason, and whether the team keeps
        # executing while it is computed; `_next`, one asked for while that one is out
        self._plan_reason = "initial plan"
        self._background = False
        self._taken = False
        self._next: tuple[str, bool] | None = None
        self._conflict: str | None = None
        self._held_since: float | None = None  # when the first request that holds the team was asked for (the log's hold)
        self._seq = 0
        self._blocked_s = 0.0
        self._want_gen = 0  # bumped by every request_plan: a reply only settles the requests made before it
        self._last_status: tuple[str, str, int] | None = None
        self._status_at = 0.0
        self._last_plan_t = 0.0
        self._retry_now = threading.Event()  # a planner came back: stop backing off
        self._ready_since: float | None = None  # when world, planner, obstacle set and a follower were first all there
        self._waiting_for: str | None = None  # what the first plan waits for (said in the log by `run`)
        self._req_team: tuple[int, ...] = ()
        self._req_x: np.ndarray | None = None  # the request team's positions when the plan was asked for
        self._moved_by_world = False  # a restarted world put the team elsewhere: its plan's formation says nothing of it
        # followers outside the team closing in on it: id -> (least distance to the team so far, world
        # time it was reached); those the team no longer waits for; what the team waits for now
        self._closing: dict[int, tuple[float, float]] = {}
        self._given_up: set[int] = set()
        # after the goal: the followers a plan from the goal is asked for now, and those such a plan failed for
        self._goal_take_in: list[int] = []
        self._goal_refused: set[int] = set()
        self._waiting: str | None = None
        self._strays_checked_t = -1e9
        self.pacing = Pacing()
        # plan ids are unique across leader restarts: followers tell a new plan from one they hold
        self._incarnation = f"{int(time.time() * 1000) % 10**8:08d}"
        self.plans = 0
        k = bus.keys
        bus.queryable(k.reference, self._on_get_reference)
        bus.watch_alive(self._on_alive)
        bus.subscribe(k.obstacle_set, ObstacleSet, lambda _k, m: self._on_obstacle_set(m))
        bus.subscribe_latest(k.state, WorldState, lambda _k, m: self._on_state(m))
        self.fetch_obstacles()

    def fetch_obstacles(self) -> None:
        s = self.bus.get_one(self.bus.keys.obstacle_set, ObstacleSet, timeout_s=2.0)
        if s is not None:
            self._on_obstacle_set(s)

    # --- bus callbacks ---------------------------------------------------------------------------
    def _on_alive(self, role: str, ident: str, alive: bool) -> None:
        with self._lock:
            if role == "follower" and ident.isdigit():
                (self.followers_alive.add if alive else self.followers_alive.discard)(int(ident))
                if alive:
                    self._retry_now.set()  # a request that failed for the team as it was: ask again now
                self._closing.pop(int(ident), None)
                self._given_up.discard(int(ident))
                self._check_team(f"follower {ident} {'joined' if alive else 'lost'}")
            elif role == "world":
                self.world_alive = alive
                if alive:
                    self._check_team("world back")
            elif role == "planner":
                self.planner_alive = alive
                if alive:
                    self._retry_now.set()

    def _check_team(self, why: str) -> None:
        """Replan when the live followers differ from the plan's team. Not while the world is away:
        when everything vanishes at once it is this process's own link (or the router), not the team.
        The team holds meanwhile: a lost follower stops where it is, and one that joins stands still
        until it is in a plan (a team that kept going would walk away from it, and the plan would
        begin where the team no longer is)."""
        if self.tracker is None or not self.world_alive or self.state == "reached":
            return
        want = self._wanted_team(say="joined" in why)  # a follower back but out of reach is said so
        if want != self.view.team:
            self.request_plan(f"{why}: team {list(self.view.team)} -> {list(want)}", background=False)

    def _wanted_team(self, say: bool = False) -> tuple[int, ...]:
        """The leader and the live followers it can take: in id order, each within r_s (less a
        margin) of everyone taken so far, or the start is infeasible for the planner (the
        connectivity barrier). Once there is a plan, a follower coming back is taken only when a
        team mate is within REJOIN_DISTANCE_M (`has_closed_in`): until then it closes in on the team by itself
        (formation.mission.CloseIn), and the team waits for it (`_stray_wait`). A follower
        left out is a stray: its robot is an obstacle to the others."""
        team = team_of(self.sc.n, self.followers_alive)
        x_all = self.view.x_all
        if x_all is None:
            return team
        if self.tracker is not None:  # the team's own members first, then those back and near
            mates = [k for k in team if k in self.view.team]
            team = (*mates, *(k for k in team if k not in self.view.team and has_closed_in(x_all, k, mates)))
        r_s = self.sc.model.safety.r_s
        taken, left = within_reach(team, x_all, r_s - REACH_MARGIN_M)
        for k, mate, d in left if say else ():
            log.warning("follower %d is %.1f m from agent %d (r_s = %g m): left out of the team until it closes in", k, d, mate, r_s)
        return tuple(sorted(taken))

    def _stray_wait(self) -> str | None:
        """What the team waits for: a live follower outside it closing in on it (None: nothing).
        Looked at every STRAY_CHECK_S of world time. One that has closed in is taken in (a replan);
        one that has not come CLOSE_IN_PROGRESS_M nearer for `rejoin_patience_s` is no longer waited
        for (the team goes on; it is still taken in if it arrives). After the goal is reached one
        that closes in is taken in too: the plan from there re-forms the team at the goal."""
        x_all = self.view.x_all
        if self.tracker is None or self.state == "failed" or x_all is None or not self.world_alive:
            return None
        t = self.view.t
        if t - self._strays_checked_t < STRAY_CHECK_S:
            return self._waiting
        self._strays_checked_t = t
        back = sorted(k for k in self.followers_alive if k not in self.view.team and k < self.sc.n)
        self._closing = {k: v for k, v in self._closing.items() if k in back}
        self._waiting = None
        if not back or self._plan_wanted.is_set():
            return None
        want = self._wanted_team()
        came = [k for k in want if k not in self.view.team]
        reached = self.state == "reached"
        if reached:  # at the goal, one lost changes nothing, and one no plan could take in is not asked for again
            came = [k for k in came if k not in self._goal_refused]
        if want != self.view.team and (came or not reached):
            where = " after the goal: re-forming there" if reached else ""
            self._goal_take_in = came if reached else []
            self.request_plan(f"follower(s) {came} closed in{where}: team {list(self.view.team)} -> {list(want)}", background=False)
            return None
        if reached:
            return None  # the team stands at the goal: nobody to hold
        for k in back:
            gap = gap_to(x_all, k, self.view.team)
            best, since = self._closing.get(k, (math.inf, t))
            if gap < best - CLOSE_IN_PROGRESS_M:
                best, since = gap, t
            self._closing[k] = (best, since)
            if k in self._given_up:
                continue
            if t - since > self.opts.rejoin_patience_s:
                wait_s = self.opts.rejoin_patience_s
                log.warning("follower %d has not closed in for %.0f s (%.1f m from the team): going on without it", k, wait_s, gap)
                self._given_up.add(k)
                continue
            if self._waiting is None:
                self._waiting = f"waiting for follower {k} to close in ({gap:.1f} m from the team)"
        return self._waiting

    def _on_get_reference(self, query: Any) -> None:
        with query:
            if self.ref is not None:
                query.reply(self.bus.keys.reference, encode(self.ref))

    def _on_obstacle_set(self, s: ObstacleSet) -> None:
        with self._lock:
            old = dict(self.view.obstacles)
            if not self.view.on_obstacle_set(s):
                return
            if self.state == "failed" and self.view.obstacles != old:
                self.request_plan(f"obstacle set revision {s.revision} after the failure: trying again", background=False)
                return
            if self.tracker is None or self.view.x is None or (old == {} and self.ref is None):
                return
            new = self.view.obstacles
            changed = self.view.changed_since(old)
            removed = [b for oid, b in old.items() if oid not in new]
            tr = self.tracker
            why = self._conflict_with(changed)
            if why:
                self._conflict = why
                self.request_plan(f"obstacle set revision {s.revision}: {why}", background=False)
                return
            for b in removed:
                if near_path(tr.leader, tr.index, np.asarray(b.center[:2]), self.opts.removal_radius + max(b.size[:2])):
                    self.request_plan(f"obstacle {b.id} removed near the path (revision {s.revision})", background=True)
                    return

    def _conflict_with(self, boxes: tuple[Box, ...]) -> str | None:
        """Why the rest of the current plan conflicts with these (added or changed) obstacles."""
        if not boxes or self.tracker is None or self.view.x is None:
            return None
        tr = self.tracker
        w = World(self.sc.world.bounds, boxes, self.sc.world.robot)
        return plan_conflict(tr.leader, tr.offsets, tr.index, self.view.x, w, self.view.model)

    def request_plan(self, reason: str, background: bool) -> None:
        """Ask for a plan. One asked for while a request is out is the next request, with its own
        reason and mode (before, it took the place of the one out: a removal replan asked for while
        the team held for a conflict then went out as a hold naming the obstacle that was gone). A
        request that holds the team is not made a background one by a later background request."""
        with self._lock:
            bg = background and self.tracker is not None
            if not bg and self._held_since is None:
                self._held_since = time.monotonic()
            if self._plan_wanted.is_set() and self._taken:
                if self._next is None or not bg:
                    self._next = (reason, bg)
            elif not self._plan_wanted.is_set() or not background:
                self._plan_reason, self._background, self._taken = reason, bg, False
            self._want_gen += 1
            self._plan_wanted.set()
        log.info("replan: %s", reason)

    def _on_state(self, ws: WorldState) -> None:
        with self._lock:
            epoch, before = self.view.epoch, self.view.x
            if not self.view.on_state(ws):
                return
            x = self.view.x
            assert x is not None
            if epoch not in (-1, ws.epoch) and before is not None and self.tracker is not None:
                jump = float(np.max(np.linalg.norm(x - before, axis=1)))
                log.warning("the world restarted (epoch %d); the team is %.2f m from where it was", ws.epoch, jump)
                if jump > WORLD_JUMP_M:
                    self._moved_by_world = True
                    self.request_plan(f"the world restarted and the team moved {jump:.1f} m", background=False)
            u = np.zeros(2)
            if self.state == "idle" and self._team_ready():
                self.request_plan("initial plan", background=False)
                self._set("planning", "initial plan")
            waiting = self._stray_wait()  # (may ask for a plan: a follower closed in)
            # the team holds for the request out (or to send) when it holds, and for a next one that will
            replanning = self._plan_wanted.is_set() and (not self._background or (self._next is not None and not self._next[1]))
            holding = self.tracker is None or self._conflict is not None or replanning or waiting is not None
            step: TrackStep | None = None
            if self.tracker is not None and self.state not in ("reached", "failed"):
                if holding:
                    why = self._next[0] if self._next is not None and not self._next[1] else self._plan_reason  # what holds the team
                    detail = self._conflict or (why if replanning else waiting) or why
                    if self.state == "executing" or (self.state == "holding" and waiting is not None and detail != self.detail):
                        self._set("holding", detail)
                    step = TrackStep(np.zeros(2), self.tracker.index, self.tracker.track_error(x), "waiting")
                else:
                    step = self.tracker.step(x, self.view.dt)
                    u = safe_command(0, step.u, x, self.view.model, self.view.horizon)
                    # the leader's own barrier check stopping it (something in the way the plan did not know)
                    blocked = float(np.linalg.norm(step.u)) > 1e-6 and float(np.linalg.norm(u)) < 0.05 * float(np.linalg.norm(step.u))
                    self._blocked_s = self._blocked_s + self.view.dt if blocked else 0.0
                    if self._blocked_s >= self.tracker.pacing.stuck_s and not self._plan_wanted.is_set():
                        self._blocked_s = 0.0
                        self.request_plan(
                            f"leader blocked at ({x[0, 0]:.2f}, {x[0, 1]:.2f}) for {self.tracker.pacing.stuck_s:g} s", background=False
                        )
                    if step.state == "reached":
                        self._set("reached", f"goal reached at ({x[0, 0]:.2f}, {x[0, 1]:.2f})")
                    elif step.state == "stuck" and not self._plan_wanted.is_set():
                        self.request_plan(f"formation stuck at waypoint {step.waypoint} (error {step.error:.2f} m)", background=False)
                    elif self.state != "executing":
                        self._set("executing", "")
            period = self.opts.replan_period_s
            if period > 0 and self.state == "executing" and self.view.t - self._last_plan_t >= period and not self._plan_wanted.is_set():
                self.request_plan(f"periodic replan ({period:g} s)", background=True)
            self._publish_status(step)
            tick = self.view.tick
            plan_id = self.ref.plan_id if self.ref is not None else ""
        self.bus.put(self.bus.keys.cmd(0), VelocityCommand(0, tick, (float(u[0]), float(u[1])), plan_id))

    def _team_ready(self) -> bool:
        """Whether the first plan can be asked for: the planner, the obstacle set and the world's
        state are there, and at least one follower (a leader does not set off alone because it was
        started before its followers); the others are waited for up to `join_wait_s` from then."""
        self._waiting_for = None
        if not self.planner_alive:
            self.detail = self._waiting_for = "waiting for the planner"
            return False
        if self.view.revision < 0:
            self.detail = self._waiting_for = "waiting for the world's obstacle set"
            return False
        if self.view.x is None:
            return False
        missing = set(range(1, self.sc.n)) - self.followers_alive
        if missing and len(missing) == self.sc.n - 1:
            self._ready_since = None
            self.detail = self._waiting_for = (
                f"waiting for followers {sorted(missing)}: none is running yet"
                f" (the first plan is asked for when one is, after up to {self.opts.join_wait_s:g} s for the others)"
            )
            return False
        now = time.monotonic()
        self._ready_since = self._ready_since or now
        if missing and now - self._ready_since < self.opts.join_wait_s:
            self._waiting_for = f"waiting up to {self.opts.join_wait_s:g} s for followers {sorted(missing)}"
            self.detail = f"waiting for followers {sorted(missing)} ({self.opts.join_wait_s - (now - self._ready_since):.0f} s more)"
            return False
        if missing:
            log.warning("followers %s did not come within %.0f s: planning without them", sorted(missing), self.opts.join_wait_s)
        return True

    def waiting(self) -> str:
        """What the first plan waits for ("" once there is no first plan to wait for)."""
        return (self._waiting_for or "") if self.state == "idle" else ""

    def _set(self, state: str, detail: str) -> None:
        if state != self.state:
            log.info("%s -> %s %s", self.state, state, detail)
        self.state, self.detail = state, detail

    def _publish_status(self, step: TrackStep | None) -> None:
        wp = self.tracker.index if self.tracker is not None else 0
        form = self.ref.waypoints[wp].formation if self.ref is not None else ""
        key = (self.state, self.ref.plan_id if self.ref else "", wp)
        now = time.monotonic()
        if key == self._last_status and now - self._status_at < self.opts.status_period_s:
            return
        self._last_status, self._status_at = key, now
        err = step.error if step is not None else 0.0
        status = LeaderStatus(self.view.t, self.state, key[1], wp, form, self.detail, err)
        self.bus.put(self.bus.keys.status, status)

    # --- planning (its own thread) ---------------------------------------------------------------
    def _promote(self) -> bool:
        """The request out is settled (under the lock): the one asked for meanwhile, if any, becomes
        the request to send. Whether there was one."""
        self._taken = False
        if self._next is None:
            return False
        (self._plan_reason, self._background), self._next = self._next, None
        return True

    def _take(self) -> tuple[str, bool]:
        """The request to send now (under the lock): the next one asked for meanwhile, if any. After
        a failed request (still `_taken`) that held the team, the retry stays that hold, under its
        own reason unless the next one is a hold too (a background one it covers: it plans from the
        obstacles as they are now)."""
        if self._next is not None:
            reason, bg = self._next
            if self._taken and not self._background:
                if bg:
                    reason = self._plan_reason
                bg = False
            self._plan_reason, self._background, self._next = reason, bg, None
        self._taken = True
        return self._plan_reason, self._background

    def planning_loop(self) -> None:
        failures = hard = 0
        while not self.bus.stop.is_set():
            if not self._plan_wanted.wait(0.2):
                continue
            with self._lock:
                reason, background = self._take()
                if not background and self.state not in ("idle",):
                    self._set("planning" if self.tracker is None else "holding", reason)
                req = self._make_request()
                gen, snapshot, revision = self._want_gen, dict(self.view.obstacles), self.view.revision
            if req is None:
                self.fetch_obstacles()
                self.bus.stop.wait(0.2)
                continue
            if isinstance(req, str):  # no request possible for this team
                with self._lock:
                    self._set("holding", req)
                log.warning("cannot plan: %s", req)
                self._wait_retry(self.opts.retry_s[-1])
                continue
            team = self._req_team
            t0 = time.monotonic()
            out = self._ask(req)
            with self._lock:
                if isinstance(out, PlanReply):
                    failures = hard = 0
                    self._time_factor = 1.0
                    self._promote()  # answered: what was asked for meanwhile goes out as asked
                    if not self._adopt(out, time.monotonic() - t0, revision, team):
                        continue  # stale: asked again from where the team stands
                    self._goal_take_in = []
                    # obstacles that changed while the planner worked: the plan never saw them
                    late = self.view.changed_since(snapshot)
                    why = self._conflict_with(late)
                    if why:
                        self._conflict = why
                        self._set("holding", why)
                        self.request_plan(f"obstacles changed while planning: {why}", background=False)
                    elif self._want_gen == gen:
                        self._plan_wanted.clear()
                    continue
                msg = out if isinstance(out, str) else f"{out.code}: {out.message}"
                log.warning("plan request %s failed: %s", req.request_id, msg)
                if self._goal_take_in:
                    # the mission is done: a follower that closed in after it is not worth holding
                    # (or failing) for; the team stays at the goal as it stands
                    came, self._goal_take_in = self._goal_take_in, []
                    self._goal_refused.update(came)
                    log.warning("no plan takes follower(s) %s in at the goal: the team stays as it is", came)
                    self._set("reached", f"goal reached; follower(s) {came} not taken in ({msg})")
                    if not self._promote():
                        self._plan_wanted.clear()
                    continue
                if not background:
                    self._set("holding", f"no plan ({msg})")
                hard = hard + 1 if isinstance(out, PlanError) and out.code in HARD_FAILURES else 0
                if isinstance(out, PlanError) and out.code == "timeout" and self._time_factor < self.opts.max_time_factor:
                    self._time_factor = min(2.0 * self._time_factor, self.opts.max_time_factor)
                    log.warning("the planner ran out of its %.0f s: asking again with %.0f s", req.time_limit_s, self._time_limit())
                if hard and (self.tracker is None or hard >= self.opts.give_up_after):
                    # the planner says there is no way from here: say so and hold (an obstacle
                    # change or a team change makes the leader try again)
                    self._set("failed", f"{out.code}: {out.message}" if isinstance(out, PlanError) else msg)
                    if not self._promote():  # (a request asked for meanwhile still goes out)
                        self._plan_wanted.clear()
                    hard = 0
                    continue
                if background:
                    if not self._promote():
                        self._plan_wanted.clear()  # keep the current plan; try again at the next period
                    continue
            delay = self.opts.retry_s[min(failures, len(self.opts.retry_s) - 1)]
            if isinstance(out, PlanError) and out.code == "busy" and out.retry_after_s is not None:
                delay = min(max(out.retry_after_s, 0.2), self.opts.retry_s[-1])  # when the planner says it has room
            failures += 1
            self._wait_retry(delay)

    def _wait_retry(self, delay: float) -> None:
        """Back off for `delay` wall seconds, or less when a planner (re)appears or the process stops."""
        self._retry_now.clear()
        end = time.monotonic() + delay
        while not self.bus.stop.is_set() and time.monotonic() < end:
            if self._retry_now.wait(min(0.2, max(0.0, end - time.monotonic()))):
                return

    def _make_request(self) -> PlanRequest | str | None:
        """The request for the team as it is now (leader and live followers), from where it stands;
        None while positions or obstacles are unknown, a reason when no request is possible."""
        x_all = self.view.x_all
        if x_all is None or self.view.revision < 0:
            return None
        team = self._wanted_team(say=True)
        try:
            sc = self.sc.for_team(len(team))
        except ValueError as e:
            return str(e)
        x = x_all[list(team)]
        self._seq += 1
        if self.tracker is not None and self.ref is not None and team == self.view.team and not self._moved_by_world:
            wp = self.ref.waypoints[self.tracker.index]
            start_form = from_offsets(wp.formation, np.asarray(wp.offsets))
        else:  # a new team, a leader (re)started while the team may be under way, or a world restarted
            # elsewhere (without its snapshot the team is back at the start): in the shape it stands in
            m = sc.model
            start_form = closest_formation(sc.library, x, m.safety, m.world.robot, sc.min_scale, sc.planner.astar.scales)
        strays = [i for i in range(self.sc.n) if i not in team]
        boxes = (*self.view.obstacles.values(), *robot_boxes(strays, x_all, self.sc.world.robot))
        self._req_team, self._req_x = team, x.copy()
        req = plan_request(
            sc,
            self.bus.keys.request_id(self._incarnation, self._seq),
            tuple(to_obstacle(b) for b in boxes),
            (float(x[0, 0]), float(x[0, 1])),
            x[1:],
            start_form,
            self.opts.algorithm,
            self._time_limit(),
        )
        return dataclasses.replace(live_request(req, self.opts.refine_s), t=self.view.t)

    def _time_limit(self) -> float:
        return self.sc.planner.time_limit_s * self._time_factor

    def _ask(self, req: PlanRequest) -> PlanReply | PlanError | str:
        try:
            replies = self.bus.session.get(self.bus.keys.plan, payload=encode(req), timeout=req.time_limit_s + 5.0)
        except Exception as e:
            return f"cannot reach the planner ({e})"
        for r in replies:
            try:
                if r.ok is not None:
                    return decode_as(r.ok.payload.to_bytes(), PlanReply)
                if r.err is not None:
                    return decode_as(r.err.payload.to_bytes(), PlanError)
            except DecodeError as e:
                self.bus.drop(self.bus.keys.plan, str(e))
                return f"unreadable planner reply ({e})"
        return "no planner answered" if not self.planner_alive else f"the planner did not answer within {req.time_limit_s + 5.0:.0f} s"

    def _adopt(self, reply: PlanReply, took_s: float, revision: int, team: tuple[int, ...]) -> bool:
        """Take the plan and publish it; False (and a new request, holding) when the team moved on
        while it was computed so far that the plan no longer starts where the team is."""
        plan_id = reply.request_id
        ref = reference_from_reply(plan_id, revision, reply, team)
        lead, offs = reference_arrays(ref)
        x_all, x_req = self.view.x_all, self._req_x
        start = min(1, len(lead) - 1)
        if x_all is not None and x_req is not None:
            x_now = x_all[list(team)]
            resumed = resume_index(lead, offs, x_now, x_req, self.pacing)
            if resumed is None:
                off = float(np.linalg.norm(lead[0] - x_now[0]))
                why = f"plan {plan_id} is stale: it begins {off:.1f} m from where the leader now is"
                log.warning("%s (the team moved on during the %.2f s it took)", why, took_s)
                self.request_plan(f"{why}; asking again from here", background=False)
                return False
            start = resumed
        self.plans += 1
        if team != self.view.team:
            log.info("team is now %s", list(team))
        self.view.set_team(team)
        self.ref = ref
        self.tracker = Tracker(lead, offs, self.view.model, self.pacing, start_index=start, predicted=predicted_offsets(ref))
        self._moved_by_world = False  # (a plan from where the world put the team)
        self._conflict = None
        self._last_plan_t = self.view.t
        self.bus.put(self.bus.keys.reference, ref)
        switches = sum(
            1 for a, b in zip(ref.waypoints, ref.waypoints[1:], strict=False) if a.formation != b.formation or a.scale != b.scale
        )
        at = f", joined at waypoint {start}" if start > 1 else ""
        held = "" if self._held_since is None else f"; the team held {time.monotonic() - self._held_since:.2f} s"
        self._held_since = None
        log.info(
            "plan %s adopted (%.2f s%s): %d waypoints, %d formation switches%s", plan_id, took_s, held, len(ref.waypoints), switches, at
        )
        self._set("executing", f"plan {plan_id}")
        self._publish_status(None)  # now, not at the next world state: followers switch to the plan at once
        self._check_team("team changed while planning")  # a follower came or went meanwhile
        return True


def run(bus: Bus, sc: Scenario, opts: LeaderOptions) -> int:
    leader = Leader(bus, sc, opts)
    th = threading.Thread(target=leader.planning_loop, name="planning", daemon=True)
    th.start()
    bus.mark_ready()
    log.info("leader of %r ready (N = %d)", sc.name, sc.n)
    code = supervise(bus, leader.view, log, leader.waiting)
    bus.stop.set()
    th.join(timeout=2.0)
    return code
