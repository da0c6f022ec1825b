"""Figures for the docs that show a behaviour rather than a plan: `python -m bench.figures [--out DIR]`.

close-in.png: a follower outside the team, in a pocket that opens away from the team, closing in
with `formation.mission.CloseIn` (out of the pocket and round, the other way than a lost robot
standing north of it) beside the same robot heading straight at the team (held at the pocket's back wall). Both run
the core's own commands in a pure loop (the team stands), as tests/unit/test_mission.py does.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np

from bench.run import ROOT, load
from formation.control import Model
from formation.geometry import Box, World
from formation.mission import CloseIn, safe_command
from launcher.figure import close_in_figure

STRAY, LOST = 3, 4


def pocket_world(model: Model) -> Model:
    """A 30 x 20 m world with a pocket open to the west (its back wall at x = 10) and a wall beyond."""
    boxes = (
        Box("back", (10.0, 10.0, 1.0), (1.0, 7.0, 2.0)),
        Box("north", (7.75, 13.0, 1.0), (5.5, 1.0, 2.0)),
        Box("south", (7.75, 7.0, 1.0), (5.5, 1.0, 2.0)),
        Box("wall", (15.0, 16.0, 1.0), (1.0, 8.0, 2.0)),
    )
    return dataclasses.replace(model, world=World(((0.0, 0.0), (30.0, 20.0)), boxes, model.world.robot))


def drive(x: np.ndarray, command: Callable[[np.ndarray], np.ndarray], dt: float = 0.02, ticks: int = 6000) -> np.ndarray:
    """Move robot STRAY alone with command(x) until it stops; its track (T, 2)."""
    x = x.copy()
    track = [x[STRAY].copy()]
    for _ in range(ticks):
        u = command(x)
        if float(np.linalg.norm(u)) < 1e-9:
            break
        x[STRAY] = x[STRAY] + u * dt
        track.append(x[STRAY].copy())
    return np.array(track)


def close_in(out: Path) -> tuple[Path, np.ndarray, np.ndarray, np.ndarray, tuple[int, ...]]:
    """Draw close-in.png into out; returns it with the routed and the straight track, the robots
    and the team."""
    sc = load("narrow_passage")
    model = pocket_world(sc.model)
    x = np.array((22.0, 10.0)) + 1.5 * np.stack([np.cos(np.arange(sc.n)), np.sin(np.arange(sc.n))], axis=1)
    x[STRAY], x[LOST] = (8.0, 10.0), (7.5, 14.3)
    team = tuple(i for i in range(sc.n) if i not in (STRAY, LOST))
    closing = CloseIn(STRAY)
    routed = drive(x, lambda y: closing.command(y, team, model, 0.02))
    first = CloseIn(STRAY)
    first.command(x, team, model, 0.02)

    def straight(y: np.ndarray) -> np.ndarray:
        d = y[0] - y[STRAY]
        return safe_command(STRAY, model.control.v_max * d / np.linalg.norm(d), y, model, 0.02)

    path = out / "close-in.png"
    held = drive(x, straight)
    close_in_figure(
        model.world,
        x,
        team,
        [("closing in along its route (CloseIn)", routed, "#1f77b4"), ("straight at the team: held", held, "#d62728")],
        first.route,
        path,
        "A follower back outside the team closes in: out of the pocket and round (a lost robot, light, stands in the other way)",
    )
    return path, routed, held, x, team


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.figures", description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "img", help="folder (default docs/img)")
    args = ap.parse_args(argv)
    print(f"wrote {close_in(args.out)[0]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
