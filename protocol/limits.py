"""Every key's byte limit, in one table (PROTOCOL.md: "every key has a byte limit; a larger payload
is dropped unread"; docs/runtime.md lists them).

A payload is measured before anything reads it: a subscriber's Zenoh callback compares the sample's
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
    key: str  # the key below P = formation/@v1/<fleet> (`*`: one chunk), or the health key
    message: str  # the message type it carries
    max_bytes: int
    why: str  # what the limit has to hold


LIMITS: tuple[KeyLimit, ...] = (
    KeyLimit("world/obstacles/<id>", "Obstacle", 4 * KIB, "one box: an id of at most 128 characters and seven numbers"),
    KeyLimit("world/obstacle_set", "ObstacleSet", 4 * MIB, "the obstacle limit of boxes of about 150 bytes each, with their ids"),
    KeyLimit("world/state", "WorldState", 256 * KIB, "1000 robots (the agent limit) at about 45 bytes each"),
    KeyLimit("world/events", "WorldEvent", 64 * KIB, "a detail of 4096 characters and 1000 agent ids"),
    KeyLimit("agent/<id>/cmd", "VelocityCommand", 1 * KIB, "a velocity, a tick and a plan id of at most 128 characters"),
    KeyLimit("leader/reference", "Reference", 16 * MIB, "about 8000 waypoints of 50 robots with their predicted followers"),
    KeyLimit("leader/status", "LeaderStatus", 64 * KIB, "a detail of 4096 characters"),
    KeyLimit("planner/plan (query)", "PlanRequest", 8 * MIB, "the obstacle limit's boxes and 64 formations of 1000 robots"),
    KeyLimit("planner/plan (reply)", "PlanReply", 16 * MIB, "as a Reference"),
    KeyLimit("planner/plan (error)", "PlanError", 64 * KIB, "a message of 4096 characters"),
    KeyLimit("@formation/v1/<fleet>/health/**", "Health", 1 * MIB, "the drop counters of every key a process has seen"),
)

BY_TYPE: dict[str, int] = {lim.message: lim.max_bytes for lim in LIMITS}
LARGEST = max(BY_TYPE.values())
# Zenoh's transport/link/rx/max_message_size: the largest key's limit and room for Zenoh's own framing
RX_MAX_MESSAGE = LARGEST + 64 * KIB


def max_bytes(message_type: str) -> int:
    """The byte limit of the key that carries this message type (the largest limit for an unknown type)."""
    return BY_TYPE.get(message_type, LARGEST)
