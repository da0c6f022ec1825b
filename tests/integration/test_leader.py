"""The leader's replanning logic over real Zenoh, with a world in-process and a planner the test
controls: an obstacle that lands on the path while a plan is being computed must not be ignored."""

from __future__ import annotations

import contextlib
import dataclasses
import queue
import threading
from collections.abc import Callable, Iterator

import numpy as np
import pytest

from agents.follower import Follower
from agents.leader import STRAY_CHECK_S, Leader, LeaderOptions
from formation.scenario import Scenario
from formation.team import REJOIN_DISTANCE_M
from planner_service.service import answer
from protocol.codec import decode_as, encode
from protocol.messages import LeaderStatus, Obstacle, PlanError, PlanReply, PlanRequest, Reference, WorldEvent, WorldState
from tests.integration.conftest import client
from tests.integration.test_world import Running, collect, until

pytestmark = pytest.mark.timeout(90)


def reply(query, pb, out: PlanReply | PlanError) -> None:
    """Answer a plan query as the planner service does: a plan as a reply, an error as an error reply."""
    if isinstance(out, PlanError):
        query.reply_err(encode(out))
    else:
        query.reply(pb.keys.plan, encode(out))
    query.drop()


def gated_planner(pb, hold: Callable[[int], object]) -> queue.Queue[PlanRequest]:
    """Serve plan queries on pb with the real planning (planner_service.answer), each answered in a
    thread of its own once hold(n) returns (n: 0 for the first request); the requests, in order."""
    requests: queue.Queue[PlanRequest] = queue.Queue()
    asked = [0]

    def on_query(query):
        req = decode_as(query.payload.to_bytes(), PlanRequest)
        n = asked[0]
        asked[0] += 1
        requests.put(req)

        def respond():
            hold(n)
            reply(query, pb, answer(req))

        threading.Thread(target=respond, daemon=True).start()

    pb.queryable(pb.keys.plan, on_query)
    return requests


@contextlib.contextmanager
def leading(router: str, fleet: str, sc: Scenario, opts: LeaderOptions, moving: bool = False) -> Iterator[Leader]:
    """Stand-ins for the followers (their tokens; their robots stand, or, when moving, the real
    follower logic drives them) and a Leader with its planning thread, closed after."""
    followers = [client(router, fleet, "follower", k) for k in range(1, sc.n)]
    if moving:
        for k, fb in enumerate(followers, start=1):
            Follower(fb, sc, k)
    lb = client(router, fleet, "leader")
    try:
        leader = Leader(lb, sc, opts)
        threading.Thread(target=leader.planning_loop, daemon=True).start()
        yield leader
    finally:
        lb.close()
        for f in followers:
            f.close()


def test_an_obstacle_added_while_planning_is_checked_when_the_plan_arrives(router, fleet):
    release, seen_hold = threading.Event(), threading.Event()
    with Running(router, fleet) as w, client(router, fleet, "planner") as pb, client(router, fleet) as c:
        # the real planning, but answered only when the test says so: the first plan once the rock
        # is down, the second once the leader was seen holding for it

        def hold(n: int) -> None:
            release.wait(30)
            if n == 1:
                seen_hold.wait(30)

        requests = gated_planner(pb, hold)
        refs = collect(c, c.keys.reference, Reference)
        statuses = collect(c, c.keys.status, LeaderStatus)
        states = collect(c, c.keys.state, WorldState)
        try:
            with leading(router, fleet, w.sc, LeaderOptions()) as leader:
                first = requests.get(timeout=30)
                assert {o.id for o in first.obstacles} == {"box-a", "box-b"}
                rock = Obstacle("rock", (8.0, 5.0, 1.0), (1.0, 1.0, 2.0))  # on the straight path y = 5
                c.put(c.keys.obstacle("rock"), rock)
                until(states, lambda _s: "rock" in leader.view.obstacles)  # the leader has it, not only this client
                release.set()
                ref1 = until(refs, lambda r: True, timeout=30)
                assert ref1.obstacle_revision == 0  # made against the set without the rock
                second = requests.get(timeout=30)  # ... so the leader asks again at once
                assert "rock" in {o.id for o in second.obstacles}
                try:
                    until(statuses, lambda s: s.state == "holding" and "while planning" in s.detail, timeout=30)
                finally:
                    seen_hold.set()
                ref2 = until(refs, lambda r: r.plan_id != ref1.plan_id, timeout=60)
                assert ref2.obstacle_revision >= 1
        finally:
            release.set()
            seen_hold.set()


def test_a_replan_asked_for_while_a_hold_is_planned_goes_out_as_its_own_request(router, fleet):
    # the rock lands on the path (the team holds, request 2), is removed while request 2 is out (a
    # background replan, request 3): once plan 2 is adopted the team executes it while request 3 is
    # computed, and no status names the rock that is gone (it used to go out as request 2's hold)
    gate = threading.Event()
    with Running(router, fleet) as w, client(router, fleet, "planner") as pb, client(router, fleet) as c:
        requests = gated_planner(pb, lambda n: gate.wait(30) if n == 1 else None)
        statuses = collect(c, c.keys.status, LeaderStatus)
        every: list[LeaderStatus] = []
        c.subscribe(c.keys.status, LeaderStatus, lambda _k, m: every.append(m))
        try:
            with leading(router, fleet, w.sc, LeaderOptions()) as leader:
                requests.get(timeout=30)
                until(statuses, lambda s: s.state == "executing", timeout=30)
                c.put(c.keys.obstacle("rock"), Obstacle("rock", (8.0, 5.0, 1.0), (1.0, 1.0, 2.0)))  # on the path y = 5
                second = requests.get(timeout=30)
                assert "rock" in {o.id for o in second.obstacles}
                until(statuses, lambda s: s.state == "holding" and "rock" in s.detail, timeout=30)
                c.delete(c.keys.obstacle("rock"))
                until(statuses, lambda _s: "rock" not in leader.view.obstacles, timeout=30)
                gate.set()
                third = requests.get(timeout=30)
                assert "rock" not in {o.id for o in third.obstacles}
                until(statuses, lambda s: s.plan_id == third.request_id, timeout=30)
                on_two = [s for s in list(every) if s.plan_id == second.request_id]
                assert on_two and all(s.state == "executing" for s in on_two), [(s.state, s.detail) for s in on_two]
        finally:
            gate.set()


def test_the_leader_replans_periodically_from_where_the_team_stands_and_keeps_executing(router, fleet):
    requests: list[PlanRequest] = []
    got = threading.Condition()
    with Running(router, fleet) as w, client(router, fleet, "planner") as pb, client(router, fleet) as c:

        def on_query(query):
            req = decode_as(query.payload.to_bytes(), PlanRequest)
            with got:
                requests.append(req)
                got.notify_all()
            query.reply(pb.keys.plan, encode(answer(req)))
            query.drop()

        pb.queryable(pb.keys.plan, on_query)
        statuses = collect(c, c.keys.status, LeaderStatus)
        # the followers move (a background plan made for a team whose followers stand still while the
        # leader drives on can rightly be refused as stale)
        with leading(router, fleet, w.sc, LeaderOptions(replan_period_s=1.0), moving=True):
            with got:
                assert got.wait_for(lambda: len(requests) >= 3, timeout=45), f"{len(requests)} requests"
            # later requests start where the team stands and the leader never held for them
            assert all(r.followers is not None and len(r.followers) == w.sc.n - 1 for r in requests)
            assert requests[-1].start != requests[0].start  # the leader had moved on meanwhile
            third = requests[2].request_id
            seen: list[LeaderStatus] = []
            until(statuses, lambda s: seen.append(s) or s.plan_id == third, timeout=30)  # up to the third plan taken
            states = [s.state for s in seen]
            assert "executing" in states
            after = states[states.index("executing") :]
            assert "holding" not in after, [(s.state, s.detail) for s in seen]  # background replans: the team kept executing


def test_a_plan_that_no_longer_starts_where_the_team_is_is_not_taken_and_the_leader_asks_again_from_there(router, fleet):
    """A background replan answered with a plan 3 m to the side of the team (every waypoint moved:
    a plan that comes back after the team has moved on, or a planner gone wrong): the leader never
    publishes it, holds, and asks again from where it stands; that plan is taken. The answer after
    the stale plan waits until the test has seen the leader hold. (Before 2026-12-18 the stand-in
    planned from a start 3 m aside, and two CI runs failed: that plan came back to the goal's line,
    and a leader pausing for the stand-in followers took it, from where it stood or joined late.)"""
    requests: queue.Queue[PlanRequest] = queue.Queue()
    seen_hold = threading.Event()
    with Running(router, fleet) as w, client(router, fleet, "planner") as pb, client(router, fleet) as c:
        shift = np.array([0.0, 3.0])
        asked = [0]

        def on_query(query):
            req = decode_as(query.payload.to_bytes(), PlanRequest)
            requests.put(req)
            asked[0] += 1
            out, n = answer(req), asked[0]
            if n == 2 and isinstance(out, PlanReply):  # the first periodic replan: the plan of a team elsewhere

                def aside(p):
                    return (float(p[0] + shift[0]), float(p[1] + shift[1]))

                wps = tuple(
                    dataclasses.replace(wp, leader=aside(wp.leader), followers=tuple(map(aside, wp.followers))) for wp in out.waypoints
                )
                out = dataclasses.replace(out, waypoints=wps)

            def respond():
                if n == 3:
                    seen_hold.wait(30)
                reply(query, pb, out)

            threading.Thread(target=respond, daemon=True).start()

        pb.queryable(pb.keys.plan, on_query)
        refs = collect(c, c.keys.reference, Reference)
        statuses = collect(c, c.keys.status, LeaderStatus)
        with leading(router, fleet, w.sc, LeaderOptions(replan_period_s=1.0)):
            first = requests.get(timeout=30)
            stale = requests.get(timeout=30)
            try:
                held = until(statuses, lambda s: s.state == "holding" and "stale" in s.detail, timeout=30)
            finally:
                seen_hold.set()
            assert stale.request_id in held.detail
            third = requests.get(timeout=30)
            # asked again from where the leader stands, not from the stale plan's start
            assert np.linalg.norm(np.subtract(third.start, stale.start)) < 1.0
            got = [until(refs, lambda r: True, timeout=30), until(refs, lambda r: r.plan_id != first.request_id, timeout=30)]
            assert [r.plan_id for r in got] == [first.request_id, third.request_id]  # the stale plan never went out
            until(statuses, lambda s: s.state == "executing" and s.plan_id == third.request_id, timeout=30)


def test_a_request_the_planner_ran_out_of_time_on_is_asked_again_with_more_time(router, fleet):
    """The planner is deterministic and the team holds while it plans: the same request with the same
    time runs out again (a CI run's leader held for 150 s, asking six times). Each timeout doubles
    the time, up to max_time_factor times the scenario's limit; a plan sets it back."""
    requests: queue.Queue[PlanRequest] = queue.Queue()
    with Running(router, fleet) as w, client(router, fleet, "planner") as pb, client(router, fleet) as c:
        asked = [0]

        def on_query(query):
            req = decode_as(query.payload.to_bytes(), PlanRequest)
            requests.put(req)
            asked[0] += 1
            reply(
                query,
                pb,
                answer(req) if asked[0] in (4, 5) else PlanError(req.request_id, "timeout", "no path found within the time limit"),
            )

        pb.queryable(pb.keys.plan, on_query)
        refs = collect(c, c.keys.reference, Reference)
        base = w.sc.planner.time_limit_s
        with leading(router, fleet, w.sc, LeaderOptions(retry_s=(0.1,), max_time_factor=4.0, replan_period_s=0.5)):
            limits = [requests.get(timeout=30).time_limit_s for _ in range(4)]
            assert limits == [base, 2 * base, 4 * base, 4 * base]  # doubled, then capped
            until(refs, lambda r: True, timeout=30)
            assert requests.get(timeout=30).time_limit_s == base  # the next request after a plan


def drained(q: queue.Queue) -> list:
    """What the queue holds now."""
    out = []
    while True:
        try:
            out.append(q.get_nowait())
        except queue.Empty:
            return out


def _planner(router: str, fleet: str, requests: queue.Queue[PlanRequest], refuse: Callable[[PlanRequest], bool] = lambda _r: False):
    """A planner session answering every request with the real planning (no_path for those `refuse`
    says), each request recorded."""
    pb = client(router, fleet, "planner")

    def on_query(query):
        req = decode_as(query.payload.to_bytes(), PlanRequest)
        requests.put(req)
        reply(query, pb, PlanError(req.request_id, "no_path", "refused by the test") if refuse(req) else answer(req))

    pb.queryable(pb.keys.plan, on_query)
    return pb


@dataclasses.dataclass
class StrayFleet:
    """open_field with robot 2 standing 9 m from the team's way, a world, a real planner, follower
    1 and a leader with its planning thread; what the test watches."""

    w: Running
    refs: queue.Queue[Reference]
    statuses: queue.Queue[LeaderStatus]
    events: queue.Queue[WorldEvent]
    requests: queue.Queue[PlanRequest]


@contextlib.contextmanager
def stray_fleet(
    router: str, fleet: str, opts: LeaderOptions, follower_1_moves: bool = False, refuse: Callable[[PlanRequest], bool] = lambda _r: False
) -> Iterator[StrayFleet]:
    """The first plan is made without follower 2 (its process is not there yet). Follower 1 runs
    the real follower logic when follower_1_moves, else it is only its token (its robot stands).
    The planner answers no_path to the requests `refuse` says."""
    requests: queue.Queue[PlanRequest] = queue.Queue()
    w = Running(router, fleet)
    w.sim.x[2] = (12.0, 9.0)
    with w, _planner(router, fleet, requests, refuse), client(router, fleet) as c, client(router, fleet, "follower", 1) as f1:
        if follower_1_moves:
            Follower(f1, w.sc, 1)
        s = StrayFleet(
            w,
            collect(c, c.keys.reference, Reference),
            collect(c, c.keys.status, LeaderStatus),
            collect(c, c.keys.events, WorldEvent),
            requests,
        )
        lb = client(router, fleet, "leader")
        try:
            leader = Leader(lb, w.sc, opts)
            threading.Thread(target=leader.planning_loop, daemon=True).start()
            assert until(s.refs, lambda r: True, timeout=30).agents == (0, 1)  # follower 2 was not there
            yield s
        finally:
            lb.close()


def test_a_follower_that_comes_back_far_from_the_team_closes_in_while_the_team_waits_and_is_taken_in(router, fleet):
    """Follower 2 comes up 9 m from the team after the first plan (made without it): the leader holds,
    saying it waits for follower 2, while follower 2 (the real follower logic) closes in along its
    route; once a team mate is within REJOIN_DISTANCE_M the leader takes it into a plan."""
    with stray_fleet(router, fleet, LeaderOptions(join_wait_s=0.5)) as s, client(router, fleet, "follower", 2) as fb:
        Follower(fb, s.w.sc, 2)
        waiting = until(s.statuses, lambda m: m.state == "holding" and "waiting for follower 2" in m.detail, timeout=30)
        back = until(s.refs, lambda r: 2 in r.agents, timeout=60)
        assert back.agents == (0, 1, 2)
        req = next(r for r in drained(s.requests) if r.request_id == back.plan_id)
        x2, team = np.asarray(req.followers[1]), np.vstack([req.start, req.followers[0]])
        gap = float(np.min(np.linalg.norm(team - x2, axis=1)))
        assert gap <= REJOIN_DISTANCE_M + 0.05, f"taken in {gap:.2f} m from the team"  # closed in first
        assert float(waiting.detail.split("(")[1].split(" m")[0]) > REJOIN_DISTANCE_M
    assert [e for e in drained(s.events) if e.kind == "collision"] == []


def test_a_follower_that_comes_back_after_the_goal_closes_in_and_the_team_re_forms_there(router, fleet):
    """The team (0, 1) reaches the goal; then follower 2 comes up 9 m away. It closes in, and the
    leader takes it in with a plan from the goal, which re-forms the team of three there."""
    with stray_fleet(router, fleet, LeaderOptions(join_wait_s=0.5), follower_1_moves=True) as s:
        until(s.statuses, lambda m: m.state == "reached", timeout=60)
        with client(router, fleet, "follower", 2) as fb:
            Follower(fb, s.w.sc, 2)
            back = until(s.refs, lambda r: 2 in r.agents, timeout=60)
            again = until(s.statuses, lambda m: m.state == "reached" and m.plan_id == back.plan_id, timeout=60)
            x = np.array(s.w.sim.x)
    req = next(r for r in drained(s.requests) if r.request_id == back.plan_id)
    goal = np.asarray(s.w.sc.goal)
    assert float(np.linalg.norm(np.asarray(req.start) - goal)) <= s.w.sc.goal_tolerance  # planned from the goal
    slots = x[0] + np.asarray(back.waypoints[-1].offsets)
    assert float(np.max(np.linalg.norm(x - slots, axis=1))) < 0.3, f"not re-formed: {x.round(2).tolist()} (at {again.t:.1f} s)"
    assert [e for e in drained(s.events) if e.kind == "collision"] == []


def test_a_follower_no_plan_takes_in_after_the_goal_leaves_the_mission_reached(router, fleet):
    """As above, but the planner finds no plan for the team of three: the leader goes back to
    "reached" saying why (before, it held, and after three such answers reported "failed" for a
    mission whose goal was reached) and does not ask for that follower again."""
    with stray_fleet(router, fleet, LeaderOptions(join_wait_s=0.5), follower_1_moves=True, refuse=lambda r: r.n_agents == 3) as s:
        until(s.statuses, lambda m: m.state == "reached", timeout=60)
        with client(router, fleet, "follower", 2) as fb:
            Follower(fb, s.w.sc, 2)
            back = until(s.statuses, lambda m: m.state == "reached" and "not taken in" in m.detail, timeout=60)
            assert "[2]" in back.detail and "no_path" in back.detail
            asked = [r for r in drained(s.requests) if r.n_agents == 3]
            assert len(asked) == 1
            # three stray checks of world time later: still reached, not asked again
            later = until(s.statuses, lambda m: m.t >= back.t + 3 * STRAY_CHECK_S + 0.5, timeout=30)
            assert later.state == "reached"
            assert [r for r in drained(s.requests) if r.n_agents == 3] == []


def test_the_team_waits_for_a_follower_closing_in_only_while_it_comes_nearer(router, fleet):
    """Follower 2's process is there (its token) but its robot never moves: the team waits
    rejoin_patience_s of world time for it, then goes on without it, never asking for it."""
    with stray_fleet(router, fleet, LeaderOptions(join_wait_s=0.5, rejoin_patience_s=2.0)) as s, client(router, fleet, "follower", 2):
        held = until(s.statuses, lambda m: m.state == "holding" and "waiting for follower 2" in m.detail, timeout=30)
        went_on = until(s.statuses, lambda m: m.state == "executing", timeout=30)
        waited = went_on.t - held.t
        assert 2.0 <= waited <= 2.0 + 1.0, f"waited {waited:.2f} s of world time"
        later: list[LeaderStatus] = []
        until(s.statuses, lambda m: later.append(m) or m.t > went_on.t + 1.0, timeout=30)
        assert not [m for m in later if "waiting for follower" in m.detail]  # and does not wait again
    asked = drained(s.requests)
    assert asked and all(len(r.followers or ()) == 1 for r in asked), [len(r.followers or ()) for r in asked]


def test_a_leader_started_before_its_followers_waits_for_one_says_so_and_plans_when_one_comes(router, fleet):
    """Started before every follower (the README's table lists the leader first), the leader used
    to give up waiting after join_wait_s and plan for itself alone, in a request the planner
    refused, again and again. It waits for a follower now, saying so in its status, and asks for
    the first plan once one is there (after join_wait_s for the others)."""
    requests: queue.Queue[PlanRequest] = queue.Queue()
    with Running(router, fleet) as w, _planner(router, fleet, requests), client(router, fleet) as c:
        statuses = collect(c, c.keys.status, LeaderStatus)
        lb = client(router, fleet, "leader")
        try:
            leader = Leader(lb, w.sc, LeaderOptions(join_wait_s=0.5))
            threading.Thread(target=leader.planning_loop, daemon=True).start()
            waiting = [until(statuses, lambda m: "none is running yet" in m.detail, timeout=30)]
            while len(waiting) < 8:  # 8 statuses (>= 2 s at most 0.3 s apart, 4 join waits) still waiting
                waiting.append(until(statuses, lambda m: True, timeout=10))
            assert all(m.state == "idle" and "none is running yet" in m.detail for m in waiting), waiting[-1]
            assert drained(requests) == []
            with client(router, fleet, "follower", 2):
                req = requests.get(timeout=30)
                assert req.n_agents == 2 and len(req.followers or ()) == 1
        finally:
            lb.close()


def test_a_world_restarted_without_its_snapshot_is_planned_for_in_the_shape_the_team_stands_in(router, fleet):
    """A world restarted without --state puts the team back at the start, in its start formation.
    The leader used to ask for the plan from there in the formation its old plan had reached (a
    walkthrough: the team at the start in a circle, a plan with no switch, then "formation stuck")."""
    requests: queue.Queue[PlanRequest] = queue.Queue()
    with Running(router, fleet, "single_file") as w, client(router, fleet, "planner") as pb, client(router, fleet) as c:

        def on_query(query):
            req = decode_as(query.payload.to_bytes(), PlanRequest)
            requests.put(req)
            reply(query, pb, answer(req))

        pb.queryable(pb.keys.plan, on_query)
        statuses = collect(c, c.keys.status, LeaderStatus)
        sc = w.sc
        with leading(router, fleet, sc, LeaderOptions(), moving=True):
            assert requests.get(timeout=30).start_formation == sc.start_formation
            moved = until(statuses, lambda s: s.state == "executing" and s.formation not in ("", sc.start_formation), timeout=60)
            with w.sim._lock:  # what a restart without a snapshot does: a new epoch, the team at the start
                w.sim.x = sc.start_positions()
                w.sim.vel[:] = 0.0
                w.sim.epoch += 1
            while True:  # (a replan asked for before the restart may come first)
                req = requests.get(timeout=30)
                if np.linalg.norm(np.subtract(req.start, sc.start)) < 0.5:
                    break
            assert req.start_formation == sc.start_formation != moved.formation, (req.start_formation, moved.formation)
