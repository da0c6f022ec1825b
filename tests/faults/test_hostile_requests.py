"""Hostile plan requests against a planner process: each gets a PlanError with the right code in
bounded time, the planner's memory stays bounded, and it keeps serving valid requests."""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest

from formation.shapes import make
from protocol.bus import Bus
from protocol.codec import decode_as
from protocol.config import BusOptions
from protocol.convert import plan_request, to_obstacle
from protocol.messages import PlanError, PlanReply
from tests.conftest import load
from tests.faults.fleet import Fleet

pytestmark = pytest.mark.timeout(300)
LIMIT_S = 3.0  # the requests' own time limit


def _base() -> dict[str, Any]:
    sc = load("open_field")
    req = plan_request(sc, "hostile", tuple(to_obstacle(b) for b in sc.world.obstacles), sc.start, None, time_limit_s=LIMIT_S)
    return req.to_wire()


def _huge_team(w: dict[str, Any]) -> dict[str, Any]:
    grid = make("grid", 1000, 1.2).offsets.tolist()
    return {**w, "n_agents": 1000, "formations": [{"name": "grid", "offsets": grid}], "start_formation": "grid", "goal_formation": None}


def _many_obstacles(w: dict[str, Any]) -> dict[str, Any]:
    rng = np.random.default_rng(1)
    boxes = [
        {"id": f"b{i}", "center": [float(x), float(y), 1.0], "size": [0.2, 0.2, 2.0], "yaw": 0.0}
        for i, (x, y) in enumerate(rng.uniform(0, 40, (10_000, 2)))
    ]
    return {**w, "obstacles": boxes}


def _one_slot(f: dict[str, Any]) -> dict[str, Any]:
    return {**f, "offsets": [[0.0, 0.0]]}


CASES: list[tuple[str, Callable[[dict[str, Any]], dict[str, Any]], set[str], str]] = [
    ("1000 agents", _huge_team, {"infeasible_start", "timeout", "invalid_request", "no_path"}, ""),
    ("absurd resolution", lambda w: {**w, "resolution": 1e-6}, {"invalid_request"}, "cell grid"),
    ("zero time limit", lambda w: {**w, "time_limit_s": 0.0}, {"invalid_request"}, "time_limit_s"),
    ("a time limit of a microsecond", lambda w: {**w, "time_limit_s": 1e-6}, {"timeout"}, ""),
    ("an hour's time limit", lambda w: {**w, "time_limit_s": 1e6}, {"invalid_request"}, "time_limit_s"),
    (
        "offsets of the wrong count",
        lambda w: {**w, "formations": [{**w["formations"][0], "offsets": [[0.0, 0.0]]}]},
        {"invalid_request"},
        "formations[0]",
    ),
    ("followers of the wrong count", lambda w: {**w, "followers": [[1.0, 1.0]] * 7}, {"invalid_request"}, "followers"),
    ("bounds of a continent", lambda w: {**w, "bounds": [[-9e5, -9e5], [9e5, 9e5]]}, {"invalid_request"}, "cell grid"),
    ("10000 obstacles", _many_obstacles, {"infeasible_start", "no_path", "timeout", "infeasible_goal"}, ""),
    ("negative safety distance", lambda w: {**w, "safety": {**w["safety"], "d_s": -1.0}}, {"invalid_request"}, "d_s"),
    ("a planner option of 1e300", lambda w: {**w, "planner_options": {**w["planner_options"], "scales": 1e300}}, {"invalid_request"}, ""),
]


def _rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise AssertionError("no VmRSS")


def test_hostile_requests_get_the_right_error_in_bounded_time_and_memory_and_the_planner_keeps_serving(tmp_path: Path) -> None:
    fleet = Fleet("open_field", tmp_path)
    try:
        fleet.start("router")
        planner = fleet.start("planner")
        with Bus(BusOptions(connect=(fleet.endpoint,), fleet=fleet.fleet, connect_timeout_s=30.0), "tool") as bus:

            def ask(payload: bytes) -> tuple[PlanReply | PlanError, float]:
                t0 = time.monotonic()
                replies = list(bus.session.get(bus.keys.plan, payload=payload, timeout=LIMIT_S + 30.0))
                took = time.monotonic() - t0
                assert len(replies) == 1, f"expected one answer, got {len(replies)}"
                r = replies[0]
                out = decode_as(r.ok.payload.to_bytes(), PlanReply) if r.ok is not None else decode_as(r.err.payload.to_bytes(), PlanError)
                return out, took

            deadline = time.monotonic() + 30
            while not any(r.ok is not None for r in bus.session.liveliness().get(bus.keys.alive("planner", 0), timeout=1.0)):
                assert time.monotonic() < deadline, "no planner came up"
            first, _ = ask(msgpack.packb(_base()))
            assert isinstance(first, PlanReply), first
            rss0 = _rss_mb(planner.pid)
            for name, mutate, codes, says in CASES:
                out, took = ask(msgpack.packb(mutate(_base()), use_bin_type=True))
                assert isinstance(out, PlanError), f"{name}: got a plan"
                assert out.code in codes, f"{name}: {out.code}: {out.message}"
                assert says in out.message, f"{name}: {out.message!r} does not name {says!r}"
                assert took < LIMIT_S + 20.0, f"{name}: answered after {took:.1f} s"
                assert planner.poll() is None, f"the planner died on {name}:\n{fleet.log('planner')[-2000:]}"
                print(f"{name:<32} {out.code:<17} {took:6.2f} s  {out.message[:80]}")
            grown = _rss_mb(planner.pid) - rss0
            assert grown < 400, f"the planner grew by {grown:.0f} MB over the hostile requests"
            again, _ = ask(msgpack.packb(_base()))
            assert isinstance(again, PlanReply), f"the planner stopped serving: {again}"
            print(f"planner RSS {rss0:.0f} MB -> {rss0 + grown:.0f} MB over {len(CASES)} hostile requests")
    finally:
        fleet.close()
