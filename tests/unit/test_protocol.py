"""Wire protocol v1: keys, typed messages, the validating codec, config options, conversions."""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import math
import re

import msgpack
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from formation.params import MAX_GRID_CELLS
from formation.shapes import from_offsets
from protocol.codec import MAX_PAYLOAD, decode, decode_as, encode
from protocol.config import DEFAULT_ENDPOINT, add_bus_arguments, bus_options
from protocol.convert import (
    RequestError,
    plan_request,
    predicted_offsets,
    problem_from_request,
    reference_from_reply,
    reply_from_result,
    to_obstacle,
)
from protocol.keys import Keys
from protocol.messages import (
    AgentState,
    DecodeError,
    Health,
    LeaderStatus,
    Obstacle,
    ObstacleSet,
    PlanError,
    PlanReply,
    PlanRequest,
    PlanWaypoint,
    Reference,
    RefWaypoint,
    VelocityCommand,
    WorldEvent,
    WorldState,
)
from tests.conftest import load

SAMPLES = [
    Obstacle("box-1", (1.0, 2.0, 1.0), (1.0, 1.0, 2.0), 0.3),
    ObstacleSet(3, (Obstacle("a", (0.0, 0.0, 1.0), (1.0, 1.0, 2.0)),), ((0.0, 0.0), (10.0, 5.0))),
    WorldState(1.5, 75, (AgentState(0, (1.0, 2.0), (0.1, 0.0)), AgentState(1, (0.0, 2.0), (0.0, 0.0))), 0.1, 7, 2, True),
    WorldEvent(2.0, "collision", (0, 1), "agents 0 and 1 touch"),
    VelocityCommand(1, 75, (0.5, -0.5), "p-1"),
    Reference(
        "p-1",
        2,
        (0, 1),
        (RefWaypoint((0.0, 0.0), "line", ((0.0, 0.0), (0.0, 1.0))), RefWaypoint((1.0, 0.0), "line", ((0.0, 0.0), (0.0, 1.0)), 0.9)),
    ),
    LeaderStatus(3.0, "executing", "p-1", 4, "line", "", 0.12),
    PlanError("r-1", "no_path", "the goal cannot be reached"),
    PlanReply(
        "r-1", "astar", (PlanWaypoint((0.0, 0.0), "line", 1.0, ((0.0, 0.0), (0.0, 1.0)), ((0.0, 1.0),)),), {"total": 1.0}, {"time_s": 0.1}
    ),
    Reference(  # with the plan's predicted followers (an added field)
        "p-2",
        2,
        (0, 1),
        (
            RefWaypoint((0.0, 0.0), "line", ((0.0, 0.0), (0.0, 1.0)), 1.0, ((0.0, 1.0),)),
            RefWaypoint((1.0, 0.0), "line", ((0.0, 0.0), (0.0, 1.0)), 1.0, ((0.9, 1.1),)),
        ),
    ),
    Health("leader", "0", 4242, 3.5, {"k/cmd": 1}, {}, True, "held", "9f3a0c1d2e4b5a67"),
]


@pytest.mark.parametrize("msg", SAMPLES, ids=lambda m: type(m).__name__)
def test_every_message_round_trips_through_the_codec(msg):
    data = encode(msg)
    assert decode(data) == msg
    assert decode_as(data, type(msg)) == msg
    raw = msgpack.unpackb(data)
    assert raw["v"] == 1 and raw["type"] == type(msg).__name__


def test_a_plan_request_round_trips_and_becomes_the_same_problem():
    sc = load("narrow_passage")
    req = plan_request(sc, "r-7", tuple(to_obstacle(b) for b in sc.world.obstacles), sc.start, None)
    back = decode_as(encode(req), PlanRequest)
    assert back == req
    problem, opts = problem_from_request(back)
    assert problem.n == sc.n and problem.goal == sc.goal and problem.start_formation == sc.start_formation
    assert [f.name for f in problem.library] == [f.name for f in sc.library]
    assert all(np.allclose(a.offsets, b.offsets) for a, b in zip(problem.library, sc.library, strict=True))
    assert problem.model.world.n_obstacles == sc.world.n_obstacles
    assert opts.resolution == sc.planner.astar.resolution  # type: ignore[union-attr]


def test_a_plan_requests_time_travels_when_given_and_is_refused_when_not_a_time():
    import dataclasses

    sc = load("open_field")
    req = plan_request(sc, "r-8", (), sc.start, None)
    assert "t" not in msgpack.unpackb(encode(req)) and decode_as(encode(req), PlanRequest).t is None  # optional
    timed = dataclasses.replace(req, t=12.5)
    assert decode_as(encode(timed), PlanRequest).t == 12.5
    for bad, says in ((-1.0, "out of range"), (math.nan, "finite"), ("soon", "number")):
        raw = msgpack.unpackb(encode(timed))
        raw["t"] = bad
        with pytest.raises(DecodeError, match=f"t: .*{says}"):
            decode_as(msgpack.packb(raw), PlanRequest)


def test_a_leader_left_alone_is_planned_for_its_request_has_no_followers():
    """The leader of a team whose followers are all lost sends `followers: []`; msgpack gives that
    back as a list of no pairs, which the planner refused ("must be 0 pairs, got shape (0,)")."""
    from planner_service.service import answer

    sc = load("narrow_passage").for_team(1)
    req = plan_request(sc, "r-solo", tuple(to_obstacle(b) for b in sc.world.obstacles), sc.start, np.zeros((0, 2)))
    back = decode_as(encode(req), PlanRequest)
    reply = answer(back)
    assert isinstance(reply, PlanReply), reply
    assert np.allclose(reply.waypoints[-1].leader, sc.goal, atol=sc.goal_tolerance)


def test_rrt_star_options_travel_whole_booleans_included():
    sc = load("narrow_passage")
    sc = dataclasses.replace(
        sc, planner=dataclasses.replace(sc.planner, rrtstar=dataclasses.replace(sc.planner.rrtstar, stop_at_first=True, informed=False))
    )
    req = plan_request(sc, "r", (), sc.start, None, algorithm="rrtstar")
    assert req.planner_options["stop_at_first"] == 1.0 and req.planner_options["informed"] == 0.0
    _, opts = problem_from_request(decode_as(encode(req), PlanRequest))
    assert opts == sc.planner.rrtstar  # the seed, the booleans and every number as the scenario has them


def test_a_running_teams_rrt_star_request_refines_for_a_bounded_time():
    from agents.leader import live_request

    sc = load("narrow_passage")
    req = plan_request(sc, "r", (), sc.start, None, algorithm="rrtstar")
    assert "refine_s" not in req.planner_options  # unlimited (the default) travels as absent
    live = live_request(req, 2.0)
    assert live.planner_options["refine_s"] == 2.0
    _, opts = problem_from_request(decode_as(encode(live), PlanRequest))
    assert opts.refine_s == 2.0  # type: ignore[union-attr]
    own = dataclasses.replace(req, planner_options={**req.planner_options, "refine_s": 0.5})  # the scenario's, smaller
    assert live_request(own, 2.0).planner_options["refine_s"] == 0.5
    assert live_request(req, math.inf) == req
    astar_req = plan_request(sc, "r", (), sc.start, None, algorithm="astar")
    assert live_request(astar_req, 2.0) == astar_req


def test_a_start_formation_goes_by_its_library_name_unless_it_is_a_new_shape():
    sc = load("narrow_passage")
    rect = next(f for f in sc.library if f.name == "rectangle")
    swapped = from_offsets("rectangle", rect.offsets[[0, 2, 1, 3, 5, 4]])  # slots as a plan assigned them
    req = plan_request(sc, "r", (), sc.start, None, swapped)
    assert req.start_formation == "rectangle" and len(req.formations) == len(sc.library)
    wider = rect.scaled(1.2)  # a scaled copy the library does not hold travels with the request
    req = plan_request(sc, "r", (), sc.start, None, wider)
    assert req.start_formation == "rectangle-current" and len(req.formations) == len(sc.library) + 1
    problem, _ = problem_from_request(req)
    assert np.allclose(problem.formation("rectangle-current").offsets, wider.offsets)


def test_unknown_fields_are_ignored():
    raw = msgpack.unpackb(encode(SAMPLES[4]))
    raw["future_field"] = [1, 2, 3]
    assert decode(msgpack.packb(raw)) == SAMPLES[4]


def test_a_health_reply_from_before_claims_decodes_with_no_claim():
    raw = msgpack.unpackb(encode(SAMPLES[-1]))
    del raw["claim"], raw["nonce"]
    h = decode(msgpack.packb(raw))
    assert isinstance(h, Health) and (h.claim, h.nonce, h.pid) == ("", "", 4242)
    raw["claim"] = "leased"  # a newer version's: counts as holding the role
    assert decode(msgpack.packb(raw)).claim == "held"  # type: ignore[union-attr]
    raw["claim"] = 3
    with pytest.raises(DecodeError, match="claim: expected a string"):
        decode(msgpack.packb(raw))


def _mutated(msg, path, value):
    raw = msgpack.unpackb(encode(msg))
    d = raw
    for k in path[:-1]:
        d = d[k]
    d[path[-1]] = value
    return msgpack.packb(raw)


@pytest.mark.parametrize(
    ("msg", "path", "value", "says"),
    [
        (SAMPLES[2], ("agents", 0, "p"), [math.nan, 0.0], "finite"),
        (SAMPLES[2], ("agents", 0, "p"), [math.inf, 0.0], "finite"),
        (SAMPLES[2], ("agents", 0, "p"), [1.0], "expected 2 entries"),
        (SAMPLES[2], ("tick",), -1, "out of range"),
        (SAMPLES[2], ("tick",), "7", "integer"),
        (SAMPLES[2], ("collisions",), -2, "out of range"),
        (SAMPLES[2], ("goal_reached",), 1, "true or false"),
        (SAMPLES[0], ("size",), [1.0, -1.0, 1.0], "out of range"),
        (SAMPLES[0], ("size",), [1.0, 1e9, 1.0], "out of range"),
        (SAMPLES[0], ("id",), "", "empty"),
        (SAMPLES[4], ("u",), [1e300, 0.0], "out of range"),
        (SAMPLES[5], ("waypoints", 0, "offsets"), [[0.0, 0.0]], "expected 2 entries"),
        (SAMPLES[5], ("agents",), [1, 0], "leader"),
        (SAMPLES[9], ("waypoints", 1, "followers"), [[0.9, 1.1], [0.0, 0.0]], "waypoints[1].followers: expected 1 entries"),
        (SAMPLES[9], ("waypoints", 0, "followers", 0), [math.nan, 1.0], "finite"),
        (SAMPLES[6], ("state",), "dancing", "not one of"),
        (SAMPLES[1], ("bounds",), [[5.0, 0.0], [1.0, 5.0]], "below"),
        (SAMPLES[1], ("v",), 2, "version"),
        (SAMPLES[1], ("type",), "Teleport", "unknown message type"),
    ],
)
def test_lies_are_refused_with_the_field_and_the_reason(msg, path, value, says):
    with pytest.raises(DecodeError) as e:
        decode(_mutated(msg, path, value))
    assert says in str(e.value)
    if path == ("v",):
        assert e.value.code == "unsupported_version"


def test_garbage_truncation_and_oversize_are_refused():
    good = encode(SAMPLES[2])
    for bad in (b"", b"\xc1", good[: len(good) // 2], b"\x92\x01\x02", good + b"\x00", msgpack.packb([1, 2])):
        with pytest.raises(DecodeError):
            decode(bad)
    with pytest.raises(DecodeError, match="larger than the limit"):
        decode(b"\x00" * (MAX_PAYLOAD + 1))
    with pytest.raises(DecodeError, match="expected a WorldState"):
        decode_as(encode(SAMPLES[0]), WorldState)


@given(st.binary(max_size=512))
def test_random_bytes_never_raise_anything_but_a_decode_error(data):
    with contextlib.suppress(DecodeError):
        decode(data)


json_like = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**63), 2**63 - 1) | st.floats() | st.text(max_size=8),
    lambda kids: st.lists(kids, max_size=4) | st.dictionaries(st.text(max_size=8), kids, max_size=4),
    max_leaves=20,
)


@given(
    st.sampled_from(SAMPLES),
    st.sampled_from(["agents", "p", "u", "waypoints", "offsets", "size", "center", "t", "tick", "id", "bounds"]),
    json_like,
)
def test_schema_shaped_lies_are_refused_or_decoded_to_valid_messages(msg, key, value):
    raw = msgpack.unpackb(encode(msg))
    raw[key] = value
    try:
        out = decode(msgpack.packb(raw))
    except DecodeError:
        return
    # whatever got through is a well-formed message: it encodes and decodes to itself
    assert decode(encode(out)) == out


def test_a_reference_carries_the_predicted_followers_only_when_it_has_them():
    plain, predicted = SAMPLES[5], SAMPLES[9]
    assert all("followers" not in w for w in msgpack.unpackb(encode(plain))["waypoints"])  # as before the field was added
    assert all(w.followers == () for w in decode_as(encode(plain), Reference).waypoints)
    reply = SAMPLES[8]
    ref = reference_from_reply("p-3", 0, reply)
    assert [w.followers for w in ref.waypoints] == [w.followers for w in reply.waypoints]
    assert decode_as(encode(ref), Reference) == ref
    assert decode_as(encode(predicted), Reference).waypoints[1].followers == ((0.9, 1.1),)
    # relative to each waypoint's leader, leader row zero; nothing without the prediction
    assert np.allclose(predicted_offsets(predicted), [[[0.0, 0.0], [0.0, 1.0]], [[0.0, 0.0], [-0.1, 1.1]]])
    assert predicted_offsets(plain) is None


def test_keys_are_spelled_once_and_parse_back():
    k = Keys("alpha")
    assert k.state == "formation/@v1/alpha/world/state"
    assert k.cmd(3) == "formation/@v1/alpha/agent/3/cmd" and k.parse_cmd(k.cmd(3)) == 3
    assert k.parse_cmd("formation/@v1/beta/agent/3/cmd") is None
    assert k.parse_obstacle(k.obstacle("box-1")) == "box-1"
    assert k.request_id("0612", 3) == "alpha-0612-3" and k.leaders_request(k.request_id("0612", 3))
    assert not k.leaders_request("r1") and not Keys("alp").leaders_request(k.request_id("0612", 3))
    assert k.alive("follower", 2) == "@formation/v1/alpha/alive/follower/2"
    assert k.parse_alive(k.alive("follower", 2)) == ("follower", "2")
    for bad in ("a/b", "*", "", "x y"):
        with pytest.raises(ValueError):
            k.obstacle(bad)
    with pytest.raises(ValueError):
        Keys("fleet/**")


def _args(*argv):
    p = argparse.ArgumentParser()
    add_bus_arguments(p)
    return p.parse_args(list(argv))


def test_bus_options_flags_win_over_the_environment_and_default_to_loopback():
    env = {"FORMATION_CONNECT": "tcp/10.0.0.1:7447, tcp/10.0.0.2:7447", "FORMATION_FLEET": "blue", "FORMATION_MODE": "peer"}
    o = bus_options(_args(), env)
    assert o.connect == ("tcp/10.0.0.1:7447", "tcp/10.0.0.2:7447") and o.fleet == "blue" and o.mode == "peer"
    o = bus_options(_args("-e", "tcp/127.0.0.1:9000", "--fleet", "red", "-m", "client"), env)
    assert o.connect == ("tcp/127.0.0.1:9000",) and o.fleet == "red" and o.mode == "client"
    assert bus_options(_args(), {}).connect == (DEFAULT_ENDPOINT,)
    with pytest.raises(ValueError, match="peer or client"):
        bus_options(_args(), {"FORMATION_MODE": "satellite"})


def test_zenoh_config_turns_multicast_scouting_off():
    import json

    from protocol.config import BusOptions, zenoh_config

    conf = json.loads(zenoh_config(BusOptions(connect=("tcp/127.0.0.1:7447",))).get_json("scouting/multicast/enabled"))
    assert conf is False


def test_routers_and_peers_close_a_stalled_link_well_within_the_lease():
    # a must-arrive message towards a dead link stalls what a router forwards behind it; the stall
    # must end before the sessions waiting behind it miss their lease (a keep-alive per quarter lease)
    import json

    from protocol.config import BLOCK_WAIT_KEY, BusOptions, zenoh_config

    for mode in ("router", "peer"):
        opts = BusOptions(listen=("tcp/127.0.0.1:7447",), mode=mode)
        conf = zenoh_config(opts)
        wait_ms = json.loads(conf.get_json(BLOCK_WAIT_KEY)) / 1000
        lease_ms = json.loads(conf.get_json("transport/link/tx/lease"))
        assert lease_ms == opts.lease_ms
        assert wait_ms + lease_ms / 4 < lease_ms, (mode, wait_ms)
    client = zenoh_config(BusOptions(connect=("tcp/127.0.0.1:7447",)))
    assert json.loads(client.get_json(BLOCK_WAIT_KEY)) == 5_000_000  # zenoh's default: a client routes nothing


def test_unusable_requests_are_refused_with_a_reason():
    sc = load("narrow_passage")
    req = plan_request(sc, "r", (), sc.start, None)
    raw = req.to_wire()
    raw["formations"][0]["offsets"][1] = list(raw["formations"][0]["offsets"][2])  # two slots on one spot
    with pytest.raises(RequestError, match="formations\\[0\\]") as e:
        problem_from_request(PlanRequest.from_wire(raw))
    assert e.value.code == "invalid_request"
    raw = req.to_wire()
    raw["resolution"] = 0.001
    with pytest.raises(RequestError, match=f"{MAX_GRID_CELLS:,}"):
        problem_from_request(PlanRequest.from_wire(raw))
    raw = plan_request(sc, "r", (), sc.start, None, algorithm="rrtstar").to_wire()  # RRT*'s guide grid
    raw["planner_options"]["guide_resolution"] = 0.001
    with pytest.raises(RequestError, match=f"guide grid over these bounds; the limit is {MAX_GRID_CELLS:,}"):
        problem_from_request(PlanRequest.from_wire(raw))
    raw = req.to_wire()
    raw["robot_size"] = [0.8, 0.8, 0.3]  # diagonal 1.13 m > d_c = 1: the collision barrier would never act
    with pytest.raises(RequestError, match=re.escape("parameters: safety needs d_c > the pair safety distance 1.131 m")):
        problem_from_request(PlanRequest.from_wire(raw))
    raw = req.to_wire()
    raw["followers"] = [[0.0, 0.0]]
    with pytest.raises(DecodeError, match="followers"):
        PlanRequest.from_wire(raw)


def test_plan_results_become_replies_or_errors():
    from formation.planning.problem import PlanResult

    err = reply_from_result("r", PlanResult("no_path", "astar", "walls everywhere"))
    assert isinstance(err, PlanError) and err.code == "no_path" and "walls" in err.message
    err = reply_from_result("r", PlanResult("cancelled", "rrtstar"))
    assert isinstance(err, PlanError) and err.code == "timeout"


def test_an_obstacle_events_detail_is_read_back_as_the_world_writes_it():
    from protocol.messages import obstacle_detail, parse_obstacle_detail

    assert obstacle_detail("rock", 7) == "obstacle 'rock', revision 7"
    assert obstacle_detail("rock", 7, [0, 3]) == "obstacle 'rock', revision 7; it overlaps agents [0, 3]"
    for oid, rev, under in (("rock", 7, ()), ("it's", 12, [1]), ("a-b_c", 0, [])):
        assert parse_obstacle_detail(obstacle_detail(oid, rev, under)) == (oid, rev)
    assert parse_obstacle_detail("leader at (1.00, 2.00)") is None
    assert parse_obstacle_detail("obstacle 'rock', revision 71x") is None


def test_an_ip_endpoints_protocol_host_and_port_are_read_once_for_everyone():
    from protocol.config import ip_address

    assert ip_address("tcp/127.0.0.1:7447") == ("tcp", "127.0.0.1", 7447)
    assert ip_address("tls/[::1]:7448#iface=lo") == ("tls", "::1", 7448)
    assert ip_address("unixsock-stream//tmp/sock") is None
    with pytest.raises(ValueError, match="host:port"):
        ip_address("tcp/127.0.0.1")
