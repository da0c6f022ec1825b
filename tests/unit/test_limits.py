"""The decoder cannot be amplified: a payload is refused unread above its key's byte limit, and
below it msgspec builds only what the schema allows (unknown fields skipped, lists of maps bounded,
nesting bounded), so a hostile payload costs a bounded amount of memory and time."""

from __future__ import annotations

import re
import time
import tracemalloc
from pathlib import Path

import msgpack
import pytest

from protocol.codec import check_size, decode, decode_as
from protocol.limits import LARGEST, LIMITS, MIB, RX_MAX_MESSAGE, max_bytes
from protocol.messages import TYPES, DecodeError, PlanRequest, VelocityCommand, WorldState

ROOT = Path(__file__).resolve().parents[2]
HOSTILE = 16 * MIB  # the payload of the report: 16 MiB of small nested maps expand to about 1 GB of Python objects


def _head(t: str, n_fields: int) -> bytes:
    """A map header of n_fields entries and the v1 head (v, type) as its first two."""
    assert n_fields < 16
    return bytes([0x80 | n_fields]) + msgpack.packb("v") + msgpack.packb(1) + msgpack.packb("type") + msgpack.packb(t)


def _maps(field: str, size: int, t: str) -> bytes:
    """A payload of `size` bytes: the head of type t, then `field` holding an array of empty maps."""
    head = _head(t, 3) + msgpack.packb(field)
    n = size - len(head) - 5
    return head + b"\xdd" + n.to_bytes(4, "big") + b"\x80" * n


def _peak(fn: object) -> tuple[float, float, BaseException | None]:
    """(peak of Python allocations in MB, seconds, the exception raised) of fn()."""
    tracemalloc.start()
    t = time.perf_counter()
    err: BaseException | None = None
    try:
        fn()  # type: ignore[operator]
    except Exception as e:
        err = e
    dt = time.perf_counter() - t
    peak = tracemalloc.get_traced_memory()[1] / 1e6
    tracemalloc.stop()
    return peak, dt, err


@pytest.mark.parametrize("message_type", sorted(TYPES))
def test_16_mib_of_small_maps_is_refused_unread_or_skipped_whatever_the_type(message_type: str) -> None:
    cls = TYPES[message_type]
    for field in ("junk", "agents", "waypoints", "obstacles", "formations"):  # an unknown field, and the lists of maps
        size = min(HOSTILE, max_bytes(message_type))
        data = _maps(field, size, message_type)
        peak, _, err = _peak(lambda data=data: decode_as(data, cls))
        assert isinstance(err, DecodeError), f"{message_type}.{field}: {err!r}"
        assert peak < 8.0, f"{message_type}.{field}: {peak:.1f} MB of Python objects built for a {size:,}-byte payload ({err})"
    over = _maps("junk", HOSTILE, message_type)
    if len(over) > max_bytes(message_type):
        with pytest.raises(DecodeError, match="larger than the limit"):
            decode_as(over, cls)


def test_a_list_longer_than_the_schema_allows_is_refused_at_its_header() -> None:
    # a header that claims 2^31 waypoints in a tiny payload, and a real list of 1001 agents
    data = _head("Reference", 3) + msgpack.packb("waypoints") + b"\xdd" + (2**31).to_bytes(4, "big") + b"\x80" * 64
    peak, _, err = _peak(lambda: decode(data))
    assert isinstance(err, DecodeError) and peak < 1.0, (err, peak)
    agent = {"id": 0, "p": [0.0, 0.0], "vel": [0.0, 0.0]}
    many = msgpack.packb({"v": 1, "type": "WorldState", "t": 0.0, "tick": 1, "agents": [agent] * 1001})
    with pytest.raises(DecodeError, match="agents: more than 1000 entries"):
        decode_as(many, WorldState)


def test_deep_nesting_and_numbers_in_long_vectors_are_refused() -> None:
    deep = _head("WorldState", 3) + msgpack.packb("junk") + b"\x91" * 200_000 + b"\xc0"
    with pytest.raises(DecodeError, match="not a MessagePack message"):
        decode(deep)
    long_p = msgpack.packb({"v": 1, "type": "VelocityCommand", "id": 1, "tick": 1, "u": [0] * 200})
    with pytest.raises(DecodeError, match=re.escape("u: more than 3 entries")):
        decode_as(long_p, VelocityCommand)


def test_only_the_integer_1_is_version_1() -> None:
    for v in (1.0, True, "1", None, [1]):
        data = msgpack.packb({"v": v, "type": "VelocityCommand", "id": 1, "tick": 1, "u": [0.0, 0.0]})
        with pytest.raises(DecodeError, match="unsupported protocol version") as e:
            decode(data)
        assert e.value.code == "unsupported_version"
    assert decode(msgpack.packb({"v": 1, "type": "VelocityCommand", "id": 1, "tick": 1, "u": [0.0, 0.0]})).TYPE == "VelocityCommand"


def test_a_refused_request_names_its_id_from_the_one_parse_or_its_head() -> None:
    for wire, says in (
        ({"v": 1, "type": "PlanRequest", "request_id": "r-1", "n_agents": "six"}, "n_agents: expected an integer"),
        ({"v": 2, "type": "PlanRequest", "request_id": "r-1"}, "unsupported protocol version 2"),
        ({"v": 1, "type": "PlanRequest", "request_id": "r-1"}, "n_agents: missing"),
    ):
        with pytest.raises(DecodeError, match=says) as e:
            decode_as(msgpack.packb(wire), PlanRequest)
        assert e.value.request_id == "r-1"


def test_the_limits_are_one_table_that_the_codec_and_zenoh_use_and_the_docs_list() -> None:
    assert {lim.message for lim in LIMITS} == set(TYPES), "every message type has its key's limit"
    assert max(lim.max_bytes for lim in LIMITS) == LARGEST and RX_MAX_MESSAGE > LARGEST
    for lim in LIMITS:
        check_size(lim.max_bytes, lim.message)
        with pytest.raises(DecodeError, match=f"limit {lim.max_bytes:,}"):
            check_size(lim.max_bytes + 1, lim.message)
    doc = (ROOT / "docs" / "runtime.md").read_text(encoding="utf-8")
    for lim in LIMITS:
        row = f"| `{lim.key}` | {lim.message} | {lim.max_bytes:,} |"
        assert row in doc, f"docs/runtime.md lacks the row {row!r}"
