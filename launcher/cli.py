"""Entry point of the `formation` command."""

from __future__ import annotations

import argparse
import sys


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="formation", description="Safe formation navigation of robot teams through clutter.")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    pl = sub.add_parser("plan", help="plan a scenario offline; print a summary, write a PNG and a Rerun recording")
    pl.add_argument("scenario", help="scenario TOML file (see scenarios/)")
    pl.add_argument("--algorithm", choices=["astar", "rrtstar"], help="planner (default: the scenario's)")
    pl.add_argument("--seed", type=int, help="RRT* seed (default: the scenario's)")
    pl.add_argument("--time-limit", type=float, metavar="S", help="planning time limit in seconds (default: the scenario's)")
    pl.add_argument("--png", metavar="FILE", help="figure path (default: OUT/<scenario>-<algorithm>.png)")
    pl.add_argument("--rrd", metavar="FILE", help="Rerun recording path (default: OUT/<scenario>-<algorithm>.rrd)")
    pl.add_argument("--out", default="runs", metavar="DIR", help="folder for default output paths (default: runs)")
    pl.add_argument("--no-files", action="store_true", help="print the summary only")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.command == "plan":
        if args.time_limit is not None and not args.time_limit > 0:
            print("error: --time-limit must be > 0", file=sys.stderr)
            return 2
        from launcher import plan_cmd

        return plan_cmd.main(args)
    return 2


if __name__ == "__main__":
    sys.exit(main())
