"""MessagePack codec for protocol v1: encode typed messages, decode and validate untrusted bytes."""

from __future__ import annotations

from typing import Any, TypeVar

import msgpack

from protocol.messages import TYPES, VERSION, DecodeError, Message

MAX_PAYLOAD = 16 * 1024 * 1024  # bytes; a Reference for 50 agents fits ~16 000 waypoints (~8 000 with predicted followers)
M = TypeVar("M", bound=Message)


def encode(msg: Message) -> bytes:
    return msgpack.packb(msg.to_wire(), use_bin_type=True)


def _unpack(data: bytes | bytearray | memoryview) -> dict[str, Any]:
    if len(data) > MAX_PAYLOAD:
        raise DecodeError(f"payload of {len(data):,} bytes is larger than the limit {MAX_PAYLOAD:,}")
    if len(data) == 0:
        raise DecodeError("empty payload")
    try:
        obj = msgpack.unpackb(bytes(data), raw=False, strict_map_key=True)
    except Exception as e:  # msgpack raises ValueError, ExtraData, FormatError, StackError and others
        if isinstance(e, ValueError) and "map key" in str(e):  # valid MessagePack, but v1's maps have string keys only
            raise DecodeError(f"a map key is not a string ({e}); protocol v1's maps have string keys") from None
        raise DecodeError(f"not a MessagePack message ({type(e).__name__}: {e})") from None
    if not isinstance(obj, dict):
        raise DecodeError(f"expected a map at the top level, got {type(obj).__name__}")
    v = obj.get("v")
    if v != VERSION:
        raise DecodeError(f"unsupported protocol version {v!r} (this build speaks v{VERSION})", code="unsupported_version")
    return obj


def decode(data: bytes | bytearray | memoryview) -> Message:
    """Any v1 message; DecodeError with the reason when the bytes are not one."""
    obj = _unpack(data)
    t = obj.get("type")
    cls = TYPES.get(t) if isinstance(t, str) else None
    if cls is None:
        raise DecodeError(f"unknown message type {t!r}")
    return cls.from_wire(obj)


def peek_id(data: bytes | bytearray | memoryview, key: str = "request_id") -> str:
    """The string at the top-level `key` of a message that may not decode (for an error reply that
    names the request); "" when there is none. Never raises."""
    try:
        obj = msgpack.unpackb(bytes(data), raw=False) if 0 < len(data) <= MAX_PAYLOAD else None
    except Exception:
        return ""
    v = obj.get(key) if isinstance(obj, dict) else None
    return v if isinstance(v, str) and len(v) <= 128 else ""


def decode_as(data: bytes | bytearray | memoryview, cls: type[M]) -> M:
    """A message of the given class; DecodeError for anything else."""
    obj = _unpack(data)
    if obj.get("type") != cls.TYPE:
        raise DecodeError(f"expected a {cls.TYPE}, got type {obj.get('type')!r}")
    msg = cls.from_wire(obj)
    assert isinstance(msg, cls)
    return msg
