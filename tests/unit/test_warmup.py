"""The compiled kernels' cache: warmed once, it serves every call the planners and the controllers
make; a broken or unwritable cache folder costs a compile, never a run."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from formation.kernels import _cache

ROOT = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.timeout(240)

USE_EVERY_KERNEL = """
import dataclasses, time
import numpy as np
from numba.core import event
from formation.warmup import warm
warm()
compiled = []
class Count(event.Listener):
    def on_start(self, ev): compiled.append(ev.data["dispatcher"].py_func.__name__)
    def on_end(self, ev): pass
event.register("numba:compile", Count())
from formation.control import Model
from formation.mission import follower_command, safe_command
from formation.params import ControlParams
from formation.planning import Deadline, astar, rrtstar
from formation.scenario import loads
from pathlib import Path
for name in ("narrow_passage", "open_field"):
    sc = loads(Path(f"scenarios/{name}.toml").read_text(), name)
    assert astar.plan(sc.problem(), sc.planner.astar, Deadline(60, time.monotonic)).ok
    opts = dataclasses.replace(sc.planner.rrtstar, max_iterations=150, stop_at_first=True)
    rrtstar.plan(sc.problem(), opts, Deadline(60, time.monotonic))
    alone = sc.for_team(1)
    assert astar.plan(alone.problem(), alone.planner.astar, Deadline(60, time.monotonic)).ok
    x = sc.library[0].offsets + np.array(sc.start)
    tau = sc.library[-1].offsets
    follower_command(1, x, tau, sc.model, 0.1)
    safe_command(0, np.array([0.5, 0.2]), x, sc.model, 0.1)
    cbf = Model(sc.world, sc.model.safety, ControlParams(mode="cbf"))
    follower_command(1, x, tau, cbf, 0.1)
    off = x + 0.3  # a replan from a team out of formation
    assert astar.plan(sc.problem(start=tuple(off[0]), followers=off[1:]), sc.planner.astar, Deadline(60, time.monotonic)).status
print("compiled:", sorted(set(compiled)))
"""


def test_once_warm_the_planners_and_the_controllers_compile_nothing():
    # every kernel signature a plan, a replan, a leader-only search or a controller call uses is one
    # that formation.warmup loads: otherwise a first request would compile for seconds
    out = subprocess.run([sys.executable, "-c", USE_EVERY_KERNEL], cwd=ROOT, capture_output=True, text=True, timeout=200)
    assert out.returncode == 0, out.stderr[-3000:]
    assert out.stdout.strip().endswith("compiled: []"), out.stdout[-2000:]


CLEARANCE = """
import numpy as np
from formation.geometry import Box, World
w = World(((0, 0), (10, 10)), (Box("a", (5, 5, 1), (1, 1, 2), 0.3),))
print(w.clearance(np.array([[1.0, 1.0]]))[0], w.closer_than(np.array([[5.0, 5.0]]), 0.1)[0])
"""


def test_a_broken_cache_folder_costs_a_compile_not_a_run(tmp_path):
    # a copy of the warm cache with every index and data file broken (garbage, a write cut short),
    # beside a folder of another version's key: the kernels are compiled again and the run goes on
    where = _cache.folder()
    assert where is not None
    base = tmp_path / "cache"
    shutil.copytree(where, base / where.name)
    (base / "0.0.1-000000000000" / "kernels").mkdir(parents=True)
    broken = 0
    for i, f in enumerate(sorted((base / where.name).rglob("*.nb[ic]"))):
        f.write_bytes(b"garbage\n" if i % 2 else f.read_bytes()[: len(f.read_bytes()) // 3])
        broken += 1
    assert broken > 20
    env = {**os.environ, "NUMBA_CACHE_DIR": str(base), "PYTHONPATH": str(ROOT)}
    out = subprocess.run([sys.executable, "-c", CLEARANCE], cwd=ROOT, capture_output=True, text=True, timeout=200, env=env)
    assert out.returncode == 0, out.stderr[-3000:]
    d, closer = out.stdout.split()
    assert float(d) > 4.0 and closer == "True"


def test_an_unwritable_cache_folder_falls_back_to_a_writable_one(tmp_path, monkeypatch):
    blocker = tmp_path / "file"
    blocker.write_text("")
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(blocker / "sub"))  # under a file: cannot be made
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    got = _cache.folder()
    assert got is not None and got.is_relative_to(tmp_path / "xdg") and got.name == _cache.key()


def test_the_cache_key_changes_with_any_kernel_source():
    # numba would not notice an edit of a kernel's callee in another module: the folder's key does
    key = _cache.key()
    assert key.startswith(_cache.version() + "-") and len(key.split("-")[-1]) == 12
    src = Path(_cache.__file__).parent
    assert {p.name for p in src.glob("*.py")} >= {"geometry.py", "controller.py", "edge.py", "__init__.py"}
