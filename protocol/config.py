"""The one helper that builds every Zenoh config, and the command-line/env options that feed it.

Endpoints are explicit, multicast scouting is off (its default target is not loopback), the lease
is short so a frozen process is noticed within seconds, and clients wait for their router for a
bounded time instead of failing at once.
"""

from __future__ import annotations

import argparse
import json
import os
import re
from dataclasses import dataclass, field
from typing import Any

from protocol.keys import DEFAULT_FLEET, check_chunk
from protocol.limits import RX_MAX_MESSAGE, router_filters

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
ENV = {
    "connect": "FORMATION_CONNECT",
    "listen": "FORMATION_LISTEN",
    "mode": "FORMATION_MODE",
    "config": "FORMATION_ZENOH_CONFIG",
    "fleet": "FORMATION_FLEET",
    "connect_timeout": "FORMATION_CONNECT_TIMEOUT",
    "tls_ca": "FORMATION_TLS_CA",
    "tls_cert": "FORMATION_TLS_CERT",
    "tls_key": "FORMATION_TLS_KEY",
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
    extra: dict[str, Any] = field(default_factory=dict)  # further json5 inserts
    tls: tuple[str, str, str] | None = None  # (CA, certificate, key) files: mutual TLS on tls/ endpoints


def zenoh_message(e: BaseException) -> str:
    """Zenoh's error text without the Rust source locations it carries (" at /root/.cargo/...rs:388")."""
    return re.sub(r"\s+at\s+\S+\.rs:\d+(:\d+)?", "", str(e)).strip() or type(e).__name__


_IP_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws")
_OTHER_PROTOCOLS = ("unixsock-stream", "unixpipe", "serial", "vsock")


def check_endpoint(ep: str) -> str:
    """A Zenoh endpoint reads <protocol>/<address> (tcp/127.0.0.1:7447, tls/[::1]:7447,
    unixsock-stream//tmp/sock); the address of an IP protocol ends in a port. Raises ValueError
    saying which part is wrong."""
    example = "e.g. tcp/127.0.0.1:7447"
    proto, sep, rest = ep.partition("/")
    if not sep or not rest:
        raise ValueError(f"endpoint {ep!r} is not of the form <protocol>/<address> ({example})")
    if proto not in _IP_PROTOCOLS + _OTHER_PROTOCOLS:
        raise ValueError(f"endpoint {ep!r}: unknown protocol {proto!r} (one of {', '.join(_IP_PROTOCOLS + _OTHER_PROTOCOLS)})")
    if proto in _IP_PROTOCOLS:
        addr = re.split(r"[#?]", rest, maxsplit=1)[0]
        host, colon, port = addr.rpartition(":")
        if not colon or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
            raise ValueError(f"endpoint {ep!r}: the address must be host:port with a port in 0..65535 ({example})")
    return ep


def ip_address(ep: str) -> tuple[str, str, int] | None:
    """(protocol, host, port) of an IP endpoint that `check_endpoint` accepts (the host without
    IPv6 brackets, the port without #/? options); None for the other protocols."""
    proto, _, rest = check_endpoint(ep).partition("/")
    if proto not in _IP_PROTOCOLS:
        return None
    host, _, port = re.split(r"[#?]", rest, maxsplit=1)[0].rpartition(":")
    return proto, host.strip("[]"), int(port)


KEEP_ALIVE = 4  # keep-alive messages per lease
BLOCK_WAIT_KEY = "transport/link/tx/queue/congestion_control/block/wait_before_close"


def block_wait_us(lease_ms: int) -> int:
    """How long (µs) a router or peer waits for room in a link's queue before it closes that link:
    half the lease, so the sessions whose messages wait behind a dead link outlive the stall (a
    keep-alive comes every quarter lease)."""
    return int(lease_ms) * 500


def router_link_tx(lease_ms: int = BusOptions.lease_ms) -> dict[str, Any]:
    """The `transport/link/tx` block of a router's config file (deploy/*.json5, `router_config`):
    the same lease, keep-alive and block wait as `zenoh_config` sets."""
    block = {"wait_before_close": block_wait_us(lease_ms)}
    return {"lease": int(lease_ms), "keep_alive": KEEP_ALIVE, "queue": {"congestion_control": {"block": block}}}


def router_link_rx() -> dict[str, Any]:
    """The `transport/link/rx` block of a router's config file: Zenoh reassembles no message larger
    than the largest key's limit (protocol.limits), as `zenoh_config` sets for every process."""
    return {"max_message_size": RX_MAX_MESSAGE}


def _split(v: str | None) -> tuple[str, ...]:
    return tuple(e.strip() for e in (v or "").split(",") if e.strip())


def add_bus_arguments(p: argparse.ArgumentParser, default_timeout_s: float = 30.0) -> None:
    """The flags every role takes (PROTOCOL.md), each readable from an environment variable;
    default_timeout_s: what `bus_options` is given for --connect-timeout (shown in the help)."""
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
    g.add_argument("--tls-ca", metavar="PEM", help=f"CA certificate for tls/ endpoints [{ENV['tls_ca']}]")
    g.add_argument("--tls-cert", metavar="PEM", help=f"this process's certificate (common name <role>.<fleet>) [{ENV['tls_cert']}]")
    g.add_argument("--tls-key", metavar="PEM", help=f"the certificate's private key [{ENV['tls_key']}]")
    g.add_argument(
        "--connect-timeout",
        type=float,
        metavar="S",
        help=f"give up reaching the router after S seconds (default {default_timeout_s:g}) [{ENV['connect_timeout']}]",
    )


def bus_options(
    args: argparse.Namespace, env: dict[str, str] | None = None, default_mode: str = "client", default_timeout_s: float = 30.0
) -> BusOptions:
    """Flags win over environment variables; with neither, a client of the loopback default router.
    A router (args.mode == "router") takes its endpoints from flags and FORMATION_LISTEN only: an
    env file shared with the agents must not make it connect to itself. Raises ValueError for an
    unusable value (an endpoint, the fleet name, the timeout, TLS files), naming it."""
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
        raw = env.get(ENV["connect_timeout"]) or str(default_timeout_s)
        try:
            timeout = float(raw)
        except ValueError:
            raise ValueError(f"{ENV['connect_timeout']}={raw!r} is not a number of seconds") from None
    if not timeout > 0:
        raise ValueError(f"connect timeout must be > 0 seconds, got {timeout}")
    tls_files = [getattr(args, f"tls_{k}", None) or env.get(ENV[f"tls_{k}"]) or None for k in ("ca", "cert", "key")]
    tls: tuple[str, str, str] | None = None
    if any(tls_files):
        missing = [f"--tls-{k}" for k, v in zip(("ca", "cert", "key"), tls_files, strict=True) if not v]
        if missing:
            raise ValueError(f"TLS needs a CA, a certificate and its key: {', '.join(missing)} missing")
        unreadable = [v for v in tls_files if v and not os.path.isfile(v)]
        if unreadable:
            raise ValueError(f"TLS file(s) not found: {', '.join(str(u) for u in unreadable)}")
        tls = (str(tls_files[0]), str(tls_files[1]), str(tls_files[2]))
    plain = [e for e in (*connect, *listen) if tls and not e.startswith("tls/")]
    if plain:
        raise ValueError(f"with TLS certificates given, use tls/ endpoints (not {', '.join(plain)})")
    for ep in (*connect, *listen):
        check_endpoint(ep)
    fleet = check_chunk(args.fleet or env.get(ENV["fleet"]) or DEFAULT_FLEET, "fleet name")
    return BusOptions(connect, listen, mode, cfg, fleet, connect_timeout_s=timeout, tls=tls)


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
    try:
        return _fill(conf, opts)
    except zenoh.ZError as e:  # e.g. an endpoint it cannot parse
        raise ValueError(f"zenoh refuses the configuration: {zenoh_message(e)}") from None


def _fill(conf: Any, opts: BusOptions) -> Any:
    conf.insert_json5("scouting/multicast/enabled", "false")  # whatever a config file says: its target is not loopback
    conf.insert_json5("mode", json.dumps(opts.mode))
    if opts.connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(opts.connect)))
    if opts.listen:
        conf.insert_json5("listen/endpoints", json.dumps(list(opts.listen)))
    conf.insert_json5("scouting/gossip/enabled", "true" if opts.mode != "client" else "false")
    conf.insert_json5("transport/link/tx/lease", str(int(opts.lease_ms)))
    conf.insert_json5("transport/link/tx/keep_alive", str(KEEP_ALIVE))
    if opts.mode == "client":
        conf.insert_json5("connect/timeout_ms", str(int(opts.connect_timeout_s * 1000)))
    else:
        # A must-arrive (BLOCK) message towards a dead link stalls the routing of everything behind
        # it until the queue frees or this wait ends (then that one transport is closed). Zenoh's 5 s
        # default outlasts the lease, so every other session behind the stall expired too.
        conf.insert_json5(BLOCK_WAIT_KEY, str(block_wait_us(opts.lease_ms)))
    # Zenoh reassembles a message up to this size before anyone sees it (1 GiB by default): no key takes more
    conf.insert_json5("transport/link/rx/max_message_size", str(RX_MAX_MESSAGE))
    if opts.mode == "router":  # an oversize payload dies where it comes in, not copied to every subscriber
        given = json.loads(conf.get_json("low_pass_filter") or "null") or []  # a config file's own (or ours, from one)
        ids = {r.get("id") for r in given}
        conf.insert_json5("low_pass_filter", json.dumps([*given, *(r for r in router_filters() if r["id"] not in ids)]))
    # Shared memory only for puts: queries under load misbehave with it (PITFALLS.md).
    conf.insert_json5("transport/shared_memory/enabled", "false")
    if opts.tls is not None:
        from protocol.security import tls_block

        conf.insert_json5("transport/link/tls", json.dumps(tls_block(*opts.tls, router=opts.mode == "router")))
    for k, v in opts.extra.items():
        conf.insert_json5(k, json.dumps(v))
    return conf
