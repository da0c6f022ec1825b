"""The secure deployment (docs/security.md): mutual TLS with certificates made at test time, and
the router's access control by certificate common name (protocol/security.py). The mission runs
with every role on its own certificate; a client without a valid certificate cannot join; a client
with a certificate of another role cannot get a fake reference, fake obstacles, fake world state or
a fake plan answer accepted."""

from __future__ import annotations

import dataclasses
import json
import shutil
import subprocess
import threading
from pathlib import Path
from typing import Any

import pytest
import zenoh

from launcher.health_cmd import collect
from launcher.run_cmd import free_port
from protocol.bus import Bus, BusError
from protocol.codec import encode
from protocol.config import BusOptions, zenoh_config
from protocol.messages import AgentState, Obstacle, ObstacleSet, Reference, RefWaypoint, VelocityCommand, WorldState
from protocol.security import access_control, router_config
from tests.e2e.harness import ROOT
from tests.faults.certs import CA
from tests.faults.fleet import Fleet, Secure
from tests.integration.conftest import eventually, put_blocking

pytestmark = pytest.mark.timeout(300)


def _client(fleet: Fleet, tls: tuple[str, str, str] | None, timeout_s: float = 3.0) -> Bus:
    return Bus(BusOptions(connect=(fleet.endpoint,), fleet=fleet.fleet, connect_timeout_s=timeout_s, tls=tls), "tool")


def test_the_committed_secure_router_config_is_what_formation_secure_config_prints() -> None:
    want = router_config(["tls/0.0.0.0:7447"], "/etc/zenoh/certs/ca.pem", "/etc/zenoh/certs/router.pem", "/etc/zenoh/certs/router.key", 8)
    assert json.loads((ROOT / "deploy" / "zenohd-secure.json5").read_text()) == want


def test_access_control_denies_by_default_and_lets_a_follower_command_only_its_own_robot() -> None:
    acl = access_control(3)
    assert acl["default_permission"] == "deny" and acl["enabled"]
    rules = {r["id"]: r for r in acl["rules"]}
    assert rules["follower-2/publish"]["key_exprs"] == ["formation/@v1/*/agent/2/cmd"]
    assert not any(k.endswith("leader/reference") for k in rules["follower-2/publish"]["key_exprs"])
    published = {k for rid, r in rules.items() if rid.endswith("/publish") for k in r["key_exprs"]}
    owners = {k: [rid.split("/")[0] for rid, r in rules.items() if rid.endswith("/publish") and k in r["key_exprs"]] for k in published}
    assert owners["formation/@v1/*/world/state"] == ["world"] and owners["formation/@v1/*/leader/reference"] == ["leader"]
    assert [rid for rid, r in rules.items() if rid.endswith("/serve") and "formation/@v1/*/planner/plan" in r["key_exprs"]] == [
        "planner/serve"
    ]
    with pytest.raises(ValueError, match="tls/ endpoints only"):
        router_config(["tcp/0.0.0.0:7447"], "a", "b", "c")


def test_only_certified_roles_join_and_no_role_can_fake_another(tmp_path: Path) -> None:
    secure = Secure(tmp_path / "certs", max_followers=8)
    fleet = Fleet("narrow_passage", tmp_path, speed=2.0, secure=secure)
    try:
        obs = fleet.start_all()
        k = obs.bus.keys
        obs.wait_for(lambda s: s.statuses and s.statuses[-1].state == "executing" and s.statuses[-1].waypoint >= 2, 120, "under way")
        plans = {r.plan_id for r in obs.seen.references}

        # no certificate, and a certificate of a CA the router does not trust: not on the bus at all
        with pytest.raises(BusError):
            _client(fleet, None)
        rogue_ca = CA(tmp_path / "rogue")
        rogue_cert, rogue_key = rogue_ca.issue("leader")
        with pytest.raises(BusError):
            _client(fleet, (str(secure.ca.path), str(rogue_cert), str(rogue_key)))

        # a follower's certificate: it joins, but cannot speak for the leader, the world, the
        # operator or another follower, nor answer plan requests
        asked: list[Any] = []
        with _client(fleet, secure.files("follower-2"), timeout_s=10.0) as liar:
            n = fleet.sc.n
            wp = RefWaypoint((4.0, 20.0), "circle", tuple((0.0, float(i)) for i in range(n)))
            # every put blocks rather than drops for a slow receiver: what the router let through
            # would arrive, so what does not arrive was refused
            put_blocking(liar, k.reference, Reference("fake-plan", 0, tuple(range(n)), (wp,)))
            put_blocking(liar, k.obstacle("fake"), Obstacle("fake", (12.0, 20.0, 1.0), (1.0, 1.0, 2.0)))
            put_blocking(liar, k.state, WorldState(999_999.0, 10**9, tuple(AgentState(i, (0.0, float(i)), (0.0, 0.0)) for i in range(n))))
            put_blocking(liar, k.cmd(1), VelocityCommand(1, 0, (1.0, 0.0), "impostor"))
            served = threading.Event()

            def fake_planner(query: Any) -> None:
                asked.append(query)
                served.set()
                query.drop()

            mark = k.health("follower", 2)  # a key this certificate may serve on
            before = len(obs.bus.healths(mark))  # the real follower 2's Health

            def answer_mark(query: Any) -> None:
                with query:
                    query.reply(mark, encode(liar.health()))

            liar.queryable(k.plan, fake_planner)
            # a barrier for the refusal: a queryable the liar may declare, declared after the one it
            # may not; once the operator's get finds it, the router has dealt with the plan queryable
            liar.queryable(mark, answer_mark)
            eventually(lambda: len(obs.bus.healths(mark)) > before, "the liar's Health queryable at the operator")
            # the operator asks the planner: only the real one may be asked
            replies = list(obs.bus.session.get(k.plan, payload=b"junk", timeout=5.0))
            assert replies and all(r.err is not None for r in replies)  # the real planner's invalid_request
            # a barrier: a message the liar may send (its own command) arrives after the ones it may not
            # (sent again each second while waiting, should the observer be slow)
            barrier = VelocityCommand(2, 0, (0.0, 0.0), "barrier")
            obs.wait_for(
                lambda s: (2, "barrier") in s.cmd_plan_ids, 10, "its own command", poke=lambda: put_blocking(liar, k.cmd(2), barrier)
            )

        # the recorder may ask for what it joined too late for: the obstacle set and the reference
        with _client(fleet, secure.files("recorder"), timeout_s=10.0) as late:
            assert late.get_one(k.obstacle_set, ObstacleSet, timeout_s=5.0) is not None, "the recorder's get of the obstacle set"
            assert late.get_one(k.reference, Reference, timeout_s=5.0) is not None, "the recorder's get of the reference"

        assert not asked and not served.is_set(), "a follower's queryable was asked for plans"
        assert "fake-plan" not in {r.plan_id for r in obs.seen.references}
        assert (1, "impostor") not in obs.seen.cmd_plan_ids, "a follower commanded another robot"
        assert all(all(o.id != "fake" for o in s.obstacles) for s in obs.seen.obstacle_sets)
        assert all(t < 999_999.0 for t, _x in obs.seen.states), "a fake world state got through"
        assert {r.plan_id for r in obs.seen.references} >= plans

        obs.wait_for(lambda s: any(e.kind == "goal_reached" for e in s.events), 150, "the goal")
        assert not obs.seen.collisions()
    finally:
        fleet.close()


def test_the_make_certs_script_makes_certificates_the_secure_router_accepts(tmp_path: Path) -> None:
    if shutil.which("openssl") is None:
        pytest.skip("openssl is not installed (scripts/make-certs.sh needs it)")
    d = tmp_path / "certs"
    out = subprocess.run(["bash", str(ROOT / "scripts" / "make-certs.sh"), str(d), "2"], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert {p.name for p in d.glob("*.pem")} >= {"ca.pem", "router.pem", "world.pem", "tool.pem", "follower-1.pem", "follower-2.pem"}
    ep = f"tls/127.0.0.1:{free_port()}"
    cfg = tmp_path / "router.json5"
    cfg.write_text(json.dumps(router_config([ep], str(d / "ca.pem"), str(d / "router.pem"), str(d / "router.key"), 2)))
    with zenoh.open(zenoh_config(BusOptions(mode="router", config_file=str(cfg)))):
        opts = BusOptions(connect=(ep,), connect_timeout_s=5.0, tls=(str(d / "ca.pem"), str(d / "world.pem"), str(d / "world.key")))
        with (
            Bus(opts, "world") as world,
            Bus(dataclasses.replace(opts, tls=(str(d / "ca.pem"), str(d / "tool.pem"), str(d / "tool.key"))), "tool") as tool,
        ):
            # the world's Health was declared a moment ago: a get before the router knew of it finds
            # nothing (Bus.wait_queryable is no help here: behind this router's access control the
            # querier's match never came, seen with zenoh 1.10)
            got = eventually(lambda: collect(tool, 2.0), "the world's Health")
            assert [(h.role, h.id) for h in got] == [("world", "0")]
            assert world.session is not None
        with pytest.raises(BusError):
            Bus(dataclasses.replace(opts, tls=None), "world")
