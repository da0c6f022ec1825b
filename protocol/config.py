"""The one helper that builds every Zenoh config, and the command-line/env options that feed it.

Endpoints are explicit, multicast scouting is off (its default target is not loopback), the lease
is short so a frozen process is noticed within seconds, and clients wait for their router for a
bounded time instead of failing at once.
"""

from __future__ import annotations

import argparse
import json
import os
from dataclasses import dataclass, field
from typing import Any

from protocol.keys import DEFAULT_FLEET

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
ENV = {
    "connect": "FORMATION_CONNECT",
    "listen": "FORMATION_LISTEN",
    "mode": "FORMATION_MODE",
    "config": "FORMATION_ZENOH_CONFIG",
    "fleet": "FORMATION_FLEET",
    "connect_timeout": "FORMATION_CONNECT_TIMEOUT",
}


@dataclass(frozen=True)
class BusOptions:
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    mode: str = "client"
    config_file: str | None = None
    fleet: str = DEFAULT_FLEET
    lease_ms: int = 3000
    connect_timeout_s: float = 30.0
    extra: dict[str, Any] = field(default_factory=dict)  # further json5 inserts, e.g. for TLS


def _split(v: str | None) -> tuple[str, ...]:
    return tuple(e.strip() for e in (v or "").split(",") if e.strip())


def add_bus_arguments(p: argparse.ArgumentParser) -> None:
    """The flags every role takes (PROTOCOL.md), each readable from an environment variable."""
    g = p.add_argument_group("bus (each flag also from the environment variable shown)")
    g.add_argument(
        "-e",
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help=f"router/peer to connect to, repeatable [{ENV['connect']}, comma-separated]",
    )
    g.add_argument("-l", "--listen", action="append", metavar="ENDPOINT", help=f"endpoint to listen on, repeatable [{ENV['listen']}]")
    g.add_argument("-m", "--mode", choices=["peer", "client"], help=f"zenoh mode (default client) [{ENV['mode']}]")
    g.add_argument("-c", "--config", metavar="ZENOH_JSON5", help=f"zenoh config file, applied first [{ENV['config']}]")
    g.add_argument("--fleet", metavar="NAME", help=f"fleet name, the key prefix (default {DEFAULT_FLEET}) [{ENV['fleet']}]")
    g.add_argument(
        "--connect-timeout",
        type=float,
        metavar="S",
        help=f"give up reaching the router after S seconds (default 30) [{ENV['connect_timeout']}]",
    )


def bus_options(args: argparse.Namespace, env: dict[str, str] | None = None, default_mode: str = "client") -> BusOptions:
    """Flags win over environment variables; with neither, a client of the loopback default router.
    A router (args.mode == "router") takes its endpoints from flags and FORMATION_LISTEN only: an
    env file shared with the agents must not make it connect to itself."""
    env = dict(os.environ) if env is None else env
    router = args.mode == "router"
    connect = tuple(args.connect or ()) or (() if router else _split(env.get(ENV["connect"])))
    listen = tuple(args.listen or ()) or _split(env.get(ENV["listen"]))
    mode = args.mode or env.get(ENV["mode"]) or default_mode
    if mode not in ("peer", "client") and not router:
        raise ValueError(f"{ENV['mode']}={mode!r}: expected peer or client")
    cfg = args.config or env.get(ENV["config"]) or None
    if mode == "router" and not listen and not cfg:
        listen = (DEFAULT_ENDPOINT,)
    elif mode != "router" and not connect and not listen and not cfg:
        connect = (DEFAULT_ENDPOINT,)
    timeout = args.connect_timeout
    if timeout is None:
        raw = env.get(ENV["connect_timeout"]) or "30"
        try:
            timeout = float(raw)
        except ValueError:
            raise ValueError(f"{ENV['connect_timeout']}={raw!r} is not a number of seconds") from None
    if not timeout > 0:
        raise ValueError(f"connect timeout must be > 0 seconds, got {timeout}")
    return BusOptions(connect, listen, mode, cfg, args.fleet or env.get(ENV["fleet"]) or DEFAULT_FLEET, connect_timeout_s=timeout)


def zenoh_config(opts: BusOptions) -> Any:
    """A zenoh.Config for these options (zenoh is imported here, so the rest of `protocol` has no
    transport dependency)."""
    import zenoh

    if opts.config_file:
        try:
            conf = zenoh.Config.from_file(opts.config_file)
        except Exception as e:  # zenoh raises its own error type with the parser's message
            raise ValueError(f"zenoh config {opts.config_file}: {e}") from None
    else:
        conf = zenoh.Config()
        conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("mode", json.dumps(opts.mode))
    if opts.connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(opts.connect)))
    if opts.listen:
        conf.insert_json5("listen/endpoints", json.dumps(list(opts.listen)))
    conf.insert_json5("scouting/gossip/enabled", "true" if opts.mode != "client" else "false")
    conf.insert_json5("transport/link/tx/lease", str(int(opts.lease_ms)))
    conf.insert_json5("transport/link/tx/keep_alive", "4")
    if opts.mode == "client":
        conf.insert_json5("connect/timeout_ms", str(int(opts.connect_timeout_s * 1000)))
    # Shared memory only for puts: queries under load misbehave with it (PITFALLS.md).
    conf.insert_json5("transport/shared_memory/enabled", "false")
    for k, v in opts.extra.items():
        conf.insert_json5(k, json.dumps(v))
    return conf
