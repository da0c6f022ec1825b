"""`formation <role>`: the command line of every process (PROTOCOL.md), one function per role.

Each flag is also readable from an environment variable (for containers). Exit codes: 0 clean
shutdown, 1 runtime failure, 2 bad input (scenario, flags, config).
"""

from __future__ import annotations

import argparse
import faulthandler
import gc
import logging
import os
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

from launcher.tool import check_folder
from protocol.bus import Bus, BusError, setup_logging
from protocol.config import add_bus_arguments, bus_options
from protocol.exits import EXIT_BAD_INPUT, EXIT_FAIL, EXIT_OK

if TYPE_CHECKING:  # (the planning stack is imported by the roles that use it: `formation --help` stays quick)
    from formation.scenario import Scenario

# seconds a role has to exit once told to stop (SIGTERM/SIGINT, or its main loop ending); the
# recorder flushes its recording on the way out (docker-compose.yml gives it 30 s, others 10 s)
STOP_DEADLINE_S = {"recorder": 25.0}
STOP_DEADLINE_DEFAULT_S = 8.0
ROLE_HELP = {
    "router": "a Zenoh router (the embedded default; containers use the official image)",
    "world": "the world simulator: time, physics, obstacles, ground truth, events",
    "planner": "the planner service (a queryable on planner/plan)",
    "leader": "the leader (agent 0): plans, broadcasts the reference, tracks the path",
    "follower": "a follower (agent K >= 1): barrier controller on its slot",
    "recorder": "writes the run's Rerun recording",
}


def _env(name: str, default: str | None = None) -> str | None:
    v = os.environ.get(name)
    return v if v not in (None, "") else default


def _env_flag(name: str) -> bool:
    v = (_env(name) or "").strip().lower()
    if v in ("", "0", "false", "no", "off"):
        return False
    if v in ("1", "true", "yes", "on"):
        return True
    raise ValueError(f"{name}={v!r}: expected 1/true/yes/on or 0/false/no/off")


def _num(conv: type, env: str) -> Callable[[str], object]:
    """An argparse type that converts lazily (only for the role being started) and names the
    environment variable the value may have come from."""

    def parse(v: str) -> object:
        try:
            return conv(v)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{v!r} is not {'an integer' if conv is int else 'a number'} (flag or {env})") from None

    parse.__name__ = conv.__name__
    return parse


def add_role_parsers(sub: argparse._SubParsersAction) -> None:
    for role, help_ in ROLE_HELP.items():
        p = sub.add_parser(role, help=help_, description=help_)
        add_bus_arguments(p)
        p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
        if role != "router" and role != "planner":
            p.add_argument("--scenario", default=_env("FORMATION_SCENARIO"), help="scenario TOML file [FORMATION_SCENARIO]")
        if role == "world":
            p.add_argument(
                "--rate",
                type=_num(float, "FORMATION_RATE"),
                default=_env("FORMATION_RATE", "50.0"),
                help="simulation rate in Hz (default 50) [FORMATION_RATE]",
            )
            p.add_argument(
                "--speed",
                type=_num(float, "FORMATION_SPEED"),
                default=_env("FORMATION_SPEED", "1.0"),
                help="simulated seconds per wall second (default 1) [FORMATION_SPEED]",
            )
            p.add_argument(
                "--lockstep",
                action="store_true",
                help="tick only when every agent answered [FORMATION_LOCKSTEP=1|true]",
            )
            p.add_argument(
                "--state",
                default=_env("FORMATION_STATE"),
                metavar="FILE",
                help="keep a snapshot here and resume from it after a restart (delete it to start afresh) [FORMATION_STATE]",
            )
            p.add_argument(
                "--max-time",
                type=_num(float, "FORMATION_MAX_TIME"),
                default=_env("FORMATION_MAX_TIME", "inf"),
                help="stop after this many simulated seconds [FORMATION_MAX_TIME]",
            )
        if role == "planner":
            p.add_argument(
                "--workers",
                type=_num(int, "FORMATION_PLANNER_WORKERS"),
                default=_env("FORMATION_PLANNER_WORKERS", "2"),
                help="planning threads (default 2) [FORMATION_PLANNER_WORKERS]",
            )
            p.add_argument(
                "--keep-failed",
                default=_env("FORMATION_KEEP_FAILED"),
                metavar="DIR",
                help="write each request answered without a plan here, to replay with `formation plan --request FILE` "
                "(at most 50) [FORMATION_KEEP_FAILED]",
            )
            p.add_argument(
                "--rrd-dir",
                default=_env("FORMATION_PLANNER_RRD_DIR"),
                metavar="DIR",
                help="record each search's tree for the run's recording (needs --run-id): each planner process writes"
                " DIR/planner-<pid>.rrd [FORMATION_PLANNER_RRD_DIR]",
            )
            p.add_argument(
                "--run-id", default=_env("FORMATION_RUN_ID"), help="the run's Rerun recording id (the recorder's) [FORMATION_RUN_ID]"
            )
            p.add_argument(
                "--viewer", action="store_true", help="also stream each search's tree to a Rerun viewer on 127.0.0.1:9876 (needs --run-id)"
            )
        if role == "leader":
            p.add_argument(
                "--algorithm", choices=["astar", "rrtstar"], default=_env("FORMATION_ALGORITHM"), help="planner (default: the scenario's)"
            )
            p.add_argument(
                "--replan-period",
                type=_num(float, "FORMATION_REPLAN_PERIOD"),
                default=_env("FORMATION_REPLAN_PERIOD", "0.0"),
                metavar="S",
                help="replan from where the team stands every S simulated seconds (0 = only on changes) [FORMATION_REPLAN_PERIOD]",
            )
            p.add_argument(
                "--refine",
                type=_num(float, "FORMATION_REFINE"),
                default=_env("FORMATION_REFINE", "2.0"),
                metavar="S",
                help="RRT* refines its first solution for at most S wall seconds while the team holds (inf: until the"
                " scenario's time limit; default 2) [FORMATION_REFINE]",
            )
        if role == "follower":
            p.add_argument("--id", type=_num(int, "FORMATION_ID"), default=_env("FORMATION_ID"), help="agent id K >= 1 [FORMATION_ID]")
        if role == "recorder":
            p.add_argument(
                "--rrd", default=_env("FORMATION_RRD"), help="recording file (default OUT/<time>-<scenario>.rrd) [FORMATION_RRD]"
            )
            p.add_argument("--out", default=_env("FORMATION_OUT", "runs"), help="folder for the default recording path [FORMATION_OUT]")
            p.add_argument(
                "--run-id", default=_env("FORMATION_RUN_ID"), help="Rerun recording id shared by the run's processes [FORMATION_RUN_ID]"
            )
            p.add_argument("--viewer", action="store_true", help="also stream to a Rerun viewer on 127.0.0.1:9876")


def _scenario(args: argparse.Namespace) -> Scenario:
    if not args.scenario:
        raise ValueError("no scenario given: pass --scenario FILE or set FORMATION_SCENARIO")
    from launcher.plan_cmd import load_scenario

    return load_scenario(args.scenario)


def exit_watchdog(
    stop: threading.Event, after_s: float, log: logging.Logger, exit_fn: Callable[[int], object] = os._exit
) -> threading.Thread:
    """Once `stop` is set, give the process `after_s` to exit; after that log it, dump every
    thread's stack to stderr (where it hangs) and exit with EXIT_FAIL. A stop that hangs (seen once
    in CI: a world that did not react to SIGTERM for 10 s, until it was killed, without a trace)
    would otherwise wait for SIGKILL and say nothing. A daemon thread: a normal exit ends it."""

    def watch() -> None:
        stop.wait()
        if threading.Event().wait(after_s):  # never set: a plain bounded wait
            return
        log.error("still running %.0f s after being told to stop: exiting; where each thread is:", after_s)
        faulthandler.dump_traceback(file=sys.stderr, all_threads=True)
        sys.stderr.flush()
        exit_fn(EXIT_FAIL)

    th = threading.Thread(target=watch, name="exit-watchdog", daemon=True)
    th.start()
    return th


def run_role(args: argparse.Namespace) -> int:
    role = args.command
    given_id = getattr(args, "id", None) if role == "follower" else 0
    ident = given_id if given_id is not None else 0
    setup_logging(role, ident if role == "follower" else "", args.verbose)
    log = logging.getLogger(f"formation.{role}")
    if role == "router":
        args.mode = "router"
    try:
        opts = bus_options(args)
        sc = _scenario(args) if role not in ("router", "planner") else None
        lockstep = role == "world" and (args.lockstep or _env_flag("FORMATION_LOCKSTEP"))
        if role == "follower" and sc is not None and (given_id is None or not 1 <= ident < sc.n):
            if given_id is None:
                raise ValueError(f"a follower needs its agent id: pass --id K (1..{sc.n - 1} for scenario {sc.name!r}) or set FORMATION_ID")
            raise ValueError(f"--id must be in 1..{sc.n - 1} for scenario {sc.name!r} (N = {sc.n}), got {ident}")
        if role == "world":
            from world_sim.world import WorldOptions

            WorldOptions(rate_hz=args.rate, speed=args.speed)  # the world's own checks, before the bus opens
        if role == "planner" and args.workers < 1:
            raise ValueError(f"--workers must be >= 1, got {args.workers}")
        if role == "planner" and (args.rrd_dir or args.viewer) and not args.run_id:
            flag = "--rrd-dir" if args.rrd_dir else "--viewer"
            raise ValueError(f"{flag} needs --run-id: the recording id of the run (the recorder's --run-id) for the searches to join")
        if role == "planner" and args.rrd_dir:
            check_folder(args.rrd_dir, "--rrd-dir")
    except ValueError as e:  # (a ScenarioError is one)
        print(f"formation {role}: error: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    try:
        bus = Bus(opts, role, ident)
    except BusError as e:
        print(f"formation {role}: error: {e}", file=sys.stderr)
        return EXIT_FAIL
    bus.install_signal_handlers()
    exit_watchdog(bus.stop, STOP_DEADLINE_S.get(role, STOP_DEADLINE_DEFAULT_S), log)
    t0 = time.monotonic()
    try:
        bus.refuse_duplicate()
        if bus.stop.is_set():  # told to stop while it waited for a duplicate to go
            return EXIT_OK
        main = _role_main(args, role, ident, bus, sc, lockstep)
        freeze_startup_heap()
        code = main()
        return EXIT_BAD_INPUT if bus.duplicate is not None else code  # (said in the log already)
    except ValueError as e:
        log.error("%s", e)
        return EXIT_BAD_INPUT
    finally:
        bus.close()
        log.info("stopped after %.1f s", time.monotonic() - t0)
        if not bus.closed_cleanly:  # the interpreter's exit would wait for the session's threads
            logging.shutdown()
            sys.stdout.flush()
            os._exit(EXIT_FAIL)


def freeze_startup_heap() -> None:
    """Everything imported and built at start-up lives for the whole process: keep it out of the
    cyclic collector, whose full passes over it otherwise stall a message callback for ~40 ms
    (measured: decode of a Reference max 40 ms -> 2.5 ms over 3000 decodes)."""
    gc.collect()
    gc.freeze()


def _role_main(args: argparse.Namespace, role: str, ident: int, bus: Bus, sc: Scenario | None, lockstep: bool) -> Callable[[], int]:
    """The role's main loop, with its modules imported (the caller freezes the start-up heap)."""
    if role == "router":

        def router() -> int:
            logging.getLogger("formation.router").info(
                "router listening on %s", ", ".join(bus.opts.listen) or f"the endpoints of {bus.opts.config_file}"
            )
            bus.mark_ready()
            bus.stop.wait()
            return EXIT_OK

        return router
    if role == "planner":
        from planner_service import service

        keep = Path(args.keep_failed) if args.keep_failed else None
        recording = None
        if args.rrd_dir or args.viewer:
            from planner_service.recording import PlanRecording
            from protocol.recording import VIEWER_PORT

            # a file of its own: a restarted planner, or a second one, would truncate or garble a shared one
            path = Path(args.rrd_dir) / f"planner-{os.getpid()}.rrd" if args.rrd_dir else None
            recording = PlanRecording(path, args.run_id, VIEWER_PORT if args.viewer else None)
        return lambda: service.run(bus, args.workers, keep, recording)
    assert sc is not None
    if role == "world":
        from world_sim import world

        state = Path(args.state) if args.state else None
        opts = world.WorldOptions(rate_hz=args.rate, speed=args.speed, lockstep=lockstep, max_time_s=args.max_time, state_file=state)
        return lambda: world.run(bus, sc, opts)
    if role in ("leader", "follower"):
        from formation.warmup import warm

        warm(planners=False)  # the controllers' kernels, before the role's token says it is up
    if role == "leader":
        from agents import leader

        lopts = leader.LeaderOptions(replan_period_s=args.replan_period, algorithm=args.algorithm, refine_s=args.refine)
        return lambda: leader.run(bus, sc, lopts)
    if role == "follower":
        from agents import follower

        return lambda: follower.run(bus, sc, ident)
    if role == "recorder":
        from world_sim import recorder

        run_id = args.run_id or f"{time.strftime('%Y%m%d-%H%M%S')}-{sc.name}"
        path = Path(args.rrd) if args.rrd else Path(args.out) / f"{run_id}.rrd"
        return lambda: recorder.run(bus, sc, path, run_id, viewer=args.viewer)
    raise ValueError(f"unknown role {role!r}")
