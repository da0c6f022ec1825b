"""The secure deployment (docs/security.md): mutual TLS with certificates made at test time, and
the router's access control by certificate common name (protocol/security.py). The mission runs
with every role on its own certificate; a client without a valid certificate cannot join; a client
with a certificate of another role cannot get a fake reference, fake obstacles, fake world state or
a fake plan answer accepted."""

from __future__ import annotations

import dataclasses
import json
import os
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
    want = router_config(["tls/0.0.0.0:7447"], "/etc/zenoh/certs/ca.pem", "/etc/zenoh/certs/cert.pem", "/etc/zenoh/certs/key.pem", 8)
    assert json.loads((ROOT / "deploy" / "zenohd-secure.json5").read_text()) == want


def test_access_control_denies_by_default_and_lets_a_follower_command_only_its_own_robot_of_its_own_fleet() -> None:
    acl = access_control(3, ("default", "blue"))
    assert acl["default_permission"] == "deny" and acl["enabled"]
    rules = {r["id"]: r for r in acl["rules"]}
    assert rules["follower-2.default/publish"]["key_exprs"] == ["formation/@v1/default/agent/2/cmd"]
    assert rules["follower-2.blue/publish"]["key_exprs"] == ["formation/@v1/blue/agent/2/cmd"]
    assert not any(k.endswith("leader/reference") for k in rules["follower-2.default/publish"]["key_exprs"])
    # every rule names its fleet: no wildcard over fleets, and a subject's keys are its own fleet's
    for rid, r in rules.items():
        fleet = rid.split("/")[0].split(".", 1)[1]
        assert all(k.startswith((f"formation/@v1/{fleet}/", f"@formation/v1/{fleet}/")) for k in r["key_exprs"]), (rid, r["key_exprs"])
    published = {k for rid, r in rules.items() if rid.endswith("/publish") for k in r["key_exprs"]}
    owners = {k: [rid.split("/")[0] for rid, r in rules.items() if rid.endswith("/publish") and k in r["key_exprs"]] for k in published}
    assert owners["formation/@v1/default/world/state"] == ["world.default"]
    assert owners["formation/@v1/default/leader/reference"] == ["leader.default"]
    assert sorted(owners["formation/@v1/default/leader/goal"]) == ["bridge.default", "operator.default"]
    assert [rid for rid, r in rules.items() if rid.endswith("/serve") and "formation/@v1/default/planner/plan" in r["key_exprs"]] == [
        "planner.default/serve"
    ]
    # the observer: everything to read, nothing to say
    observer = {rid.split("/")[1] for rid in rules if rid.startswith("observer.default/")}
    assert {"subscribe", "ask"} <= observer and not observer & {"publish", "serve", "alive", "health"}, observer
    assert {s["id"] for s in acl["subjects"]} >= {"observer.default", "observer.blue", "follower-3.blue", "tool.default"}
    with pytest.raises(ValueError, match="tls/ endpoints only"):
        router_config(["tcp/0.0.0.0:7447"], "a", "b", "c")
    with pytest.raises(ValueError, match="fleet name"):
        access_control(3, ("a/b",))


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

        # an observer's certificate: it reads everything and can say nothing. Its obstacle put and
        # reference put are refused; its get of the obstacle set is answered (the world applies
        # what it received before answering, so the answer would hold the obstacle had it passed)
        n = fleet.sc.n
        wp = RefWaypoint((4.0, 20.0), "circle", tuple((0.0, float(i)) for i in range(n)))
        with _client(fleet, secure.files("observer"), timeout_s=10.0) as observer:
            put_blocking(observer, k.reference, Reference("observer-plan", 0, tuple(range(n)), (wp,)))
            put_blocking(observer, k.obstacle("observed"), Obstacle("observed", (12.0, 20.0, 1.0), (1.0, 1.0, 2.0)))
            seen = observer.get_one(k.obstacle_set, ObstacleSet, timeout_s=5.0)
            assert seen is not None and all(o.id != "observed" for o in seen.obstacles), "the observer's get, or its obstacle got in"
            sets_before = len(obs.seen.obstacle_sets)
            # the world's next set reaches the operator after anything the router forwarded before it
            obs.wait_for(lambda s: len(s.obstacle_sets) > sets_before, 5, "the world's next obstacle set")
        # a certificate of another fleet on the same router and CA: nothing it sends gets into this fleet
        with _client(fleet, secure.files("follower-1", secure.other), timeout_s=10.0) as stranger:
            put_blocking(stranger, k.cmd(1), VelocityCommand(1, 0, (1.0, 0.0), "other-fleet"))
            put_blocking(stranger, k.obstacle("stranger"), Obstacle("stranger", (12.0, 20.0, 1.0), (1.0, 1.0, 2.0)))
            assert stranger.get_one(k.obstacle_set, ObstacleSet, timeout_s=3.0) is None, "another fleet's certificate was answered"

        # a follower's certificate: it joins, but cannot speak for the leader, the world, the
        # operator or another follower, nor answer plan requests (the barrier at its end comes after
        # the stranger's puts too)
        asked: list[Any] = []
        with _client(fleet, secure.files("follower-2"), timeout_s=10.0) as liar:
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
        assert (1, "other-fleet") not in obs.seen.cmd_plan_ids, "another fleet's follower commanded this fleet's robot"
        assert "observer-plan" not in {r.plan_id for r in obs.seen.references}, "the observer put a reference"
        assert all(all(o.id not in ("fake", "observed", "stranger") for o in s.obstacles) for s in obs.seen.obstacle_sets)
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
    env = {k: v for k, v in os.environ.items() if k != "FORMATION_FLEET"}
    out = subprocess.run(
        ["bash", str(ROOT / "scripts" / "make-certs.sh"), str(d), "2"], capture_output=True, text=True, timeout=120, env=env
    )
    assert out.returncode == 0, out.stderr
    # a folder per service with the CA's certificate, its own certificate and key; the CA's key apart
    roles = {"world", "planner", "leader", "recorder", "tool", "operator", "observer", "bridge", "follower-1", "follower-2"}
    assert {p.name for p in (d / "default").iterdir()} == roles
    for folder in [d / "router", *(d / "default" / r for r in roles)]:
        assert {p.name for p in folder.iterdir()} == {"ca.pem", "cert.pem", "key.pem"}, folder
        assert (folder / "key.pem").stat().st_mode & 0o077 == 0, f"{folder}/key.pem is readable by others"
    assert (d / "ca.key").is_file() and not list(d.glob("*/**/ca.key"))
    cn = subprocess.run(
        ["openssl", "x509", "-in", str(d / "default" / "follower-2" / "cert.pem"), "-noout", "-subject"], capture_output=True, text=True
    )
    assert "follower-2.default" in cn.stdout, cn.stdout
    ep = f"tls/127.0.0.1:{free_port()}"
    cfg = tmp_path / "router.json5"
    r = d / "router"
    cfg.write_text(json.dumps(router_config([ep], str(r / "ca.pem"), str(r / "cert.pem"), str(r / "key.pem"), 2)))
    w, t = d / "default" / "world", d / "default" / "tool"
    with zenoh.open(zenoh_config(BusOptions(mode="router", config_file=str(cfg)))):
        opts = BusOptions(connect=(ep,), connect_timeout_s=5.0, tls=(str(w / "ca.pem"), str(w / "cert.pem"), str(w / "key.pem")))
        with (
            Bus(opts, "world") as world,
            Bus(dataclasses.replace(opts, tls=(str(t / "ca.pem"), str(t / "cert.pem"), str(t / "key.pem"))), "tool") as tool,
        ):
            # the world's Health was declared a moment ago: a get before the router knew of it finds
            # nothing (Bus.wait_queryable is no help here: behind this router's access control the
            # querier's match never came, seen with zenoh 1.10)
            got = eventually(lambda: collect(tool, 2.0), "the world's Health")
            assert [(h.role, h.id) for h in got] == [("world", "0")]
            assert world.session is not None
        with pytest.raises(BusError):
            Bus(dataclasses.replace(opts, tls=None), "world")
