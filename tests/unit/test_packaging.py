from pathlib import Path

import agents
import formation
import launcher
import planner_service
import protocol
import world_sim

ROOT = Path(__file__).resolve().parents[2]


def test_every_package_resolves_inside_this_repository():
    # an installed `agents` from another distribution would shadow ours (PITFALLS.md)
    for mod in (agents, formation, launcher, planner_service, protocol, world_sim):
        assert Path(mod.__file__).resolve().is_relative_to(ROOT), mod.__file__


def test_core_imports_no_transport_or_recording_library():
    banned = ("zenoh", "msgpack", "rerun", "matplotlib", "time", "random", "launcher", "agents", "world_sim", "planner_service", "protocol")
    for path in (ROOT / "formation").rglob("*.py"):
        for line in path.read_text().splitlines():
            s = line.strip()
            if s.startswith(("import ", "from ")):
                mod = s.split()[1].split(".")[0]
                assert mod not in banned, f"{path.name}: {s}"
