"""Where numba keeps the compiled kernels: one folder per package version and kernel source.

numba's own cache notices a change of a kernel's source file but not of a kernel it calls in another
module, which it would go on using compiled from the old source. So the folder is keyed by the
package version and a digest of every kernel module's source: an edit of any kernel starts a fresh
folder. It lies under $NUMBA_CACHE_DIR when that is set (a container warms it at build time), else
under the user's cache folder ($XDG_CACHE_HOME or ~/.cache, formation-nav/numba), else (neither
writable) under the system's temporary folder. Folders of other keys untouched for PRUNE_DAYS are
removed. A cache file numba cannot read (a write cut short, a stranger's file) counts as absent:
the kernel is compiled again and the file written anew (`tolerate_broken_files`)."""

from __future__ import annotations

import hashlib
import os
import shutil
import tempfile
from importlib import metadata
from pathlib import Path

import numba
import numba.core.caching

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


def tolerate_broken_files() -> None:
    """numba reads its index and data files with pickle and lets any error but a missing file
    escape from the kernel's first call. Read such a file as missing instead (an index as empty, a
    data file as absent): the kernel is then compiled as if never cached and its files rewritten."""
    cls = getattr(getattr(numba.core, "caching", None), "IndexDataCacheFile", None)
    if cls is None or getattr(cls, "_formation_tolerant", False) or not hasattr(cls, "_load_index") or not hasattr(cls, "_load_data"):
        return
    load_index, load_data = cls._load_index, cls._load_data

    def _load_index(self: object) -> dict[object, object]:
        try:
            out: dict[object, object] = load_index(self)
            return out
        except Exception:  # unreadable: as if there were none
            return {}

    def _load_data(self: object, name: str) -> object:
        try:
            return load_data(self, name)
        except OSError:
            raise
        except Exception as e:  # unreadable: the caller treats an OSError as a file gone
            raise OSError(f"unreadable numba cache file {name}") from e

    cls._load_index, cls._load_data = _load_index, _load_data
    cls._formation_tolerant = True


WARM_FILES = 40  # index files in a folder whose kernels have been compiled (there are about 60)


def is_warm() -> bool:
    """Has this version's cache folder been filled (its kernels compiled once)? A hint for telling a
    user that the first call will compile for a while."""
    f = folder()
    return f is not None and sum(1 for _ in f.rglob("*.nbi")) >= WARM_FILES


def configure() -> Path | None:
    """Point numba's cache at `folder()` (before any kernel is defined) and make it tolerate broken
    files; returns the folder."""
    tolerate_broken_files()
    f = folder()
    if f is not None:
        numba.config.CACHE_DIR = str(f)  # type: ignore[attr-defined]
        os.utime(f)  # in use: not pruned by another checkout
        prune(f)
    return f
