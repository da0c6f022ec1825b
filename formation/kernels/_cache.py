"""Where numba keeps the compiled kernels: one folder per package version and kernel source.

numba's own cache notices a change of a kernel's source file but not of a kernel it calls in another
module, which it would go on using compiled from the old source. So the folder is keyed by the
package version and a digest of every kernel module's source: an edit of any kernel starts a fresh
folder. It lies under $NUMBA_CACHE_DIR when that is set (a container warms it at build time), else
under the user's cache folder ($XDG_CACHE_HOME or ~/.cache, formation-nav/numba), else (neither
writable) under the system's temporary folder. Folders of other keys untouched for PRUNE_DAYS are
removed."""

from __future__ import annotations

import hashlib
import os
import shutil
import tempfile
from importlib import metadata
from pathlib import Path

import numba

PRUNE_DAYS = 14
_HERE = Path(__file__).resolve().parent


def version() -> str:
    try:
        return metadata.version("formation-nav")
    except metadata.PackageNotFoundError:  # run from a source tree without installing
        return "source"


def key() -> str:
    """The package version and a digest of the kernel modules' sources."""
    h = hashlib.sha256()
    for p in sorted(_HERE.glob("*.py")):
        h.update(p.name.encode())
        h.update(p.read_bytes())
    return f"{version()}-{h.hexdigest()[:12]}"


def _writable(folder: Path) -> bool:
    try:
        folder.mkdir(parents=True, exist_ok=True)
        probe = folder / f".probe-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
        return True
    except OSError:
        return False


def bases() -> list[Path]:
    """The candidate parent folders, in order of preference."""
    out = []
    if os.environ.get("NUMBA_CACHE_DIR"):
        out.append(Path(os.environ["NUMBA_CACHE_DIR"]))
    xdg = os.environ.get("XDG_CACHE_HOME")
    out.append((Path(xdg) if xdg else Path.home() / ".cache") / "formation-nav" / "numba")
    out.append(Path(tempfile.gettempdir()) / f"formation-nav-numba-{os.getuid() if hasattr(os, 'getuid') else 'user'}")
    return out


def folder() -> Path | None:
    """The cache folder for this source (created), or None when no candidate is writable."""
    k = key()
    for base in bases():
        if _writable(base / k):
            return base / k
    return None


def prune(current: Path, days: float = PRUNE_DAYS) -> None:
    """Remove the sibling folders of `current` (other keys) untouched for `days` before it was (its
    own time stamp, just touched, is the clock: the core reads none)."""
    try:
        limit = current.stat().st_mtime - days * 86400
    except OSError:
        return
    try:
        siblings = [p for p in current.parent.iterdir() if p.is_dir() and p != current]
    except OSError:
        return
    for p in siblings:
        try:
            if p.stat().st_mtime < limit and "-" in p.name:
                shutil.rmtree(p, ignore_errors=True)
        except OSError:
            pass


def configure() -> Path | None:
    """Point numba's cache at `folder()` (before any kernel is defined); returns it."""
    f = folder()
    if f is not None:
        numba.config.CACHE_DIR = str(f)  # type: ignore[attr-defined]
        os.utime(f)  # in use: not pruned by another checkout
        prune(f)
    return f
