"""Key expressions of wire protocol v1 — the only place they are spelled (PROTOCOL.md).

`P` = `formation/@v1/<fleet>`; `@v1` is a verbatim chunk, so wildcards of another version never
match it. Liveliness tokens live under `@formation/v1/<fleet>/alive/<role>/<id>`.
"""

from __future__ import annotations

import re

VERSION = 1
DEFAULT_FLEET = "default"
RECORDING_APP = "formation"  # the Rerun application id of a run's recording: every process adding to it uses it
ROLES = ("world", "planner", "leader", "follower", "recorder")
_CHUNK = re.compile(r"^[A-Za-z0-9_.\-]+$")


def check_chunk(value: str, what: str) -> str:
    """A fleet name or obstacle id must be one non-empty key chunk without wildcards or separators."""
    if not isinstance(value, str) or not _CHUNK.match(value):
        raise ValueError(f"{what} {value!r} is not usable in a key: use letters, digits, '_', '-' or '.' only")
    return value


ALIVE_ANY_FLEET = "@formation/v1/*/alive/**"  # every fleet's liveliness tokens (a tool's hint: which fleets run here)


class Keys:
    """Every key of one fleet."""

    def __init__(self, fleet: str = DEFAULT_FLEET) -> None:
        self.fleet = check_chunk(fleet, "fleet name")
        p = f"formation/@v1/{fleet}"
        self.prefix = p
        self.obstacles_all = f"{p}/world/obstacles/*"
        # what the world listens on: a key of more chunks (an id with '/') arrives too, to be refused and counted
        self.obstacles_any = f"{p}/world/obstacles/**"
        self.obstacle_set = f"{p}/world/obstacle_set"
        self.state = f"{p}/world/state"
        self.events = f"{p}/world/events"
        self.cmd_all = f"{p}/agent/*/cmd"
        self.reference = f"{p}/leader/reference"
        self.status = f"{p}/leader/status"
        self.plan = f"{p}/planner/plan"
        self.alive_prefix = f"@formation/v1/{fleet}/alive"
        self.alive_all = f"{self.alive_prefix}/**"
        self.health_prefix = f"@formation/v1/{fleet}/health"  # added: every process's counters, by get
        self.health_all = f"{self.health_prefix}/**"

    def obstacle(self, obstacle_id: str) -> str:
        return f"{self.prefix}/world/obstacles/{check_chunk(obstacle_id, 'obstacle id')}"

    def cmd(self, agent: int) -> str:
        return f"{self.prefix}/agent/{int(agent)}/cmd"

    def alive(self, role: str, ident: str | int) -> str:
        if role not in ROLES:
            raise ValueError(f"unknown role {role!r}, expected one of {ROLES}")
        return f"{self.alive_prefix}/{role}/{check_chunk(str(ident), 'process id')}"

    def health(self, role: str, ident: str | int) -> str:
        return self.alive(role, ident).replace(self.alive_prefix, self.health_prefix, 1)

    def request_id(self, incarnation: str, seq: int) -> str:
        """The id of the leader's plan requests and plans: `<fleet>-<incarnation>-<n>`, so a restarted
        leader never reuses one a follower holds."""
        return f"{self.fleet}-{incarnation}-{seq}"

    def leaders_request(self, request_id: str) -> bool:
        """Whether an id (or a file named after it) is of this fleet's leader (`request_id`)."""
        return request_id.startswith(f"{self.fleet}-")

    def parse_alive(self, key: str) -> tuple[str, str] | None:
        """(role, id) of a liveliness key of this fleet, or None."""
        head = self.alive_prefix + "/"
        if not key.startswith(head):
            return None
        parts = key[len(head) :].split("/")
        return (parts[0], parts[1]) if len(parts) == 2 and parts[0] in ROLES else None

    @staticmethod
    def fleet_of_alive(key: str) -> str | None:
        """The fleet of any fleet's liveliness key (`ALIVE_ANY_FLEET`), or None."""
        m = re.fullmatch(r"@formation/v1/([^/]+)/alive/[^/]+/[^/]+", key)
        return m.group(1) if m else None

    def parse_cmd(self, key: str) -> int | None:
        """Agent id of an `agent/<id>/cmd` key, or None."""
        m = re.fullmatch(re.escape(self.prefix) + r"/agent/(\d{1,6})/cmd", key)
        return int(m.group(1)) if m else None

    def parse_obstacle(self, key: str) -> str | None:
        head = self.prefix + "/world/obstacles/"
        if not key.startswith(head):
            return None
        rest = key[len(head) :]
        return rest if _CHUNK.match(rest) else None
