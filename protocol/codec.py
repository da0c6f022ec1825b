"""MessagePack codec for protocol v1: encode typed messages, decode and validate untrusted bytes.

Decoding is bounded before it builds anything: a payload longer than its key's limit
(protocol.limits) is refused unread; the head (`v`, `type`, a request's id) is read first by a parse
that skips everything else; then msgspec parses the payload against its type's schema
(protocol.schema), refusing a wrong type where it stands and skipping unknown fields without building
them; `from_wire` checks the values. One parse of the body, no second decode to name a refused request
(`DecodeError.request_id`).
"""

from __future__ import annotations

import re
from typing import Any, TypeVar

import msgpack
import msgspec

from protocol import schema
from protocol.limits import LARGEST, max_bytes
from protocol.messages import TYPES, VERSION, DecodeError, Message

MAX_PAYLOAD = LARGEST  # bytes: no key takes more (a Reference for 50 robots fits about 4 000 waypoints with predicted followers)
M = TypeVar("M", bound=Message)

_REFUSED = msgspec.msgpack.Decoder(schema.Refused)
_BODY: dict[str, msgspec.msgpack.Decoder[Any]] = {name: msgspec.msgpack.Decoder(t) for name, t in schema.SCHEMAS.items()}
_WORDS = {"int": "an integer", "float": "a number", "str": "a string", "bool": "true or false", "array": "a list", "object": "a map"}
_GOT = {"object": "a map", "array": "a list", "null": "nil", "None": "nil"}
_EXPECTED = re.compile(r"Expected `([^`]+)`(?: of length <= (\d+))?(?:, got `([^`]+)`)? - at `(.+)`$")
_WHERE = re.compile(r"^\$\.?")


def encode(msg: Message) -> bytes:
    return msgpack.packb(msg.to_wire(), use_bin_type=True)


def check_size(n: int, message_type: str) -> None:
    """Refuse a payload of n bytes for this message type's key before anything reads it."""
    limit = max_bytes(message_type)
    if n > limit:
        raise DecodeError(f"payload of {n:,} bytes is larger than the limit {limit:,} of a {message_type}'s key")
    if n == 0:
        raise DecodeError("empty payload")


def _words(e: Exception) -> str:
    """msgspec's reason in the words `from_wire` uses: `<field>: expected <what>, got <what>`."""
    text = str(e)
    if "`key` in" in text:  # valid MessagePack, but v1's maps have string keys only
        return f"a map key is not a string ({text}); protocol v1's maps have string keys"
    m = _EXPECTED.match(text)
    if m is None:
        top = re.fullmatch(r"Expected `object`, got `(\w+)`", text)
        return f"expected a map at the top level, got {_GOT.get(top.group(1), top.group(1))}" if top else text
    want, at_most, got, where = m.groups()
    where = _WHERE.sub("", where) or "the message"
    if at_most is not None:
        return f"{where}: more than {at_most} entries"
    what = " or ".join(_WORDS.get(w, w) for w in want.split(" | ") if w != "null")
    return f"{where}: expected {what}, got {_GOT.get(got or '', got or 'something else')}"


def _parse(decoder: msgspec.msgpack.Decoder, data: bytes | bytearray | memoryview) -> Any:
    try:
        return decoder.decode(data)
    except msgspec.ValidationError as e:
        raise DecodeError(_words(e)) from None
    except (msgspec.DecodeError, RecursionError, OverflowError, ValueError) as e:
        raise DecodeError(f"not a MessagePack message ({type(e).__name__}: {e})") from None


def _rid(v: Any) -> str:
    return v if isinstance(v, str) and len(v) <= 128 else ""


def _head(data: bytes | bytearray | memoryview) -> tuple[Any, Any, str]:
    """(v, type, request id) of a payload, by a parse that skips everything else."""
    try:
        head = _parse(_REFUSED, data)
    except DecodeError as e:
        if str(e).startswith("v: "):  # a version that is not even a scalar
            why = f"unsupported protocol version ({e}; this build speaks v{VERSION}, the integer)"
            raise DecodeError(why, "unsupported_version") from None
        raise
    return head.get("v"), head.get("type"), _rid(head.get("request_id"))


def _check_head(v: Any, t: Any, rid: str, message_type: str | None) -> None:
    """Refuse a head that is not v1's (of message_type, when given)."""
    if type(v) is not int or v != VERSION:  # the integer 1 only: 1.0 and true are not version 1
        raise DecodeError(f"unsupported protocol version {v!r} (this build speaks v{VERSION}, the integer)", "unsupported_version", rid)
    if not isinstance(t, str) or t not in TYPES:
        raise DecodeError(f"unknown message type {t!r}", request_id=rid)
    if message_type is not None and t != message_type:
        raise DecodeError(f"expected a {message_type}, got type {t!r}", request_id=rid)


def _decode(data: bytes | bytearray | memoryview, message_type: str | None) -> Message:
    """One parse of a payload of a known type. The head alone is skimmed first when the type is
    not known, and after a refused parse, to tell a wrong version or type as such and to name the
    request."""
    check_size(len(data), message_type or "")
    if message_type is None:
        v, t, rid = _head(data)
        _check_head(v, t, rid, None)
        message_type = str(t)
        check_size(len(data), message_type)
    try:
        body = _parse(_BODY[message_type], data)
    except DecodeError as e:
        v, t, rid = _head(data)
        _check_head(v, t, rid, message_type)
        e.request_id = rid
        raise
    rid = _rid(body.get("request_id"))
    _check_head(body.get("v"), body.get("type"), rid, message_type)
    try:
        return TYPES[message_type].from_wire(body)
    except DecodeError as e:
        e.request_id = rid
        raise


def decode(data: bytes | bytearray | memoryview) -> Message:
    """Any v1 message; DecodeError with the reason when the bytes are not one."""
    return _decode(data, None)


def decode_as(data: bytes | bytearray | memoryview, cls: type[M]) -> M:
    """A message of the given class; DecodeError for anything else."""
    msg = _decode(data, cls.TYPE)
    assert isinstance(msg, cls)
    return msg
