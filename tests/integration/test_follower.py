"""The follower process's logic over real Zenoh, with stand-ins for the leader: a plan published
while a follower was away is fetched from the leader, and only the plan the leader follows."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from agents.follower import Follower
from planner_service.service import answer
from protocol.codec import encode
from protocol.convert import plan_request, reference_from_reply, to_obstacle
from protocol.messages import LeaderStatus, PlanReply, Reference
from tests.conftest import load
from tests.integration.conftest import client

pytestmark = pytest.mark.timeout(60)


def _reference(plan_id: str) -> Reference:
    sc = load("open_field")
    start = sc.library[[f.name for f in sc.library].index(sc.start_formation)]
    x = np.asarray(sc.start)[None] + start.offsets
    req = plan_request(sc, plan_id, tuple(to_obstacle(b) for b in sc.world.obstacles), tuple(sc.start), x[1:])
    reply = answer(req)
    assert isinstance(reply, PlanReply), reply
    return reference_from_reply(plan_id, 0, reply)


def test_a_follower_that_missed_the_plan_asks_the_leader_for_the_one_its_status_names(router, fleet):
    """The plan went out while this follower was away (a cut link, a late start: here it was never
    published at all). The leader's status names it, so the follower asks the leader's reference
    queryable for it; an answer that is not the status's plan (the leader moved on meanwhile) is
    not taken."""
    sc = load("open_field")
    old, current = _reference("plan-old"), _reference("plan-current")
    serving = [old]
    asked = [0]

    def on_query(q) -> None:
        asked[0] += 1
        q.reply(lb.keys.reference, encode(serving[0]))
        q.drop()

    with client(router, fleet, "follower", 1) as fb, client(router, fleet, "leader") as lb:
        follower = Follower(fb, sc, 1)  # no reference to be had yet: the start-up get finds nothing
        assert follower.ref is None
        lb.queryable(lb.keys.reference, on_query)

        def statuses_until(pred, timeout=20.0) -> None:
            deadline = time.monotonic() + timeout
            while not pred():
                assert time.monotonic() < deadline, f"not within {timeout} s ({asked[0]} gets)"
                lb.put(lb.keys.status, LeaderStatus(0.0, "executing", "plan-current", 1))
                threading.Event().wait(0.1)  # a leader's status period, not a synchronisation

        # The leader serves an older plan than its status names: not taken. A second get comes only
        # after the first answer was handled (one get at a time, its answer dispatched before the
        # get ends), so by then the follower has seen and refused it.
        statuses_until(lambda: asked[0] >= 2)
        assert follower.ref is None
        serving[0] = current
        statuses_until(lambda: follower.ref is not None)
        assert follower.ref is not None and follower.ref.plan_id == "plan-current"


def test_a_leader_gone_after_the_goal_is_the_runs_end_in_the_log_not_a_warning(router, fleet, caplog):
    import logging

    sc = load("open_field")
    with client(router, fleet, "follower", 1) as fb:
        follower = Follower(fb, sc, 1)
        with caplog.at_level(logging.INFO, logger="formation.follower"):
            follower._on_alive("leader", "0", False)  # under way: a lost leader is a warning
            follower.status = LeaderStatus(9.0, "reached", "plan-1", 5)
            follower._on_alive("leader", "0", False)  # a clean end: the leader stopped at the goal
    levels = [(r.levelname, r.getMessage()) for r in caplog.records if r.name == "formation.follower"]
    assert ("WARNING", "leader lost: holding") in levels
    assert ("INFO", "leader stopped after the goal was reached: holding") in levels
