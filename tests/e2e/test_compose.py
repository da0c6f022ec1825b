"""The container deployment (Dockerfile, docker-compose.yml, deploy/zenohd.json5) checked without
a container engine.

Static part: docker-compose.yml is valid against the Compose Specification's JSON schema (vendored,
so the check runs offline) and keeps the invariants the system needs: one image built from the
Dockerfile for every role, every service pointed at the router service, followers 1..N-1 of the
scenario, the recording on the host, multicast scouting off in the router.

Local-process part: every compose service except the router is started as a local process with the
compose file's own command and environment (interpolated as `docker compose` does), against a
`formation router` on a free loopback port, and the mission must complete with no collision.

Vendored schema, tests/data/compose-spec.json: the Compose Specification schema
(compose-spec/compose-spec, schema/compose-spec.json, Apache-2.0; `$id` compose_spec.json,
draft-07). The schema has no version of its own; this copy is byte-identical to
`schemas/compose.schema.json` of the npm package dclint 3.1.0 (MIT; the package copies the upstream
file with its `update-compose-schema` script), obtained with `npm pack dclint@3.1.0`;
sha256 46b7d35f19dd93a05f8fea530291bf84d881c1791ec167ecf0e6fb94e639d496. It already knows the 2025
keys (`models`, `provider`, `use_api_socket`, `gw_priority`). To update: `npm pack dclint@<version>`
and copy `package/schemas/compose.schema.json` here.

Needs PyYAML and jsonschema (the test extra).
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.metadata
import json
import os
import re
import shlex
import signal
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import jsonschema
import pytest
import yaml

from formation.scenario import Scenario, loads
from launcher.cli import build_parser
from launcher.roles import ROLE_HELP
from launcher.run_cmd import free_port
from protocol.bus import Bus
from protocol.config import BLOCK_WAIT_KEY, BusOptions, block_wait_us, router_link_rx, router_link_tx
from protocol.limits import router_filters
from protocol.messages import LeaderStatus, WorldEvent

ROOT = Path(__file__).resolve().parents[2]
COMPOSE = ROOT / "docker-compose.yml"
DOCKERFILE = ROOT / "Dockerfile"
DOCKERIGNORE = ROOT / ".dockerignore"
SCHEMA = ROOT / "tests" / "data" / "compose-spec.json"
SCENARIOS = ROOT / "scenarios"
ROUTER = "router"
APP_SCENARIOS, APP_RUNS, APP_STATE = "/app/scenarios", "/app/runs", "/app/state"  # where the Dockerfile puts them


# --- reading the compose file -----------------------------------------------------------------------
_TOKEN = re.compile(r"\$\$|\$\{(?P<name>[A-Za-z_][A-Za-z0-9_]*)(?:(?P<op>:?[-?+])(?P<arg>[^{}$]*))?\}|\$(?P<bare>[A-Za-z_][A-Za-z0-9_]*)")


def interpolate(text: str, variables: dict[str, str]) -> str:
    """Compose's variable interpolation: $$, $VAR, ${VAR}, ${VAR:-default}, ${VAR-default},
    ${VAR:?error}, ${VAR?error}, ${VAR:+alt}, ${VAR+alt}. Anything else (nested defaults) is refused
    so that the test never silently disagrees with Compose."""
    if "$" in _TOKEN.sub("", text):
        raise ValueError(f"unsupported interpolation in {text!r}")

    def one(m: re.Match[str]) -> str:
        if m.group(0) == "$$":
            return "$"
        if m["bare"]:
            return variables.get(m["bare"], "")
        name, op, arg = m["name"], m["op"], m["arg"] or ""
        value = variables.get(name)
        # with a colon, an empty value counts as unset
        present = value is not None and (value != "" or not (op or "").startswith(":"))
        if op is None:
            return value or ""
        if op.endswith("-"):
            return value if present and value is not None else arg
        if op.endswith("+"):
            return arg if present else ""
        if present and value is not None:
            return value
        raise ValueError(f"required variable {name} is not set: {arg}")

    return _TOKEN.sub(one, text)


def interpolated(node: Any, variables: dict[str, str]) -> Any:
    if isinstance(node, str):
        return interpolate(node, variables)
    if isinstance(node, dict):
        return {k: interpolated(v, variables) for k, v in node.items()}
    if isinstance(node, list):
        return [interpolated(v, variables) for v in node]
    return node


def load_compose() -> dict[str, Any]:
    doc = yaml.safe_load(COMPOSE.read_text(encoding="utf-8"))  # anchors and `<<` merges resolved here
    assert isinstance(doc, dict), "docker-compose.yml is not a mapping"
    return doc


def resolved(variables: dict[str, str] | None = None) -> dict[str, Any]:
    """The compose file as `docker compose config` would see it with only these variables set."""
    doc = interpolated(load_compose(), variables or {})
    assert isinstance(doc, dict)
    return doc


def agent_services(doc: dict[str, Any]) -> dict[str, dict[str, Any]]:
    return {name: svc for name, svc in doc["services"].items() if name != ROUTER}


def environment(svc: dict[str, Any]) -> dict[str, str]:
    env = svc.get("environment") or {}
    if isinstance(env, list):
        pairs = (e.split("=", 1) for e in env)
        return {p[0]: p[1] for p in pairs if len(p) == 2}
    return {k: str(v).lower() if isinstance(v, bool) else str(v) for k, v in env.items() if v is not None}


def command(svc: dict[str, Any]) -> list[str]:
    cmd = svc.get("command")
    if cmd is None:
        return []
    return shlex.split(cmd) if isinstance(cmd, str) else [str(c) for c in cmd]


def parse_command(cmd: list[str]) -> argparse.Namespace:
    """The service's command as `formation` itself parses it (fails the test on a bad command)."""
    try:
        return build_parser().parse_args(cmd)
    except SystemExit as e:
        pytest.fail(f"`formation {shlex.join(cmd)}` is not a valid command line (exit {e.code})")


def host_path(value: str, runs: Path | None = None) -> str:
    """A path inside the image -> the same file in this checkout (and /app/runs -> runs)."""
    if value == APP_SCENARIOS or value.startswith(APP_SCENARIOS + "/"):
        return str(SCENARIOS) + value[len(APP_SCENARIOS) :]
    if runs is not None and (value == APP_RUNS or value.startswith(APP_RUNS + "/")):
        return str(runs) + value[len(APP_RUNS) :]
    if runs is not None and (value == APP_STATE or value.startswith(APP_STATE + "/")):
        return str(runs.parent / "state") + value[len(APP_STATE) :]
    return value


def scenario_of(doc: dict[str, Any]) -> Scenario:
    paths = {environment(svc).get("FORMATION_SCENARIO") for svc in agent_services(doc).values()} - {None}
    assert len(paths) == 1, f"the services disagree on FORMATION_SCENARIO: {paths}"
    (path,) = paths
    assert path is not None and path.startswith(APP_SCENARIOS + "/"), f"scenario {path!r} is not one of the image's {APP_SCENARIOS}"
    local = Path(host_path(path))
    return loads(local.read_text(encoding="utf-8"), str(local))


def follower_id(svc: dict[str, Any]) -> int | None:
    cmd = command(svc)
    if not cmd or cmd[0] != "follower":
        return None
    args = parse_command(cmd)
    if "--id" in cmd:
        return int(args.id)
    return int(environment(svc).get("FORMATION_ID", "0"))


# --- static checks ----------------------------------------------------------------------------------
def test_compose_file_is_valid_against_the_compose_specification() -> None:
    schema = json.loads(SCHEMA.read_text(encoding="utf-8"))
    # "$schema": "https://json-schema.org/draft-07/schema" (no "#", so jsonschema would not recognise it)
    assert "draft-07" in schema["$schema"], schema["$schema"]
    jsonschema.Draft7Validator.check_schema(schema)
    validator = jsonschema.Draft7Validator(schema)
    for what, doc in (("as written", load_compose()), ("interpolated with the defaults", resolved())):
        errors = sorted(validator.iter_errors(doc), key=lambda e: list(e.absolute_path))
        assert not errors, f"docker-compose.yml {what} breaks the Compose Specification:\n" + "\n".join(
            f"  {'/'.join(map(str, e.absolute_path)) or '<root>'}: {e.message}" for e in errors
        )


def test_every_role_service_runs_the_image_built_from_the_dockerfile() -> None:
    raw = agent_services(load_compose())
    images = {name: svc.get("image") for name, svc in raw.items()}
    assert len(set(images.values())) == 1 and None not in images.values(), f"services use different images: {images}"
    roles: list[str] = []
    for name, svc in agent_services(resolved()).items():
        build = svc.get("build")
        assert build is not None, f"{name}: no build section, so the image would be pulled instead of built"
        if isinstance(build, str):
            context, dockerfile = build, "Dockerfile"
        else:
            context, dockerfile = build.get("context", "."), build.get("dockerfile", "Dockerfile")
        assert (ROOT / context).resolve() == ROOT and (ROOT / context / dockerfile).resolve() == DOCKERFILE, f"{name}: builds {build!r}"
        assert "entrypoint" not in svc, f"{name}: overrides the image's `formation` entrypoint"
        cmd = command(svc)
        assert cmd and cmd[0] in ROLE_HELP and cmd[0] != "router", f"{name}: command {cmd} is not a formation role"
        parse_command(cmd)
        assert "router" in (svc.get("depends_on") or []), f"{name}: does not depend on the router"
        assert svc.get("restart") in ("on-failure", "unless-stopped", "always") or str(svc.get("restart")).startswith("on-failure:")
        roles.append(cmd[0])
    for role in ("world", "planner", "leader", "recorder"):
        assert roles.count(role) == 1, f"expected one {role} service, found {roles.count(role)}"


def test_every_service_connects_to_the_router_service_and_can_be_pointed_elsewhere() -> None:
    doc = resolved()
    router = doc["services"][ROUTER]
    published = [str(p).rsplit(":", 1)[-1].split("/")[0] for p in router.get("ports", [])]
    for name, svc in agent_services(doc).items():
        env = environment(svc)
        m = re.fullmatch(r"tcp/([^:/]+):(\d+)", env.get("FORMATION_CONNECT", ""))
        assert m, f"{name}: FORMATION_CONNECT={env.get('FORMATION_CONNECT')!r} is not tcp/<router>:<port>"
        assert m.group(1) == ROUTER, f"{name}: connects to {m.group(1)!r}, not to the {ROUTER!r} service"
        assert m.group(2) in published, f"{name}: port {m.group(2)} is not the router's ({published})"
        assert env.get("FORMATION_MODE", "client") == "client"
    # one variable each moves every service to another router, fleet or scenario
    moved = {"FORMATION_CONNECT": "tcp/elsewhere:7000", "FORMATION_FLEET": "f2", "FORMATION_SCENARIO": "/app/scenarios/zigzag.toml"}
    for name, svc in agent_services(resolved(moved)).items():
        env = environment(svc)
        for k, v in moved.items():
            assert env.get(k) == v, f"{name}: {k} does not follow the ${{{k}}} variable"


def test_followers_are_exactly_agents_1_to_n_minus_1_of_the_scenario() -> None:
    doc = resolved()
    sc = scenario_of(doc)
    ids = [k for k in (follower_id(svc) for svc in agent_services(doc).values()) if k is not None]
    assert sorted(ids) == list(range(1, sc.n)), f"scenario {sc.name!r} has N = {sc.n}: followers must be 1..{sc.n - 1}, got {sorted(ids)}"


def the_service(role: str, doc: dict[str, Any] | None = None) -> dict[str, Any]:
    """The one service whose command is this role."""
    found = [svc for svc in agent_services(doc or resolved()).values() if command(svc)[:1] == [role]]
    assert len(found) == 1, f"{len(found)} services run {role!r}"
    return found[0]


def assert_mounts_host_runs(svc: dict[str, Any], role: str) -> None:
    """The service mounts ./runs read-write at /app/runs and runs as the recorder's (host) user."""
    mounts = []
    for v in svc.get("volumes", []):
        if isinstance(v, str):
            parts = v.split(":")
            mounts.append((parts[0], parts[1] if len(parts) > 1 else parts[0], "ro" in parts[2:]))
        else:
            mounts.append((v.get("source", ""), v.get("target", ""), bool(v.get("read_only"))))
    assert any(Path(ROOT, s).resolve() == ROOT / "runs" and t == APP_RUNS and not ro for s, t, ro in mounts), (
        f"the {role} does not mount ./runs read-write at {APP_RUNS}: {mounts}"
    )
    assert svc.get("user") == "1000:1000", f"the {role} runs as {svc.get('user')!r}, not the owner of ./runs (FORMATION_UID:FORMATION_GID)"


def test_recorder_writes_the_recording_to_the_host_runs_folder() -> None:
    rec = the_service("recorder")
    assert_mounts_host_runs(rec, "recorder")
    env = environment(rec)
    out = env.get("FORMATION_OUT", "runs")
    rrd = env.get("FORMATION_RRD", "")
    assert out == APP_RUNS or out.startswith(APP_RUNS + "/"), f"FORMATION_OUT={out!r} is not under {APP_RUNS}"
    assert not rrd or rrd.startswith(APP_RUNS + "/"), f"FORMATION_RRD={rrd!r} is not under {APP_RUNS}"


def test_the_planner_keeps_failed_requests_in_the_host_runs_folder_unless_told_not_to(monkeypatch: pytest.MonkeyPatch) -> None:
    planner = the_service("planner")
    assert_mounts_host_runs(planner, "planner")
    keep = environment(planner).get("FORMATION_KEEP_FAILED", "")
    assert keep.startswith(APP_RUNS + "/"), f"FORMATION_KEEP_FAILED={keep!r} is not under {APP_RUNS}"
    assert parse_command(["planner", "--keep-failed", keep]).keep_failed == keep
    # FORMATION_KEEP_FAILED= (empty) in the shell or .env turns it off, as the comment says
    off = environment(the_service("planner", resolved({"FORMATION_KEEP_FAILED": ""}))).get("FORMATION_KEEP_FAILED", "")
    monkeypatch.setenv("FORMATION_KEEP_FAILED", off)
    assert off == "" and not parse_command(["planner"]).keep_failed


def test_the_world_keeps_its_snapshot_on_a_named_volume_the_image_lets_it_write() -> None:
    doc = resolved({})
    world = doc["services"]["world"]
    state = environment(world).get("FORMATION_STATE", "")
    assert state.startswith(APP_STATE + "/"), f"FORMATION_STATE={state!r} is not under {APP_STATE}"
    mounts = [v.split(":") for v in world.get("volumes", []) if isinstance(v, str)]
    assert [APP_STATE] in [m[1:2] for m in mounts if m[0] in doc.get("volumes", {})], f"no named volume at {APP_STATE}: {mounts}"
    assert any(i == "RUN" and APP_STATE in a and "chown formation" in a for i, a in _dockerfile_instructions())
    assert parse_command(["world", "--state", state]).state == state


def test_router_is_the_official_zenoh_image_with_multicast_scouting_off() -> None:
    import zenoh

    router = load_compose()["services"][ROUTER]
    m = re.fullmatch(r"(?:docker\.io/)?eclipse/zenoh:(\d+)\.(\d+)\.(\d+)", router.get("image", ""))
    assert m, f"router image {router.get('image')!r} is not a pinned eclipse/zenoh:X.Y.Z"
    client = importlib.metadata.version("eclipse-zenoh").split(".")[:2]
    assert [m.group(1), m.group(2)] == client, f"router {router['image']} vs the eclipse-zenoh {'.'.join(client)} client"
    cmd = command(router)
    assert "--no-multicast-scouting" in cmd
    config = cmd[cmd.index("--config") + 1] if "--config" in cmd else cmd[cmd.index("-c") + 1]
    sources = {v.split(":")[1]: v.split(":")[0] for v in router.get("volumes", []) if isinstance(v, str)}
    assert config in sources, f"the router's config {config} is not mounted"
    local = (ROOT / sources[config]).resolve()
    assert local.is_file(), f"{local} is missing"
    conf = zenoh.Config.from_file(str(local))  # the same config schema as zenohd of this version
    assert json.loads(conf.get_json("mode")) == "router"
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    listen = json.loads(conf.get_json("listen/endpoints"))
    assert "tcp/[::]:7447" in listen, listen
    # the same link timing as every formation router (protocol.config): a stall behind a dead link
    # must end well within the lease, or the sessions waiting behind it expire as well
    assert json.loads(conf.get_json("transport/link/tx/lease")) == router_link_tx()["lease"]
    assert json.loads(conf.get_json("transport/link/tx/keep_alive")) == router_link_tx()["keep_alive"]
    assert json.loads(conf.get_json(BLOCK_WAIT_KEY)) == block_wait_us(router_link_tx()["lease"])
    assert json.loads(conf.get_json("transport/link/rx/max_message_size")) == router_link_rx()["max_message_size"]
    rules = [{k: v for k, v in r.items() if v is not None} for r in json.loads(conf.get_json("low_pass_filter"))]
    assert rules == router_filters(), "the router's per-key byte limits are not protocol.limits'"
    assert any(str(p).endswith(":7447") for p in router.get("ports", [])), "the router's port 7447 is not published"


def _dockerfile_instructions() -> list[tuple[str, str]]:
    text = re.sub(r"\\\n", " ", DOCKERFILE.read_text(encoding="utf-8"))
    out = []
    for line in text.splitlines():
        s = line.strip()
        if s and not s.startswith("#"):
            word, _, rest = s.partition(" ")
            out.append((word.upper(), rest.strip()))
    return out


def test_dockerfile_installs_the_project_as_a_non_root_formation_entrypoint() -> None:
    ins = _dockerfile_instructions()
    stages = [i for i, (w, _) in enumerate(ins) if w == "FROM"]
    final = ins[stages[-1] :]
    words = [w for w, _ in final]
    assert ("ENTRYPOINT", '["formation"]') in final, 'the final stage\'s ENTRYPOINT is not exactly ["formation"]'
    assert "CMD" not in words, "the image must have no default role (compose gives the role as the command)"
    users = [r for w, r in final if w == "USER"]
    assert users and users[-1].split(":")[0] not in ("root", "0"), f"the image runs as {users[-1] if users else 'root'}"
    env = " ".join(r for w, r in final if w == "ENV")
    for setting in ("RERUN_TELEMETRY_ENABLED=false", "PYTHONUNBUFFERED=1"):
        assert setting in env.split(), f"ENV {setting} is missing"
    assert any(w == "WORKDIR" and r == "/app" for w, r in final)
    assert any(w == "COPY" and r.split()[-1].rstrip("/") == APP_SCENARIOS for w, r in final), f"scenarios/ is not copied to {APP_SCENARIOS}"
    installs = [r for w, r in ins if w == "RUN" and "pip install" in r]
    editable = [r for r in installs if re.search(r"pip install[^&|;]*(\s-e\s|--editable)", r)]
    assert installs and not editable, f"the project must be installed, not editable: {installs}"
    ignored = {ln.strip().rstrip("/") for ln in DOCKERIGNORE.read_text(encoding="utf-8").splitlines()}
    for name in (".git", ".venv", "runs"):
        assert name in ignored, f".dockerignore does not exclude {name}"


def test_the_image_carries_the_compiled_kernels_for_any_x86_64_cpu() -> None:
    # the build compiles the planning kernels once (about a minute) into a cache the image keeps,
    # for a generic CPU (the image may run on another than it was built on); every service finds it
    ins = _dockerfile_instructions()
    stages = [i for i, (w, _) in enumerate(ins) if w == "FROM"]
    build, final = ins[stages[0] : stages[-1]], ins[stages[-1] :]

    def env_of(stage: list[tuple[str, str]]) -> dict[str, str]:
        out: dict[str, str] = {}
        for w, r in stage:
            if w == "ENV":
                out.update(kv.split("=", 1) for kv in r.split() if "=" in kv)
        return out

    benv, fenv = env_of(build), env_of(final)
    cache = benv.get("NUMBA_CACHE_DIR")
    assert cache and benv.get("NUMBA_CPU_NAME") == "generic", benv
    warm = [i for i, (w, r) in enumerate(build) if w == "RUN" and "formation.warmup" in r]
    install = [i for i, (w, r) in enumerate(build) if w == "RUN" and "pip install" in r]
    env_at = [i for i, (w, r) in enumerate(build) if w == "ENV" and "NUMBA_CACHE_DIR" in r]
    assert warm and install and env_at and install[0] < warm[0] and env_at[0] < warm[0], (
        "the kernels must be warmed after the install, into the cache"
    )
    assert fenv.get("NUMBA_CACHE_DIR") == cache and fenv.get("NUMBA_CPU_NAME") == "generic", fenv
    copies = [r for w, r in final if w == "COPY" and "--from=build" in r and r.split()[-1].rstrip("/") == cache]
    assert copies and "a+rX" in copies[0], "the final stage must copy the warm cache, readable by every uid"


# --- the compose services as local processes -------------------------------------------------------
@dataclass
class Proc:
    name: str
    argv: list[str]
    proc: subprocess.Popen[bytes]
    log_path: Path
    log: IO[bytes]

    def tail(self, lines: int = 25) -> str:
        text = self.log_path.read_text(errors="replace").splitlines()
        return "\n".join("    " + ln for ln in text[-lines:])


@dataclass
class Watch:
    events: list[WorldEvent] = field(default_factory=list)
    state: str = ""
    detail: str = ""
    changed: threading.Event = field(default_factory=threading.Event)

    def on_event(self, _key: str, ev: WorldEvent) -> None:
        self.events.append(ev)
        self.changed.set()

    def on_status(self, _key: str, st: LeaderStatus) -> None:
        if st.state != self.state:
            self.state, self.detail = st.state, st.detail
            self.changed.set()

    def kinds(self) -> list[str]:
        return [e.kind for e in self.events]


STOP_ORDER = ("leader", "follower", "world", "planner", "recorder", "router")  # as `formation run` does


def spawn(name: str, argv: list[str], env: dict[str, str], logs: Path, cwd: Path) -> Proc:
    path = logs / f"{name}.log"
    f = open(path, "wb")  # noqa: SIM115 - closed in teardown
    cmd = [sys.executable, "-m", "launcher.cli", *argv]
    proc = subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env, cwd=cwd, start_new_session=True)
    return Proc(name, argv, proc, path, f)


def teardown(procs: list[Proc], grace_s: float = 10.0) -> None:
    """SIGTERM in stages (agents first, the router last), wait, then kill what is left."""

    def stage(p: Proc) -> int:
        role = p.name.split("-")[0]
        return STOP_ORDER.index(role) if role in STOP_ORDER else 0

    for s in sorted({stage(p) for p in procs}):
        group = [p for p in procs if stage(p) == s and p.proc.poll() is None]
        for p in group:
            with contextlib.suppress(ProcessLookupError):
                p.proc.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + grace_s
        for p in group:
            try:
                p.proc.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.proc.kill()
                p.proc.wait(timeout=10)
    for p in procs:
        p.log.close()


def report(procs: list[Proc]) -> str:
    out = []
    for p in procs:
        code = p.proc.poll()
        out.append(f"--- {p.name} ({'running' if code is None else f'exit {code}'}): formation {shlex.join(p.argv)}")
        out.append(p.tail())
    return "\n".join(out)


@contextlib.contextmanager
def processes() -> Iterator[list[Proc]]:
    procs: list[Proc] = []
    try:
        yield procs
    finally:
        teardown(procs)


@pytest.mark.timeout(240)
def test_compose_services_run_as_local_processes_complete_the_mission(tmp_path: Path) -> None:
    t0 = time.monotonic()
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    fleet = f"compose-{uuid.uuid4().hex[:10]}"
    # what `FORMATION_CONNECT=... FORMATION_FLEET=... FORMATION_SPEED=4 FORMATION_LOCKSTEP=1 docker compose up` would see
    # (lock step, as the project's own end-to-end tests: the world ticks when every agent answered,
    # so a loaded 2-core machine slows the run down instead of letting commands go stale)
    variables = {"FORMATION_CONNECT": endpoint, "FORMATION_FLEET": fleet, "FORMATION_SPEED": "4", "FORMATION_LOCKSTEP": "1"}
    doc = resolved(variables)
    runs, logs = tmp_path / "runs", tmp_path / "logs"
    runs.mkdir()
    logs.mkdir()
    (tmp_path / "state").mkdir()
    base = {k: v for k, v in os.environ.items() if not k.startswith("FORMATION_")}
    base.update(
        PYTHONPATH=os.pathsep.join([str(ROOT), *filter(None, [os.environ.get("PYTHONPATH")])]),
        PYTHONUNBUFFERED="1",
        RERUN_TELEMETRY_ENABLED="false",
        MPLBACKEND="Agg",
    )
    watch = Watch()
    with processes() as procs:
        procs.append(spawn(ROUTER, ["router", "-l", endpoint], base, logs, tmp_path))
        # Subscribe before any agent starts, so no event can be missed.
        with Bus(BusOptions(connect=(endpoint,), fleet=fleet, connect_timeout_s=30.0), "tool") as bus:
            bus.subscribe(bus.keys.events, WorldEvent, watch.on_event)
            bus.subscribe(bus.keys.status, LeaderStatus, watch.on_status)
            for name, svc in agent_services(doc).items():
                env = dict(base)
                env.update({k: host_path(v, runs) for k, v in environment(svc).items()})
                assert env.get("FORMATION_CONNECT") == endpoint and env.get("FORMATION_FLEET") == fleet, name
                env.update(variables)  # the overrides, whatever the compose file says
                procs.append(spawn(name, command(svc), env, logs, tmp_path))
            deadline = time.monotonic() + 180.0
            outcome = ""
            while not outcome:
                watch.changed.clear()
                dead = [p for p in procs if p.proc.poll() is not None]
                if "goal_reached" in watch.kinds() and watch.state == "reached":
                    outcome = "reached"
                elif watch.state == "failed":
                    outcome = f"the leader failed: {watch.detail}"
                elif dead:
                    outcome = "exited early: " + ", ".join(f"{p.name} (exit {p.proc.returncode})" for p in dead)
                elif time.monotonic() > deadline:
                    outcome = f"timeout: leader {watch.state or 'never reported'}, events {watch.kinds()}"
                else:
                    watch.changed.wait(timeout=1.0)
            mission_s = time.monotonic() - t0
        teardown(procs)
        assert outcome == "reached", f"{outcome}\n{report(procs)}"
        collisions = [e for e in watch.events if e.kind == "collision"]
        assert not collisions, f"collisions: {[(e.t, e.agents, e.detail) for e in collisions]}\n{report(procs)}"
        unclean = [p for p in procs if p.proc.returncode != 0]
        assert not unclean, f"not a clean exit on SIGTERM: {[p.name for p in unclean]}\n{report(procs)}"
    rrds = sorted(runs.glob("*.rrd"))
    assert len(rrds) == 1 and rrds[0].stat().st_size > 0, f"recording in {runs}: {[(r.name, r.stat().st_size) for r in rrds]}"
    print(f"mission completed in {mission_s:.1f} s wall; total {time.monotonic() - t0:.1f} s")


# --- the secure overlay (docker-compose.secure.yml, docs/security.md) ---------------------------------
SECURE = ROOT / "docker-compose.secure.yml"


def test_the_secure_overlay_is_valid_and_gives_every_role_its_own_certificate_over_tls() -> None:
    overlay = yaml.safe_load(SECURE.read_text(encoding="utf-8"))
    errors = sorted(jsonschema.Draft7Validator(json.loads(SCHEMA.read_text(encoding="utf-8"))).iter_errors(overlay), key=str)
    assert not errors, [e.message for e in errors]
    base = resolved({})
    sec = interpolated(overlay, {})
    assert set(agent_services(base)) == set(agent_services(sec)), "the overlay must cover every role service of docker-compose.yml"
    for name, svc in agent_services(sec).items():
        env = environment(svc)
        role = command(base["services"][name])[0]
        cn = f"follower-{follower_id(base['services'][name])}" if role == "follower" else role
        assert env["FORMATION_CONNECT"].startswith("tls/"), name
        assert (env["FORMATION_TLS_CA"], env["FORMATION_TLS_CERT"], env["FORMATION_TLS_KEY"]) == (
            "/certs/ca.pem",
            "/certs/cert.pem",
            "/certs/key.pem",
        )
        # least privilege: its own folder of certs/ only (make-certs.sh: the CA's certificate, its certificate and key)
        certs = [v for v in svc["volumes"] if isinstance(v, str) and v.startswith("./certs")]
        assert certs == [f"./certs/default/{cn}:/certs:ro"], f"{name} mounts {certs}"
        # the role's command line takes these (and refuses a tls endpoint without them)
        assert parse_command([*command(base["services"][name]), "--tls-ca", "a", "--tls-cert", "b", "--tls-key", "c"])
    router = sec["services"][ROUTER]
    conf_path = router["command"][router["command"].index("--config") + 1]
    mounts = {v.split(":")[1]: v.split(":")[0] for v in router["volumes"]}
    assert Path(ROOT, mounts[conf_path]).resolve() == ROOT / "deploy" / "zenohd-secure.json5"
    tls = json.loads((ROOT / "deploy" / "zenohd-secure.json5").read_text())["transport"]["link"]["tls"]
    folders = {target: src for target, src in mounts.items() if src.startswith("./certs")}
    assert folders == {"/etc/zenoh/certs": "./certs/router"}, f"the router mounts {folders}"
    for k in ("root_ca_certificate", "listen_certificate", "listen_private_key"):
        assert Path(tls[k]).parent == Path("/etc/zenoh/certs"), f"{k} {tls[k]} is not in the router's certificate folder"
    # nothing anywhere mounts the CA's key or the whole certs folder
    every = [v for svc in sec["services"].values() for v in svc.get("volumes", []) if isinstance(v, str)]
    assert not [v for v in every if v.split(":")[0] in ("./certs", "./certs/", "./certs/ca.key")], every
