"""What the operator commands (`formation obstacle`, `formation health`) share: a client session
from the bus flags, with the error said the same way."""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
import tempfile
from pathlib import Path

from protocol.bus import Bus, BusError
from protocol.config import BusOptions, bus_options

CONNECT_TIMEOUT_S = 5.0  # operator commands are interactive: the default wait for the router (--connect-timeout)


def options(args: argparse.Namespace, prog: str) -> BusOptions | None:
    """The bus options of the flags, or None after printing why they are unusable (exit 2)."""
    try:
        return bus_options(args, default_timeout_s=CONNECT_TIMEOUT_S)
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


def other_fleets(bus: Bus) -> str:
    """A hint for a command that found nobody on its fleet: the fleets that do run on this router
    (their liveliness tokens), as " (fleets running here: 'a', 'b'; pass --fleet NAME)", or ""."""
    try:
        fleets = sorted(bus.fleets_alive() - {bus.keys.fleet})
    except Exception:  # a hint only (a secure router may not let a tool see other fleets)
        return ""
    return f" (fleets running here: {', '.join(map(repr, fleets))}; pass --fleet NAME)" if fleets else ""


def check_writable(path: str | Path, flag: str, made: list[Path] | None = None) -> Path:
    """A file the command will write at the end of its work, checked before the work starts: not a
    folder; if it exists, it opens for writing (without being changed); else its folder exists
    (made if missing; the folders made are added to `made`, for `unmake` when a later check fails)
    and takes a new file. Raises ValueError naming the flag and the reason."""
    p = Path(path)
    if p.is_dir():
        raise ValueError(f"{flag} {p}: is a folder, not a file")
    if not p.exists():
        _takes_files(p.parent, p, flag, made)
        return p
    try:
        with open(p, "ab"):  # append mode: opened for writing, nothing changed
            pass
    except OSError as e:
        raise ValueError(f"{flag} {p}: cannot write there ({e.strerror or e})") from None
    return p


def check_folder(path: str | Path, flag: str, made: list[Path] | None = None) -> Path:
    """A folder the command will write into: made if missing (added to `made`, as check_writable
    does), and it takes a new file. Raises ValueError naming the flag and the reason."""
    p = Path(path)
    _takes_files(p, p, flag, made)
    return p


def unmake(made: list[Path]) -> None:
    """Remove the folders the checks made (newest first), those still empty: a command refused
    for a later check leaves no trace."""
    for folder in reversed(made):
        with contextlib.suppress(OSError):  # not empty (or gone): kept
            folder.rmdir()
    made.clear()


def _takes_files(folder: Path, named: Path, flag: str, made: list[Path] | None = None) -> None:
    """Make the folder if missing and create (and remove) a file in it; ValueError naming `named`.
    The folders made, outermost first, are added to `made`; on failure they are removed again."""
    whole = Path(os.path.abspath(folder))  # ".." resolved: each level below is a folder of its own
    blocker = next((q for q in (whole, *whole.parents) if q.exists() and not q.is_dir()), None)
    if blocker is not None:
        raise ValueError(f"{flag} {named}: cannot write there ({blocker} is a file, not a folder)")
    mine: list[Path] = []  # the folders this call made, outermost first (none that was there)
    try:
        for q in (*reversed(whole.parents), whole):
            try:
                q.mkdir()
                mine.append(q)
            except FileExistsError:
                pass
        with tempfile.NamedTemporaryFile(dir=whole, prefix=".write-check-"):
            pass
    except OSError as e:
        unmake(mine)
        raise ValueError(f"{flag} {named}: cannot write there ({e.strerror or e})") from None
    if made is not None:
        made.extend(mine)
