"""The planner service over real Zenoh: valid, no-path and malformed requests, concurrency."""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Iterator

import msgpack
import pytest

from planner_service.service import PlannerService
from protocol.bus import Bus
from protocol.codec import decode_as, encode
from protocol.convert import plan_request, to_obstacle
from protocol.messages import PlanError, PlanReply, PlanRequest
from tests.conftest import load
from tests.integration.conftest import client

pytestmark = pytest.mark.timeout(120)


@pytest.fixture
def service(router, fleet):
    bus = client(router, fleet, "planner")
    svc = PlannerService(bus, workers=2)
    try:
        yield svc
    finally:
        svc.close()
        bus.close()


@contextlib.contextmanager
def asking(router: str, fleet: str) -> Iterator[Bus]:
    """A client that knows of the planner's queryable (a get sent before it does finds none)."""
    with client(router, fleet) as bus:
        assert bus.wait_queryable(bus.keys.plan, 10.0), "the planner's queryable never reached this client"
        yield bus


def request_for(name: str, rid: str, **kw) -> PlanRequest:
    sc = load(name)
    return plan_request(sc, rid, tuple(to_obstacle(b) for b in sc.world.obstacles), sc.start, None, **kw)


def ask(bus, payload: bytes, timeout: float = 60.0) -> PlanReply | PlanError:
    replies = list(bus.session.get(bus.keys.plan, payload=payload, timeout=timeout))
    assert len(replies) == 1, f"expected exactly one answer, got {len(replies)}"
    r = replies[0]
    if r.ok is not None:
        return decode_as(r.ok.payload.to_bytes(), PlanReply)
    return decode_as(r.err.payload.to_bytes(), PlanError)


def test_a_valid_request_gets_a_plan_from_start_to_goal(router, fleet, service):
    with asking(router, fleet) as bus:
        req = request_for("open_field", "ok-1")
        out = ask(bus, encode(req))
    assert isinstance(out, PlanReply), out
    assert out.request_id == "ok-1" and out.algorithm == "astar"
    assert out.waypoints[0].leader == pytest.approx(req.start)
    last = out.waypoints[-1].leader
    assert ((last[0] - req.goal[0]) ** 2 + (last[1] - req.goal[1]) ** 2) ** 0.5 <= req.resolution
    assert all(len(w.offsets) == req.n_agents and len(w.followers) == req.n_agents - 1 for w in out.waypoints)
    assert out.cost["total"] > 0 and out.stats["nodes_expanded"] > 0
    with asking(router, fleet) as bus:
        raw = msgpack.unpackb(next(iter(bus.session.get(bus.keys.plan, payload=encode(req), timeout=60.0))).ok.payload.to_bytes())
    assert all(type(raw["stats"][k]) is int for k in ("nodes_expanded", "edges_evaluated")) and type(raw["cost"]["switches"]) is int


def test_no_path_and_infeasible_requests_get_their_codes(router, fleet, service):
    with asking(router, fleet) as bus:
        out = ask(bus, encode(request_for("no_path", "np-1")))
        assert isinstance(out, PlanError) and out.code == "no_path" and out.request_id == "np-1"
        req = request_for("open_field", "inf-1")
        raw = req.to_wire()
        raw["start"] = [6.0, 7.5]  # inside box-a
        out = ask(bus, msgpack.packb(raw))
        assert isinstance(out, PlanError) and out.code == "infeasible_start" and "obstacle" in out.message


@pytest.mark.parametrize(
    ("payload", "code", "says"),
    [
        (b"\xc1garbage", "invalid_request", "MessagePack"),
        (msgpack.packb({"v": 9, "type": "PlanRequest"}), "unsupported_version", "version"),
        (msgpack.packb({"v": 1, "type": "PlanRequest", 3: 4}), "invalid_request", "a map key is not a string"),
        (msgpack.packb({"v": 1, "type": "PlanReply"}), "invalid_request", "expected a PlanRequest"),
        (None, "invalid_request", "no payload"),
    ],
)
def test_malformed_requests_get_a_plan_error_that_says_why(router, fleet, service, payload, code, says):
    with asking(router, fleet) as bus:
        replies = list(bus.session.get(bus.keys.plan, payload=payload, timeout=10.0))
    assert len(replies) == 1 and replies[0].err is not None
    err = decode_as(replies[0].err.payload.to_bytes(), PlanError)
    assert err.code == code and says in err.message


def test_schema_lies_in_a_request_are_refused_naming_the_field(router, fleet, service):
    raw = request_for("open_field", "lie-1").to_wire()
    raw["formations"][0]["offsets"] = raw["formations"][0]["offsets"][:2]  # wrong count
    with asking(router, fleet) as bus:
        out = ask(bus, msgpack.packb(raw))
    assert isinstance(out, PlanError) and out.code == "invalid_request" and "formations[0]" in out.message
    assert out.request_id == "lie-1"  # named even when the request does not decode


@pytest.mark.parametrize(
    ("patch", "says"),
    [
        (lambda raw: raw["formations"][0]["offsets"][0].__setitem__(0, 1.0), "formations[0].offsets[0]: the leader's slot must be [0, 0]"),
        (lambda raw: raw["obstacles"][0].__setitem__("shape", "sphere"), "obstacles[0].shape: 'sphere' is not a shape this build knows"),
        (lambda raw: raw.__setitem__("v", 2), "unsupported protocol version 2"),
    ],
)
def test_what_v1_cannot_mean_is_refused_not_guessed_and_the_error_names_the_request(router, fleet, service, patch, says):
    raw = request_for("open_field", "odd-1").to_wire()
    patch(raw)
    with asking(router, fleet) as bus:
        out = ask(bus, msgpack.packb(raw))
    assert isinstance(out, PlanError) and says in out.message and out.request_id == "odd-1", out


def greedy(rid: str, seconds: float = 30.0) -> bytes:
    """A request that plans for `seconds` (RRT* refining until its time limit)."""
    raw = request_for("narrow_passage", rid, algorithm="rrtstar", time_limit_s=seconds).to_wire()
    raw["planner_options"] = {**raw["planner_options"], "stop_at_first": 0.0, "refine_s": seconds, "max_iterations": 1e6}
    return msgpack.packb(raw)


def in_background(bus: Bus, payload: bytes, out: dict[str, tuple[float, PlanReply | PlanError]], name: str) -> threading.Thread:
    def run() -> None:
        replies = list(bus.session.get(bus.keys.plan, payload=payload, timeout=90.0))
        if replies:  # none when the test ends first and its session closes
            r = replies[0]
            got = decode_as(r.ok.payload.to_bytes(), PlanReply) if r.ok is not None else decode_as(r.err.payload.to_bytes(), PlanError)
            out[name] = (time.monotonic(), got)

    th = threading.Thread(target=run, daemon=True)
    th.start()
    return th


def until(pred, what: str, timeout: float = 20.0) -> None:
    end = time.monotonic() + timeout
    while not pred():
        assert time.monotonic() < end, f"timed out waiting for {what}"
        threading.Event().wait(0.01)


def test_the_leader_is_served_ahead_of_greedy_clients_who_are_capped_and_superseded(router, fleet, service):
    """Three greedy clients each ask for two 30 s plans (a third is refused busy, with when to ask
    again); they share one of the two workers, so the leader's plan is answered in its usual time
    plus one second at most; the leader's newer request supersedes its older one at once."""
    leader = f"{fleet}-00000001"
    with asking(router, fleet) as bus:
        t = time.monotonic()
        usual = ask(bus, encode(request_for("narrow_passage", f"{leader}-1")))
        usual_s = time.monotonic() - t
        assert isinstance(usual, PlanReply), usual
        answers: dict[str, tuple[float, PlanReply | PlanError]] = {}
        threads = [in_background(bus, greedy(f"greedy{c}-{k}"), answers, f"greedy{c}-{k}") for c in "abc" for k in (1, 2)]
        until(lambda: service.in_flight == 6, "six greedy requests in the service")
        third = ask(bus, greedy("greedya-3"))
        assert isinstance(third, PlanError) and third.code == "busy" and third.retry_after_s is not None and third.retry_after_s >= 0.5, (
            third
        )
        assert "client 'greedya' has 2 requests" in third.message, third.message
        t = time.monotonic()
        mine = ask(bus, encode(request_for("narrow_passage", f"{leader}-2")))
        took = time.monotonic() - t
        print(f"the leader's plan: {usual_s:.2f} s alone, {took:.2f} s beside three greedy clients")
        assert isinstance(mine, PlanReply), mine
        assert took <= usual_s + 1.0, f"the leader waited {took:.2f} s beside greedy clients, {usual_s:.2f} s alone"
        # the leader asks anew while a long request of its own plans: that one is answered at once, superseded
        threads.append(in_background(bus, greedy(f"{leader}-3"), answers, "leader-3"))
        until(lambda: any(j.req.request_id == f"{leader}-3" for j in service._running), "the leader's long request planning")
        t = time.monotonic()
        newer = ask(bus, encode(request_for("narrow_passage", f"{leader}-4")))
        assert isinstance(newer, PlanReply), newer
        until(lambda: "leader-3" in answers, "the superseded request answered", 15.0)
        at, out = answers["leader-3"]
        assert (
            isinstance(out, PlanError) and out.code == "timeout" and f"superseded by the leader's newer request {leader}-4" in out.message
        )
        assert at - t < 10.0, f"the superseded request was answered {at - t:.1f} s after the newer one came"
    # the rest run on until the service closes (the fixture), which stops their searches


def test_a_tree_larger_than_the_limit_is_refused_not_allocated(router, fleet, service):
    raw = request_for("narrow_passage", "huge-1", algorithm="rrtstar").to_wire()
    raw["planner_options"] = {**raw["planner_options"], "max_iterations": 1e9}
    with asking(router, fleet) as bus:
        out = ask(bus, msgpack.packb(raw))
    assert isinstance(out, PlanError) and out.code == "invalid_request" and "max_iterations must be at most" in out.message, out


def test_a_request_that_waited_out_its_time_limit_is_answered_without_planning():
    from planner_service.service import solve

    req = request_for("open_field", "late-1")
    out = solve(req, received=time.monotonic() - req.time_limit_s - 1.0)
    assert isinstance(out, PlanError) and out.code == "timeout" and "waited" in out.message, out


def test_a_quick_request_of_the_leader_is_not_stuck_behind_a_slow_one_of_another_client(router, fleet, service):
    slow = request_for("narrow_passage", "slow-1")
    quick = request_for("open_field", f"{fleet}-00000002-1")
    answered: dict[str, float] = {}
    lock = threading.Lock()
    with asking(router, fleet) as bus:

        def run(req: PlanRequest) -> None:
            out = ask(bus, encode(req))
            assert isinstance(out, PlanReply) and out.request_id == req.request_id
            with lock:
                answered[req.request_id] = time.monotonic()

        threads = [threading.Thread(target=run, args=(slow,))]
        threads[0].start()
        until(lambda: service.in_flight == 1, "the slow request being planned")
        threads.append(threading.Thread(target=run, args=(quick,)))
        threads[1].start()
        for t in threads:
            t.join(timeout=100)
    assert set(answered) == {"slow-1", quick.request_id}
    assert service.served == 2
    assert answered[quick.request_id] < answered["slow-1"]


def test_a_request_answered_without_a_plan_is_kept_for_replay(router, fleet, tmp_path):
    bus = client(router, fleet, "planner")
    svc = PlannerService(bus, workers=1, keep_failed=tmp_path / "failed")
    try:
        with asking(router, fleet) as c:
            assert isinstance(ask(c, encode(request_for("open_field", "ok/1"))), PlanReply)
            req = request_for("no_path", "np/1")  # a '/' in an id must not make a sub-folder
            out = ask(c, encode(req))
        assert isinstance(out, PlanError) and out.code == "no_path"
        kept = sorted((tmp_path / "failed").iterdir())
        assert [p.name for p in kept] == ["np_1.msgpack"]  # only the failure
        assert decode_as(kept[0].read_bytes(), PlanRequest) == req
    finally:
        svc.close()
        bus.close()


def test_a_recording_planner_puts_each_search_in_the_runs_recording_at_the_requests_time(router, fleet, tmp_path):
    import dataclasses

    import rerun

    from planner_service.recording import PlanRecording

    bus = client(router, fleet, "planner")
    rrd = tmp_path / "planner.rrd"
    svc = PlannerService(bus, workers=1, recording=PlanRecording(rrd, "run-1"))
    try:
        with asking(router, fleet) as c:
            first = ask(c, encode(dataclasses.replace(request_for("narrow_passage", "r-1"), t=2.5)))
            second = ask(c, encode(request_for("no_path", "r-2")))  # no time given: on the request timeline only
        assert isinstance(first, PlanReply) and isinstance(second, PlanError) and second.code == "no_path"
    finally:
        svc.close()
        svc.recording.close()  # type: ignore[union-attr]
        bus.close()
    store = rerun.chunk.RrdReader(rrd).store()
    logs, trees = [], set()
    for ch in store.stream().to_chunks():
        rb = ch.to_record_batch()
        if str(ch.entity_path) == "/log/planner":  # in the run's events view
            at = rb.column("sim_time").to_pylist() if "sim_time" in rb.schema.names else [None] * rb.num_rows
            logs += [(row[0], t) for row, t in zip(rb.column("TextLog:text").to_pylist(), at, strict=True)]
        elif str(ch.entity_path).startswith("/planner/search_tree/") and "LineStrips3D:strips" in rb.schema.names:
            trees.add(str(ch.entity_path).rsplit("/", 1)[1])
    logs.sort(key=lambda e: e[0])
    assert logs[0][0].startswith("r-1: ok (astar,") and logs[0][1].total_seconds() == 2.5
    assert logs[1][0].startswith("r-2: no_path (astar,") and logs[1][1] is None
    assert {"circle", "rectangle"} <= trees  # the narrow passage's search, by formation
