"""Bad payloads for a message type: garbage, truncated MessagePack and schema-shaped lies, each
with a name. Built from a valid message, so every lie differs from a message the receiver takes
in exactly one way."""

from __future__ import annotations

import math
from typing import Any

import msgpack

from protocol.codec import MAX_PAYLOAD, encode
from protocol.messages import MAX_AGENTS, MAX_OBSTACLES, MAX_STR, Message

HEAD = {"v", "type"}


def _pack(obj: Any) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def _first(obj: Any, want: Any, path: tuple[Any, ...] = ()) -> tuple[Any, ...] | None:
    """Path to the first leaf/list in obj (depth first) for which want(value) holds."""
    if want(obj) and path:
        return path
    items = obj.items() if isinstance(obj, dict) else enumerate(obj) if isinstance(obj, list) else ()
    for k, v in items:
        if k in HEAD:  # nested messages carry their own head, which receivers ignore
            continue
        got = _first(v, want, (*path, k))
        if got is not None:
            return got
    return None


def _set(obj: Any, path: tuple[Any, ...], value: Any) -> Any:
    if not path:
        return value
    out = dict(obj) if isinstance(obj, dict) else list(obj)
    out[path[0]] = _set(obj[path[0]], path[1:], value)
    return out


def _get(obj: Any, path: tuple[Any, ...]) -> Any:
    for p in path:
        obj = obj[p]
    return obj


def lies(msg: Message, huge: bool = False) -> list[tuple[str, bytes]]:
    """(name, payload) pairs that a receiver of msg's type must refuse. `huge` adds a payload over
    the largest key limit (protocol.limits: send it on one key only)."""
    wire = msg.to_wire()
    good = encode(msg)
    out: list[tuple[str, bytes]] = [
        ("empty", b""),
        ("garbage", b"\x00\xff\xc1 not msgpack at all"),
        ("truncated", good[: len(good) // 2]),
        ("not a map", _pack([1, 2, 3])),
        ("version 2", _pack({**wire, "v": 2})),
        ("unknown type", _pack({**wire, "type": "Bogus"})),
        (
            "another type",
            _pack({**wire, "type": "Obstacle" if msg.TYPE == "VelocityCommand" else "VelocityCommand"}),
        ),
    ]
    field = next(k for k in wire if k not in HEAD)
    out.append((f"missing {field}", _pack({k: v for k, v in wire.items() if k != field})))
    fp = _first(wire, lambda v: isinstance(v, float))
    if fp is not None:
        out += [
            ("NaN", _pack(_set(wire, fp, math.nan))),
            ("inf", _pack(_set(wire, fp, math.inf))),
            ("a string for a number", _pack(_set(wire, fp, "1.0"))),
            ("true for a number", _pack(_set(wire, fp, True))),
            ("a coordinate beyond 1e6 m", _pack(_set(wire, fp, 1e9))),
        ]
    vp = _first(wire, lambda v: isinstance(v, list) and v and all(isinstance(x, float) for x in v))
    if vp is not None:
        out.append(("wrong length", _pack(_set(wire, vp, [*_get(wire, vp), 0.0]))))
    rp = _first(wire, lambda v: isinstance(v, list) and v and isinstance(v[0], dict))
    if rp is not None and rp[-1] in ("obstacles", "agents"):
        limit = MAX_OBSTACLES if rp[-1] == "obstacles" else MAX_AGENTS
        out.append(("huge array", _pack(_set(wire, rp, [_get(wire, rp)[0]] * (limit + 1)))))
    ip = _first(wire, lambda v: isinstance(v, list) and v and all(type(x) is int for x in v))
    if ip is not None:
        out.append(("huge id list", _pack(_set(wire, ip, list(range(MAX_AGENTS + 1))))))
    sp = _first(wire, lambda v: isinstance(v, str))
    if sp is not None:
        out.append(("huge string", _pack(_set(wire, sp, "x" * (MAX_STR + 1)))))
    if "size" in wire:
        out += [("negative size", _pack({**wire, "size": [-1.0, 1.0, 1.0]})), ("size of 100 km", _pack({**wire, "size": [1e5, 1.0, 1.0]}))]
    if huge:
        out.append(("over the largest key limit", b"\x00" * (MAX_PAYLOAD + 1)))
    return out


HOSTILE_BYTES = 16 * 1024 * 1024


def hostile(message_type: str, size: int = HOSTILE_BYTES) -> bytes:
    """The report's payload: `size` bytes of MessagePack, a v1 head of the given type and then an
    array of empty maps (16 MiB of them built about 1 GB of Python objects before the decoder was
    bounded)."""
    head = b"\x83" + _pack("v") + _pack(1) + _pack("type") + _pack(message_type) + _pack("junk")
    n = size - len(head) - 5
    return head + b"\xdd" + n.to_bytes(4, "big") + b"\x80" * n
