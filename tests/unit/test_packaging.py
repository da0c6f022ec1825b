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


def test_only_the_bus_declares_zenoh_subscribers_so_every_handler_runs_on_its_dispatcher():
    # a handler in Zenoh's callback thread that falls 256 samples behind makes the router cut the
    # link and lose must-arrive messages (protocol.bus.Bus.subscribe; docs/runtime.md)
    for pkg in ("agents", "launcher", "planner_service", "world_sim", "protocol"):
        for path in (ROOT / pkg).rglob("*.py"):
            if path.name == "bus.py" and pkg == "protocol":
                continue
            text = path.read_text()
            assert ".declare_subscriber(" not in text and ".declare_queryable(" not in text, f"{pkg}/{path.name}"
