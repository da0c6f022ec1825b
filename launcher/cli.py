"""Entry point of the `formation` command."""

from __future__ import annotations

import argparse
import sys


def build_parser() -> argparse.ArgumentParser:
    from launcher import tool
    from launcher.roles import add_role_parsers
    from protocol.config import add_bus_arguments

    p = argparse.ArgumentParser(prog="formation", description="Safe formation navigation of robot teams through clutter.")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    pl = sub.add_parser("plan", help="plan a scenario offline; print a summary, write a PNG and a Rerun recording")
    pl.add_argument("scenario", nargs="?", help="scenario TOML file (see scenarios/)")
    pl.add_argument(
        "--request",
        metavar="FILE",
        help="instead of a scenario: a plan request the planner kept (formation planner --keep-failed; "
        "formation run keeps them in OUT/<run>/failed-requests)",
    )
    pl.add_argument("--algorithm", choices=["astar", "rrtstar"], help="planner (default: the scenario's)")
    pl.add_argument("--seed", type=int, help="RRT* seed (default: the scenario's)")
    pl.add_argument("--time-limit", type=float, metavar="S", help="planning time limit in seconds (default: the scenario's)")
    pl.add_argument("--png", metavar="FILE", help="figure path (default: OUT/<scenario>-<algorithm>.png)")
    pl.add_argument("--rrd", metavar="FILE", help="Rerun recording path (default: OUT/<scenario>-<algorithm>.rrd)")
    pl.add_argument("--out", default="runs", metavar="DIR", help="folder for default output paths (default: runs)")
    pl.add_argument("--no-files", action="store_true", help="print the summary only")

    run = sub.add_parser("run", help="run a scenario end to end: router and every role as separate processes")
    run.add_argument("scenario", help="scenario TOML file (see scenarios/)")
    run.add_argument("--endpoint", metavar="E", help="router endpoint (default tcp/127.0.0.1:7447, or a free port if that is taken)")
    run.add_argument("--speed", type=float, default=1.0, metavar="X", help="simulated seconds per wall second (default 1)")
    run.add_argument(
        "--lockstep",
        action="store_true",
        help="world ticks only when every agent answered (no missed ticks under load; runs still vary with planning time)",
    )
    run.add_argument("--rrd", metavar="FILE", help="recording path (default OUT/<time>-<scenario>.rrd)")
    run.add_argument("--out", default="runs", metavar="DIR", help="folder for the recording and the process logs (default runs)")
    run.add_argument("--viewer", action="store_true", help="also show the run live in a Rerun viewer")
    run.add_argument("--timeout", type=float, default=600.0, metavar="S", help="give up after S wall seconds (default 600)")
    run.add_argument("--algorithm", choices=["astar", "rrtstar"], help="planner (default: the scenario's)")
    run.add_argument(
        "--replan-period", type=float, default=0.0, metavar="S", help="leader replans every S simulated seconds (0 = on changes only)"
    )
    run.add_argument(
        "--refine",
        type=float,
        default=2.0,
        metavar="S",
        help="RRT* refines its first solution for at most S wall seconds while the team holds (inf: until the time limit; default 2)",
    )
    run.add_argument("--fleet", default="default", metavar="NAME", help="fleet name (key prefix), to run several systems on one router")
    run.add_argument("--png", metavar="FILE", help="also draw the run (paths, robots' tracks) to this PNG")
    run.add_argument("-q", "--quiet", action="store_true", help="no live progress line")
    run.add_argument(
        "--restart",
        action="store_true",
        help="start a process that exits again (up to 3 times each) instead of ending the run: "
        "for trying faults, e.g. kill -9 a follower and watch the team replan and take it back",
    )

    ob = sub.add_parser("obstacle", help="add or remove an obstacle in a running system (triggers a replan)")
    obs = ob.add_subparsers(dest="action", required=True, metavar="ACTION")
    add = obs.add_parser("add", help="put a box obstacle")
    add.add_argument("id", help="obstacle id (letters, digits, '_', '-', '.')")
    add.add_argument("--center", type=float, nargs="+", required=True, metavar="C", help="x y [z] (z default: half the height)")
    add.add_argument("--size", type=float, nargs="+", default=[1.0, 1.0, 2.0], metavar="S", help="sx sy [sz] (default 1 1 2)")
    add.add_argument("--yaw", type=float, default=0.0, help="rotation about z in radians")
    rm = obs.add_parser("remove", help="delete an obstacle")
    rm.add_argument("id")
    ls = obs.add_parser("list", help="list the obstacles of a running world")
    for q in (add, rm, ls):
        add_bus_arguments(q, tool.CONNECT_TIMEOUT_S)
        q.add_argument("--wait", type=float, default=5.0, metavar="S", help="wait up to S seconds for the world to confirm (default 5)")

    he = sub.add_parser("health", help="list the processes of a running system and the messages each refused")
    add_bus_arguments(he, tool.CONNECT_TIMEOUT_S)
    he.add_argument("--wait", type=float, default=2.0, metavar="S", help="collect answers for S seconds (default 2)")

    sc = sub.add_parser(
        "secure-config",
        help="print the Zenoh router config of the secure deployment (mTLS + access control by role)",
        description="Prints the router's JSON config: tls/ listeners that require client certificates signed by the CA, "
        "and access-control rules that let each role of each fleet (certificate common name <role>.<fleet>) publish, "
        "subscribe, serve and ask only what the protocol gives it, in its own fleet. See docs/security.md.",
    )
    sc.add_argument("--ca", required=True, metavar="PEM", help="CA certificate (as the router will see the path)")
    sc.add_argument("--cert", required=True, metavar="PEM", help="the router's certificate")
    sc.add_argument("--key", required=True, metavar="PEM", help="the router's private key")
    sc.add_argument("--listen", action="append", metavar="ENDPOINT", help="tls/ endpoint, repeatable (default tls/0.0.0.0:7447)")
    sc.add_argument("--followers", type=int, default=32, metavar="N", help="certificates follower-1..N are known (default 32)")
    sc.add_argument(
        "--fleet",
        action="append",
        metavar="NAME",
        help="a fleet whose certificates (<role>.<fleet>) the router knows, repeatable (default: default)",
    )

    add_role_parsers(sub)
    for level in (sub, obs):  # the nested level's defaults are applied after its parent's
        for q in level.choices.values():
            q.set_defaults(_parser=q)  # `main` reports unknown arguments with this one's usage
    return p


def main(argv: list[str] | None = None) -> int:
    args, unknown = build_parser().parse_known_args(argv)
    if unknown:
        args._parser.error(f"unrecognized arguments: {' '.join(unknown)}")
    if args.command == "plan":
        if args.time_limit is not None and not args.time_limit > 0:
            print("formation plan: error: --time-limit must be > 0", file=sys.stderr)
            return 2
        from launcher import plan_cmd

        return plan_cmd.main(args)
    if args.command == "run":
        from launcher import run_cmd

        return run_cmd.main(args)
    if args.command == "obstacle":
        from launcher import obstacle_cmd

        return obstacle_cmd.main(args)
    if args.command == "secure-config":
        import json

        from protocol.security import router_config

        try:
            fleets = tuple(args.fleet or ["default"])
            cfg = router_config(args.listen or ["tls/0.0.0.0:7447"], args.ca, args.cert, args.key, args.followers, fleets)
        except ValueError as e:
            print(f"formation secure-config: error: {e}", file=sys.stderr)
            return 2
        print(json.dumps(cfg, indent=2))
        return 0
    if args.command == "health":
        from launcher import health_cmd

        return health_cmd.main(args)
    from launcher.roles import run_role

    return run_role(args)


if __name__ == "__main__":
    sys.exit(main())
