"""Every key's byte limit, in one table (PROTOCOL.md: "every key has a byte limit; a larger payload
is dropped unread"; docs/runtime.md lists them).

A payload is measured before anything reads it: a router drops a larger one where it comes in
(`router_filters`, Zenoh's low-pass filter), a subscriber's Zenoh callback compares the sample's
length with its key's limit and drops a larger one without copying it (protocol.bus), and the codec
refuses it again before parsing (protocol.codec). Zenoh's own receive limit is set to the largest of
them (`RX_MAX_MESSAGE`), so a larger message is not even reassembled.

Each key carries one message type, so the limit is kept per type and per key alike. The sizes are
what the largest message this build accepts needs (its counts: formation.params.MAX_AGENTS, the
obstacle and waypoint limits of protocol.messages) with room to spare, not what a typical run sends.
"""

from __future__ import annotations

from dataclasses import dataclass

KIB = 1024
MIB = 1024 * KIB


@dataclass(frozen=True)
class KeyLimit:
    key: str  # the key below P = formation/@v1/<fleet> as the docs write it (<id>: one chunk)
    message: str  # the message type it carries
    max_bytes: int
    why: str  # what the limit has to hold
    expr: str  # the key expression of every fleet (a router's filter)
    ops: tuple[str, ...] = ("put",)  # the Zenoh messages that carry it


_P = "formation/@v1/*/"
LIMITS: tuple[KeyLimit, ...] = (
    KeyLimit(
        "world/obstacles/<id>",
        "Obstacle",
        4 * KIB,
        "one box: an id of at most 128 characters and seven numbers",
        _P + "world/obstacles/**",
    ),
    KeyLimit(
        "world/obstacle_set",
        "ObstacleSet",
        4 * MIB,
        "the obstacle limit's boxes, about 150 bytes each with their ids",
        _P + "world/obstacle_set",
        (
            "put",
            "reply",
        ),
    ),
    KeyLimit(
        "world/state",
        "WorldState",
        256 * KIB,
        "1000 robots (the agent limit) at about 45 bytes each",
        _P + "world/state",
    ),
    KeyLimit(
        "world/events",
        "WorldEvent",
        64 * KIB,
        "a detail of 4096 characters and 1000 agent ids",
        _P + "world/events",
    ),
    KeyLimit(
        "agent/<id>/cmd",
        "VelocityCommand",
        1 * KIB,
        "a velocity, a tick and a plan id of 128 characters",
        _P + "agent/*/cmd",
    ),
    KeyLimit(
        "leader/reference",
        "Reference",
        8 * MIB,
        "about 4000 waypoints of 50 robots with their predicted followers",
        _P + "leader/reference",
        (
            "put",
            "reply",
        ),
    ),
    KeyLimit(
        "leader/status",
        "LeaderStatus",
        64 * KIB,
        "a detail of 4096 characters",
        _P + "leader/status",
    ),
    KeyLimit(
        "planner/plan (query)",
        "PlanRequest",
        8 * MIB,
        "the obstacle limit's boxes and 64 formations of 1000 robots",
        _P + "planner/plan",
        ("query",),
    ),
    KeyLimit(
        "planner/plan (reply)",
        "PlanReply",
        8 * MIB,
        "as a Reference (a PlanError is smaller)",
        _P + "planner/plan",
        ("reply",),
    ),
    KeyLimit(
        "planner/plan (error)",
        "PlanError",
        64 * KIB,
        "a message of 4096 characters",
        _P + "planner/plan",
        (),
    ),
    KeyLimit(
        "@formation/v1/<fleet>/health/**",
        "Health",
        1 * MIB,
        "the drop counters of every key a process has seen",
        "@formation/v1/*/health/**",
        ("reply",),
    ),
)

BY_TYPE: dict[str, int] = {lim.message: lim.max_bytes for lim in LIMITS}
LARGEST = max(BY_TYPE.values())
# Zenoh's transport/link/rx/max_message_size: the largest key's limit and room for Zenoh's own framing
RX_MAX_MESSAGE = LARGEST + 64 * KIB


def router_filters() -> list[dict[str, object]]:
    """Zenoh's `low_pass_filter` for a router: every key's limit applied where a message enters the
    router, so an oversize payload is dropped there once instead of copied to every subscriber."""
    return [
        {"id": f"limit-{i}", "flows": ["ingress"], "messages": list(lim.ops), "key_exprs": [lim.expr], "size_limit": lim.max_bytes}
        for i, lim in enumerate(LIMITS)
        if lim.ops
    ]


def max_bytes(message_type: str) -> int:
    """The byte limit of the key that carries this message type (the largest limit for an unknown type)."""
    return BY_TYPE.get(message_type, LARGEST)
