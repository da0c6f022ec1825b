"""The secure deployment's router configuration: TLS with client certificates (mTLS) and Zenoh
access control by certificate common name, so each role may publish, subscribe, serve and ask only
what PROTOCOL.md gives it, in its own fleet only. Pure: it builds the JSON the router reads
(`formation secure-config` writes it; deploy/zenohd-secure.json5 is its output for the container
paths).

Certificate common names are `<role>.<fleet>` (`follower-1.default`: a fleet name has no `/`, and a
role no `.`): `world`, `planner`, `leader`, `recorder`, `follower-<k>` (k >= 1), `tool` (an
operator's command-line tools: `formation obstacle`, `formation health`, `formation run`'s watcher),
`operator` (a tool that may also set the mission's goal), `observer` (viewers, dashboards: may
subscribe to and ask for everything of its fleet, publish nothing) and `bridge` (the ROS 2 bridge:
an observer that may set the goal). Every rule names the fleet: a certificate of one fleet can do
nothing in another on a shared router, even with a shared CA. A follower may command only its own
robot.

How Zenoh applies the rules (default deny): a message passes the router only when the sender's
rule allows it *ingress* and the receiver's rule allows it *egress*; declarations (subscriber,
queryable, liveliness token) need allowing too. So a role that subscribes to K gets ingress
`declare_subscriber` and egress `put`/`delete` on K; one that serves K gets ingress
`declare_queryable` and `reply` and egress `query` on K; one that asks K gets ingress `query` and
egress `reply` on K.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from protocol.config import router_link_rx, router_link_tx
from protocol.keys import DEFAULT_FLEET, check_chunk
from protocol.limits import router_filters


def subject(role: str, fleet: str) -> str:
    """A certificate's common name: `<role>.<fleet>`."""
    return f"{role}.{check_chunk(fleet, 'fleet name')}"


@dataclass(frozen=True)
class Access:
    publish: tuple[str, ...] = ()
    subscribe: tuple[str, ...] = ()
    serve: tuple[str, ...] = ()
    ask: tuple[str, ...] = ()


def role_access(max_followers: int, fleet: str = DEFAULT_FLEET) -> dict[str, Access]:
    """role (the common name without its fleet) -> what it may do in that fleet."""
    P = f"formation/@v1/{check_chunk(fleet, 'fleet name')}"  # the key prefix, as PROTOCOL.md writes it
    A = f"@formation/v1/{fleet}"  # liveliness and health
    follower_sub = (f"{P}/world/obstacle_set", f"{P}/leader/reference", f"{P}/leader/status", f"{P}/world/state")
    watch = Access(
        subscribe=(f"{P}/**",),
        ask=(f"{P}/world/obstacle_set", f"{P}/world/obstacles/*", f"{P}/leader/reference", f"{P}/leader/goal", f"{A}/health/**"),
    )
    tool = Access(publish=(f"{P}/world/obstacles/*",), subscribe=watch.subscribe, ask=(*watch.ask, f"{P}/planner/plan"))
    out = {
        "world": Access(
            publish=(f"{P}/world/state", f"{P}/world/obstacle_set", f"{P}/world/events"),
            subscribe=(f"{P}/agent/*/cmd", f"{P}/world/obstacles/*"),
            serve=(f"{P}/world/obstacles/*", f"{P}/world/obstacle_set"),
        ),
        "planner": Access(serve=(f"{P}/planner/plan",)),
        "leader": Access(
            publish=(f"{P}/agent/0/cmd", f"{P}/leader/reference", f"{P}/leader/status"),
            subscribe=(f"{P}/world/obstacle_set", f"{P}/world/state", f"{P}/leader/goal"),
            serve=(f"{P}/leader/reference", f"{P}/leader/goal"),
            ask=(f"{P}/world/obstacle_set", f"{P}/planner/plan"),
        ),
        # it asks for the obstacle set and the reference it joined too late for (Bus.ask)
        "recorder": Access(subscribe=(f"{P}/**",), ask=(f"{P}/world/obstacle_set", f"{P}/leader/reference")),
        "tool": tool,
        "operator": Access(publish=(*tool.publish, f"{P}/leader/goal"), subscribe=tool.subscribe, ask=tool.ask),
        "observer": watch,
        "bridge": Access(publish=(f"{P}/leader/goal",), subscribe=watch.subscribe, ask=watch.ask),
    }
    for k in range(1, max_followers + 1):
        out[f"follower-{k}"] = Access(
            publish=(f"{P}/agent/{k}/cmd",), subscribe=follower_sub, ask=(f"{P}/world/obstacle_set", f"{P}/leader/reference")
        )
    return out


def _role_of(subject: str) -> str:
    return "follower" if subject.startswith("follower-") else subject


def access_control(max_followers: int = 32, fleets: tuple[str, ...] = (DEFAULT_FLEET,)) -> dict[str, Any]:
    """The `access_control` block of the router's config: the rules of every role of every fleet."""
    if not fleets or len(set(fleets)) != len(fleets):
        raise ValueError(f"give one or more distinct fleet names, got {list(fleets)}")
    rules: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []

    def rule(rid: str, messages: list[str], flow: str, keys: tuple[str, ...]) -> str:
        rules.append({"id": rid, "permission": "allow", "flows": [flow], "messages": messages, "key_exprs": list(keys)})
        return rid

    for fleet in fleets:
        a = f"@formation/v1/{fleet}"
        for name, acc in role_access(max_followers, fleet).items():
            role, cn = _role_of(name), subject(name, fleet)
            ids = []
            if acc.publish:
                ids.append(rule(f"{cn}/publish", ["put", "delete"], "ingress", acc.publish))
            if acc.subscribe:
                ids.append(rule(f"{cn}/subscribe", ["declare_subscriber"], "ingress", acc.subscribe))
                ids.append(rule(f"{cn}/receive", ["put", "delete"], "egress", acc.subscribe))
            if acc.serve:
                ids.append(rule(f"{cn}/serve", ["declare_queryable", "reply"], "ingress", acc.serve))
                ids.append(rule(f"{cn}/queried", ["query"], "egress", acc.serve))
            if acc.ask:
                ids.append(rule(f"{cn}/ask", ["query"], "ingress", acc.ask))
                ids.append(rule(f"{cn}/answered", ["reply"], "egress", acc.ask))
            if role in ("world", "planner", "leader", "follower", "recorder"):
                # its own liveliness token and health queryable
                ident = name.split("-", 1)[1] if role == "follower" else "*"
                ids.append(rule(f"{cn}/alive", ["liveliness_token"], "ingress", (f"{a}/alive/{role}/{ident}",)))
                ids.append(rule(f"{cn}/health", ["declare_queryable", "reply"], "ingress", (f"{a}/health/{role}/{ident}",)))
                # asked by a query on health/** (`formation health`): the query's key must fall within the rule's
                ids.append(rule(f"{cn}/health-asked", ["query"], "egress", (f"{a}/health/**",)))
            # everyone watches its fleet's liveliness
            ids.append(rule(f"{cn}/watch", ["declare_liveliness_subscriber", "liveliness_query"], "ingress", (f"{a}/alive/**",)))
            ids.append(rule(f"{cn}/watched", ["liveliness_token", "reply"], "egress", (f"{a}/alive/**",)))
            subjects.append({"id": cn, "cert_common_names": [cn]})
            policies.append({"id": cn, "rules": ids, "subjects": [cn]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


def tls_block(ca: str, cert: str, key: str, router: bool) -> dict[str, Any]:
    """`transport/link/tls`: mutual TLS, both sides present a certificate signed by the CA."""
    which = "listen" if router else "connect"
    return {"root_ca_certificate": ca, f"{which}_certificate": cert, f"{which}_private_key": key, "enable_mtls": True}


def router_config(
    listen: list[str], ca: str, cert: str, key: str, max_followers: int = 32, fleets: tuple[str, ...] = (DEFAULT_FLEET,)
) -> dict[str, Any]:
    """A complete router config: TLS listeners with client certificates required, multicast
    scouting off, every key's byte limit, and the access control of `access_control` for these fleets."""
    bad = [e for e in listen if not e.startswith("tls/")]
    if bad:
        raise ValueError(f"a secure router listens on tls/ endpoints only, got {bad}")
    if not 1 <= max_followers <= 999:
        raise ValueError(f"max_followers must be in 1..999, got {max_followers}")
    return {
        "mode": "router",
        "listen": {"endpoints": list(listen)},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {"link": {"tx": router_link_tx(), "rx": router_link_rx(), "tls": tls_block(ca, cert, key, router=True)}},
        "low_pass_filter": router_filters(),
        "access_control": access_control(max_followers, fleets),
    }
