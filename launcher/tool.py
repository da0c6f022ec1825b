"""What the operator commands (`formation obstacle`, `formation health`) share: a client session
from the bus flags, with the error said the same way."""

from __future__ import annotations

import argparse
import sys

from protocol.bus import Bus, BusError
from protocol.config import BusOptions, bus_options


def options(args: argparse.Namespace, prog: str) -> BusOptions | None:
    """The bus options of the flags, or None after printing why they are unusable (exit 2)."""
    try:
        return bus_options(args)
    except ValueError as e:
        print(f"formation {prog}: error: {e}", file=sys.stderr)
        return None


def connect(opts: BusOptions, prog: str) -> Bus | None:
    """A `tool` session, or None after printing why the bus cannot be joined (exit 1)."""
    try:
        return Bus(opts, "tool")
    except BusError as e:
        print(f"formation {prog}: error: {e}", file=sys.stderr)
        return None
