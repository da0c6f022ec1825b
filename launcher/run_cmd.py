"""`formation run SCENARIO`: the whole system on this machine, every role its own OS process.

Starts a router on the endpoint, then world, planner, recorder, followers and leader as child
processes connected to it; waits for their liveliness tokens (no fixed sleeps); shows live
progress; prints a summary; exits 0 when the goal is reached with no collision, 1 with the reason
otherwise, 2 for bad input; tears every child down on exit or Ctrl-C. Children's logs go to
OUT/<run-id>/logs/<role>.log.
"""

from __future__ import annotations

import argparse
import contextlib
import errno
import math
import os
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

import numpy as np

from formation.control import min_pair_distance
from formation.geometry import Box, World
from formation.mission import obstacles_on_robots
from formation.planning.summary import switch_text, switches
from formation.scenario import Scenario, ScenarioError
from launcher.tool import check_folder, check_writable, unmake
from protocol.bus import Bus, BusError
from protocol.config import DEFAULT_ENDPOINT, BusOptions, check_endpoint, ip_address
from protocol.convert import reference_arrays, to_box
from protocol.exits import EXIT_BAD_INPUT, EXIT_FAIL, EXIT_OK, EXIT_SIGNAL_BASE
from protocol.keys import Keys, check_chunk
from protocol.messages import LeaderStatus, ObstacleSet, Reference, WorldEvent, WorldState, parse_obstacle_detail

ROUTER_WAIT_S = 30.0  # for the router child to take connections (at most --timeout)
JOIN_ATTEMPT_S = 2.0  # one connection attempt: between two, the launcher looks whether a child died
STARTUP_TIMEOUT_S = 60.0
MAX_RESTARTS = 3  # per child, with --restart


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _port_in_use(host: str, port: int) -> bool:
    """Whether something on this machine listens on host:port already (a host that is not this
    machine's is not "in use": the router says why it cannot listen there)."""
    with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # a just-closed router leaves TIME_WAIT sockets
        try:
            s.bind((host, port))
        except OSError as e:
            return e.errno == errno.EADDRINUSE
        return False


def check_endpoint_free(ep: str) -> None:
    """ValueError when the router of `formation run` could not listen on `ep` because another
    program (another run's router, say) has its port: the run's processes would join that program's
    bus and the summary would report another system. Only tcp-like endpoints are looked at."""
    parts = ip_address(ep)
    if parts is None:
        return
    proto, host, port = parts
    if proto in ("tcp", "tls", "ws") and port > 0 and _port_in_use(host, port):
        raise ValueError(
            f"--endpoint {ep}: port {port} is in use (another router, perhaps of another run, or another program):"
            " pick another port, or leave --endpoint out to use 7447 or a free port"
        )


def choose_endpoint(requested: str | None) -> tuple[str, str]:
    """(endpoint, note): the requested one, or the default, or a free loopback port if 7447 is taken."""
    if requested:
        return requested, ""
    if not _port_in_use("127.0.0.1", 7447):
        return DEFAULT_ENDPOINT, ""
    ep = f"tcp/127.0.0.1:{free_port()}"
    return ep, f"port 7447 is taken; using {ep}"


def start_viewer(rrd: Path, port: int | None = None) -> tuple[bool, str]:
    """(whether the recorder should stream to a viewer, what to tell the user): a viewer already
    listening on 127.0.0.1:port (default 9876) is used; else one is spawned where a window can open."""
    from protocol.recording import VIEWER_PORT, speaks_grpc
    from world_sim.recording import spawn_viewer  # (imports rerun)

    port = VIEWER_PORT if port is None else port
    there = speaks_grpc(port)
    if there:
        return True, f"streaming the run to the Rerun viewer on 127.0.0.1:{port}"
    later = f"recording to {rrd} only; open it afterwards with `rerun {rrd}`"
    if there is False:  # a viewer could not listen there either
        return False, f"no Rerun viewer: something else listens on 127.0.0.1:{port} (not a gRPC server); {later}"
    why = spawn_viewer(port)
    if why is None:
        return True, f"started a Rerun viewer on 127.0.0.1:{port}"
    return False, f"no Rerun viewer: {why}; {later}, or start `rerun` first (it listens on port {port})"


def _join(run: Run, budget_s: float, stopping: threading.Event) -> Bus | None:
    """The launcher's own session, once the router takes connections; None after saying why not:
    a child that exited (the router, say, whose port is taken) is reported as soon as it exits;
    None at once on Ctrl-C."""
    end = time.monotonic() + budget_s
    while not stopping.is_set():
        left = end - time.monotonic()
        try:
            return Bus(BusOptions(connect=(run.endpoint,), fleet=run.fleet, connect_timeout_s=max(0.5, min(JOIN_ATTEMPT_S, left))), "tool")
        except BusError as e:
            d = run.dead_child()
            if d is not None:
                print(
                    f"formation run: error: {d.name} exited with code {d.proc.returncode} before the bus was up:\n{d.tail()}",
                    file=sys.stderr,
                )
                return None
            if time.monotonic() >= end:
                print(f"formation run: error: the router at {run.endpoint} took no connection within {budget_s:g} s ({e})", file=sys.stderr)
                return None
    return None


def _new_run_dir(out: Path, base: str) -> str:
    """A run id whose folder under `out` this call created (two runs started in the same second
    get base and base-2: their logs and snapshots never mix)."""
    out.mkdir(parents=True, exist_ok=True)
    for k in range(1, 1000):
        run_id = base if k == 1 else f"{base}-{k}"
        try:
            (out / run_id).mkdir()
            return run_id
        except FileExistsError:
            continue
    raise RuntimeError(f"cannot make a run folder for {base} in {out}")


def _die_with_parent() -> None:
    """In the child, before exec: ask Linux to SIGTERM it when the launcher dies (even by SIGKILL),
    so no role outlives a killed `formation run`. Elsewhere a no-op."""
    if sys.platform.startswith("linux"):
        import ctypes

        with contextlib.suppress(Exception):
            ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


@dataclass
class Child:
    name: str
    role: str
    proc: subprocess.Popen[bytes]
    log_path: Path
    log_file: IO[bytes]
    extra: tuple[str, ...] = ()
    restarts: int = 0

    def tail(self, lines: int = 15) -> str:
        try:
            text = self.log_path.read_text(errors="replace").splitlines()
        except OSError:
            return ""
        return "\n".join("    " + ln for ln in text[-lines:])


@dataclass
class Watch:
    """What the launcher sees on the bus."""

    alive: set[tuple[str, str]] = field(default_factory=set)
    status: LeaderStatus | None = None
    events: list[WorldEvent] = field(default_factory=list)
    plans: list[Reference] = field(default_factory=list)
    t: float = 0.0
    min_pair: float = float("inf")
    min_clear: float = float("inf")
    goal: bool = False
    world_collisions: int = 0  # the world's running total, from its states
    track: list[tuple[float, np.ndarray, str]] = field(default_factory=list)
    obstacles: ObstacleSet | None = None
    ever: dict[str, Box] = field(default_factory=dict)  # every obstacle seen in the run, as last seen
    changed: threading.Event = field(default_factory=threading.Event)

    @property
    def collisions(self) -> int:
        """The world's count, or the collision events seen if more (right even when an event or
        a state was missed)."""
        return max(self.world_collisions, sum(e.kind == "collision" for e in self.events))


class Run:
    def __init__(self, args: argparse.Namespace, sc: Scenario, scenario_path: str) -> None:
        self.args, self.sc, self.scenario_path = args, sc, scenario_path
        self.endpoint, note = choose_endpoint(args.endpoint)
        if note:
            print(note, file=sys.stderr)
        out = Path(args.out)
        self.run_id = _new_run_dir(out, f"{time.strftime('%Y%m%d-%H%M%S')}-{sc.name}")
        self.rrd = Path(args.rrd) if args.rrd else out / f"{self.run_id}.rrd"
        self.run_dir = out / self.run_id  # the planner's searches go here too (planner-<pid>.rrd), merged into the recording at the end
        self.log_dir = self.run_dir / "logs"
        self.state_file = self.run_dir / "world-state.msgpack"  # only for restarts during the run
        self.failed_dir = self.run_dir / "failed-requests"  # the planner keeps what it could not plan
        self.children: list[Child] = []
        self.restarted: list[str] = []
        self.notes: list[str] = []  # lines for the summary
        # the world starts afresh from the scenario's start, before this launcher sees its first state
        self.watch = Watch(track=[(0.0, sc.start_positions(), sc.start_formation)])
        self.fleet = args.fleet
        self.viewer = False  # whether the recorder streams to a viewer (start_viewer)
        self._world: World = sc.world

    # --- processes ------------------------------------------------------------------------------
    def spawn(self, name: str, role: str, *extra: str, restarts: int = 0) -> Child:
        self.log_dir.mkdir(parents=True, exist_ok=True)
        path = self.log_dir / f"{name}.log"
        f = open(path, "ab" if restarts else "wb")  # noqa: SIM115 - closed in teardown
        flag = ["-l", self.endpoint] if role == "router" else ["-e", self.endpoint]
        cmd = [sys.executable, "-m", "launcher.cli", role, *flag, "--fleet", self.fleet, *extra]
        # NO_COLOR: the log is a file (Rerun's Rust log lines came with ANSI colour codes in it)
        env = dict(os.environ, PYTHONUNBUFFERED="1", RERUN_TELEMETRY_ENABLED="false", NO_COLOR="1")
        proc = subprocess.Popen(
            cmd, stdout=f, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env, start_new_session=True, preexec_fn=_die_with_parent
        )
        c = Child(name, role, proc, path, f, tuple(extra), restarts)
        self.children.append(c)
        return c

    def restart(self, dead: Child) -> Child:
        """Start a child that exited again, with the same command line (its log continues)."""
        self.children.remove(dead)
        dead.log_file.close()
        return self.spawn(dead.name, dead.role, *dead.extra, restarts=dead.restarts + 1)

    def start(self) -> None:
        a, sc = self.args, ["--scenario", self.scenario_path]
        self.spawn("router", "router")
        # a world started again (--restart) resumes from its snapshot; each run has its own
        world = [*sc, "--speed", str(a.speed), "--state", str(self.state_file)] + (["--lockstep"] if a.lockstep else [])
        self.spawn("world", "world", *world)
        viewer = ["--viewer"] if self.viewer else []  # the planner's searches join the recorder's in the viewer
        recording = ["--rrd-dir", str(self.run_dir), "--run-id", self.run_id, *viewer]
        self.spawn("planner", "planner", "--keep-failed", str(self.failed_dir), *recording)
        self.spawn("recorder", "recorder", *sc, "--rrd", str(self.rrd), "--run-id", self.run_id, *viewer)
        for k in range(1, self.sc.n):
            self.spawn(f"follower-{k}", "follower", *sc, "--id", str(k))
        leader = [*sc, "--replan-period", str(a.replan_period), "--refine", str(a.refine)]
        leader += ["--algorithm", a.algorithm] if a.algorithm else []
        self.spawn("leader", "leader", *leader)

    def merge_recordings(self) -> None:
        """The planner's searches (a file per planner process) into the run's recording, one file
        to open; what cannot be merged stays, and the summary says how to open it with the run's."""
        parts = sorted(self.run_dir.glob("planner-*.rrd"))
        if not parts:
            return
        if not self.rrd.exists():
            names = " ".join(shlex.quote(str(p)) for p in parts)
            self.notes.append(f"  the planner's searches are in {names} (the run's recording {self.rrd} was not written)")
            return
        from world_sim.recording import merge_into  # (imports rerun)

        for part in parts:
            why = merge_into(self.rrd, part)
            if why is not None:
                both = f"rerun {shlex.quote(str(self.rrd))} {shlex.quote(str(part))}"
                self.notes.append(f"  the planner's searches stay in {part} ({why}): open both, {both}")

    def expected(self) -> set[tuple[str, str]]:
        exp = {("world", "0"), ("planner", "0"), ("recorder", "0"), ("leader", "0")}
        return exp | {("follower", str(k)) for k in range(1, self.sc.n)}

    def dead_child(self) -> Child | None:
        for c in self.children:
            if c.proc.poll() is not None:
                return c
        return None

    def teardown(self) -> None:
        """Stop the children in stages: the leader first (followers going before it would be lost
        followers to replan for: a request sent while the run ends, and a failed one when the leader
        had given up), then the followers, world and planner, recorder, router."""
        order = {"leader": 0, "follower": 1, "world": 2, "planner": 2, "recorder": 3, "router": 4}
        for stage in range(5):
            group = [c for c in self.children if order[c.role] == stage and c.proc.poll() is None]
            for c in group:
                with contextlib.suppress(ProcessLookupError):
                    c.proc.send_signal(signal.SIGTERM)
            deadline = time.monotonic() + (8.0 if stage == 3 else 4.0)
            for c in group:
                try:
                    c.proc.wait(timeout=max(0.1, deadline - time.monotonic()))
                except subprocess.TimeoutExpired:
                    print(f"{c.name} did not stop on SIGTERM; killing it", file=sys.stderr)
                    c.proc.kill()
                    c.proc.wait(timeout=5)
        for c in self.children:
            c.log_file.close()
        self.state_file.unlink(missing_ok=True)

    # --- bus watch ------------------------------------------------------------------------------
    def attach(self, bus: Bus) -> None:
        w = self.watch
        k = bus.keys

        def alive(role: str, ident: str, up: bool) -> None:
            (w.alive.add if up else w.alive.discard)((role, ident))
            w.changed.set()

        def status(_k: str, st: LeaderStatus) -> None:
            w.status = st
            w.changed.set()

        def event(_k: str, ev: WorldEvent) -> None:
            w.events.append(ev)
            if ev.kind == "goal_reached":
                w.goal = True
            w.changed.set()

        def state(_k: str, ws: WorldState) -> None:
            w.world_collisions = max(w.world_collisions, ws.collisions)
            if ws.goal_reached and not w.goal:
                w.goal = True
                w.changed.set()
            w.t = ws.t
            x = np.array([a.p for a in ws.agents])
            w.min_pair = min(w.min_pair, min_pair_distance(x))
            if self._world.n_obstacles:
                w.min_clear = min(w.min_clear, float(self._world.clearance(x).min()))
            if not w.track or ws.t - w.track[-1][0] >= 0.25:
                w.track.append((ws.t, x, w.status.formation if w.status else ""))

        def obstacles(_k: str, s: ObstacleSet) -> None:
            w.obstacles = s
            self._world = World(self.sc.world.bounds, tuple(to_box(o) for o in s.obstacles), self.sc.world.robot)
            w.ever.update({b.id: b for b in self._world.obstacles})

        def reference(_k: str, ref: Reference) -> None:
            if not any(r.plan_id == ref.plan_id for r in w.plans):
                w.plans.append(ref)

        bus.watch_alive(alive)
        bus.subscribe(k.status, LeaderStatus, status)
        bus.subscribe(k.events, WorldEvent, event)
        bus.subscribe_latest(k.state, WorldState, state)  # the newest only: its clearance check never builds a backlog
        bus.subscribe(k.reference, Reference, reference)
        bus.subscribe(k.obstacle_set, ObstacleSet, obstacles)

    def progress(self, stream: IO[str], final: bool = False) -> None:
        msg = progress_line(self.watch, self.expected())
        if stream.isatty():
            # redrawn in place: cut to the terminal's width (a longer line wraps, and each redraw
            # would leave a line behind) and padded to it (over what a longer line left)
            width = max(20, shutil.get_terminal_size((160, 24)).columns - 1)
            stream.write("\r" + msg[:width].ljust(width) + ("\n" if final else ""))
        else:
            stream.write(msg + "\n")
        stream.flush()


DETAIL_CHARS = 72  # of the leader's reason shown on the progress line


def progress_line(w: Watch, expected: set[tuple[str, str]]) -> str:
    """The live progress line: processes up while starting, then the leader's state, waypoint,
    formation, slot error, plans and collisions, and why it holds, plans or failed (its status
    detail: "waiting for follower 3 to close in (7.2 m from the team)", a replan's reason)."""
    st = w.status
    if st is None:
        return f"t = {w.t:6.1f} s  starting: {len(w.alive & expected)}/{len(expected)} processes up"
    n_wp = len(w.plans[-1].waypoints) if w.plans else 0
    gone = ("leader", "0") not in w.alive  # its last status is stale: say so, not its old state
    msg = (
        f"t = {w.t:6.1f} s  leader {'lost' if gone else st.state:<9} waypoint {st.waypoint:>3}/{max(n_wp - 1, 0):<3} {st.formation:<10} "
        f"slot error {st.error:4.2f} m  plans {len(w.plans)}  collisions {w.collisions}"
    )
    if gone:
        msg += f"  (no leader process: its last status was {st.state}; the followers hold)"
    elif st.state in ("holding", "planning", "failed") and st.detail:
        why = st.detail if len(st.detail) <= DETAIL_CHARS else st.detail[: DETAIL_CHARS - 1] + "…"
        msg += f"  ({why})"
    return msg


def _failed_lines(folder: Path, fleet: str) -> list[str]:
    """The requests the planner kept (files named after their ids): the leader's and any other
    client's, told apart (the planner answers anyone on the bus)."""
    kept = sorted(folder.glob("*.msgpack")) if folder.is_dir() else []
    if not kept:
        return []
    keys = Keys(fleet)
    others = sum(not keys.leaders_request(f.name) for f in kept)
    whose = f" ({len(kept) - others} the leader's, {others} another client's)" if others else ""
    return [f"  {len(kept)} plan request(s) failed{whose}, kept in {folder}; replay one: formation plan --request {kept[0]}"]


def distances(w: Watch, pair_min: float) -> str:
    """The summary's line of least distances, in words when there was nothing to measure."""
    if not math.isfinite(w.min_pair):  # a team has at least two robots: finite once a state is seen
        return "  no world state was seen: no distances to report"
    clear = f"{w.min_clear:.3f} m" if math.isfinite(w.min_clear) else "none (no obstacles)"
    return f"  min pair distance {w.min_pair:.3f} m (safety {pair_min:.3f} m); min obstacle clearance {clear}"


def _summary(run: Run, outcome: str, wall_s: float) -> str:
    w = run.watch
    changes = [switch_text(a, b, digits=1) for ref in w.plans[-1:] for a, b in switches(ref.waypoints)]
    lines = [
        f"run {run.run_id}: {outcome}",
        f"  simulated {w.t:.1f} s in {wall_s:.1f} s wall; {len(w.plans)} plan(s); collisions (world ground truth): {w.collisions}",
        distances(w, run.sc.model.pair_min),
        "  formation switches in the last plan: " + ("; ".join(changes) if changes else "none"),
        *([f"  restarted: {', '.join(run.restarted)}"] if run.restarted else []),
        *_failed_lines(run.failed_dir, run.fleet),
        *run.notes,
        f"  recording: {run.rrd}   logs: {run.log_dir}",
        f"  endpoint: {run.endpoint} (fleet {run.fleet!r})",
    ]
    return "\n".join(lines)


def main(args: argparse.Namespace) -> int:
    from launcher.plan_cmd import load_scenario

    made: list[Path] = []  # folders the checks made, removed again when the run is refused
    try:
        sc = load_scenario(args.scenario)
        from world_sim.world import WorldOptions

        WorldOptions(speed=args.speed)  # the world's own check of --speed, before anything starts
        if not args.timeout > 0:
            raise ValueError(f"--timeout must be > 0 seconds, got {args.timeout:g}")
        from agents.leader import LeaderOptions

        LeaderOptions(replan_period_s=args.replan_period, refine_s=args.refine)  # the leader's own checks, before it starts
        check_chunk(args.fleet, "fleet name")
        if args.endpoint:
            check_endpoint(args.endpoint)
            check_endpoint_free(args.endpoint)
        for flag in ("rrd", "png"):  # before anything starts: not after the run
            if getattr(args, flag):
                check_writable(getattr(args, flag), f"--{flag}", made)
        check_folder(args.out, "--out", made)
    except (ScenarioError, ValueError) as e:
        unmake(made)  # a refused run leaves no folders behind
        print(f"formation run: error: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    stopping = threading.Event()
    caught: list[int] = []  # the signals that came: the exit code is 128 + the first one's number

    def on_signal(signum: int, frame: object) -> None:
        caught.append(signum)
        stopping.set()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    outcome, code = "interrupted", EXIT_FAIL
    run = Run(args, sc, args.scenario)
    t0 = time.monotonic()
    try:
        if args.viewer:  # (up to 14 s where a display is set but no window opens)
            run.viewer, note = start_viewer(run.rrd)
            print(note, file=sys.stderr)
        if not stopping.is_set():
            run.start()
            bus = _join(run, min(ROUTER_WAIT_S, args.timeout), stopping)
            if bus is not None:
                with bus:
                    run.attach(bus)
                    outcome, code = _supervise(run, bus, stopping, t0)
            elif not stopping.is_set():
                return EXIT_FAIL
    finally:
        run.teardown()
        run.merge_recordings()  # (a Ctrl-C meanwhile is only noted: the merge is bounded and leaves no half file)
        for s, h in old.items():
            signal.signal(s, h)
    if caught:
        outcome, code = f"interrupted ({signal.Signals(caught[0]).name})", EXIT_SIGNAL_BASE + caught[0]
    print(_summary(run, outcome, time.monotonic() - t0))
    if args.png and run.watch.plans:
        from launcher.figure import TRACK_GAP_S, run_figure

        plans = [(reference_arrays(r)[0], [wp.formation for wp in r.waypoints]) for r in run.watch.plans]
        title = f"{sc.name}: live run, {len(plans)} plan(s), {run.watch.collisions} collision(s), {run.watch.t:.0f} s simulated"
        added_at: dict[str, float] = {}
        removed_at: dict[str, float] = {}
        for ev in run.watch.events:
            if ev.kind in ("obstacle_added", "obstacle_removed") and (parsed := parse_obstacle_detail(ev.detail)):
                (added_at if ev.kind == "obstacle_added" else removed_at)[parsed[0]] = ev.t  # the last time
        now = {b.id for b in run._world.obstacles}
        ever = {**{b.id: b for b in sc.world.obstacles}, **run.watch.ever}
        gone = {oid: (b, removed_at.get(oid)) for oid, b in ever.items() if oid not in now}
        hits = [(e.t, e.agents) for e in run.watch.events if e.kind == "collision"]
        # a gap: no state for a second simulated, or half a wall second at a high --speed (the launcher
        # keeps only the newest state: a short stall of its own at speed 6 skips 3 s simulated)
        gap_s = max(TRACK_GAP_S, 0.5 * args.speed)
        run_figure(run._world, sc.world, plans, run.watch.track, Path(args.png), title, sc.goal, added_at, gone, hits, gap_s)
        print(f"  figure: {args.png}")
    return code


def _world_causes(w: Watch, run: Run, bus: Bus) -> str:
    """What explains a failure on the world's side: obstacles put onto robots and collisions it
    reported, and (asked now, so it does not depend on events this watcher may have missed) the
    obstacles that robots stand in."""
    notes = [f"obstacle added onto robots: {e.detail}" for e in w.events if e.kind == "obstacle_added" and e.agents]
    notes += [f"collision of {list(e.agents)}: {e.detail}" for e in w.events if e.kind == "collision"]
    current = bus.get_one(bus.keys.obstacle_set, ObstacleSet, timeout_s=2.0)
    if current is not None and w.track:
        world = World(run.sc.world.bounds, tuple(to_box(o) for o in current.obstacles), run.sc.world.robot)
        notes += [f"obstacle {oid!r} is on robots {inside}" for oid, inside in obstacles_on_robots(w.track[-1][1], world)]
    return "".join(f"\n  the world reported: {n}" for n in dict.fromkeys(notes[-6:]))


def _supervise(run: Run, bus: Bus, stopping: threading.Event, t0: float) -> tuple[str, int]:
    w = run.watch
    args = run.args
    stream = sys.stderr
    last_print = last_fetch = 0.0
    started = False
    while True:
        w.changed.wait(0.25)
        w.changed.clear()
        now = time.monotonic()
        st = w.status
        if st is not None and st.plan_id and not any(r.plan_id == st.plan_id for r in w.plans) and now - last_fetch > 1.0:
            # a reference published before this client was subscribed: ask the leader for it
            last_fetch = now
            ref = bus.get_one(bus.keys.reference, Reference, timeout_s=1.0)
            if ref is not None and not any(r.plan_id == ref.plan_id for r in w.plans):
                w.plans.append(ref)
        if stopping.is_set():
            return "interrupted", EXIT_FAIL  # main says by which signal
        dead = run.dead_child()
        if dead is not None and args.restart and dead.restarts < MAX_RESTARTS:
            print(
                f"{dead.name} exited with code {dead.proc.returncode}; starting it again ({dead.restarts + 1} of {MAX_RESTARTS})",
                file=stream,
            )
            run.restarted.append(f"{dead.name} (exit {dead.proc.returncode})")
            run.restart(dead)
            dead = None
        if dead is not None:
            return f"failed: {dead.name} exited with code {dead.proc.returncode}\n{dead.tail()}", EXIT_FAIL
        if not started:
            missing = run.expected() - w.alive
            if not missing:
                started = True
            elif now - t0 > STARTUP_TIMEOUT_S:
                names = ", ".join(f"{r} {i}" for r, i in sorted(missing))
                return f"failed: {names} did not come up within {STARTUP_TIMEOUT_S:.0f} s", EXIT_FAIL
        st = w.status
        if st is not None and st.state == "failed":
            return f"failed: the leader gave up: {st.detail}{_world_causes(w, run, bus)}", EXIT_FAIL
        if w.goal and st is not None and st.state == "reached":
            if w.collisions:
                return f"goal reached, but with {w.collisions} collision(s)", EXIT_FAIL
            return "goal reached with no collision", EXIT_OK
        if now - t0 > args.timeout:
            return f"failed: timeout after {args.timeout:.0f} s (leader {st.state if st else 'never reported'})", EXIT_FAIL
        if not args.quiet and now - last_print >= (0.5 if stream.isatty() else 5.0):
            last_print = now
            run.progress(stream)
