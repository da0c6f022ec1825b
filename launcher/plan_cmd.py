"""`formation plan SCENARIO`: plan offline, print a readable summary, write the figure and the recording."""

from __future__ import annotations

import dataclasses
import itertools
import sys
import time
from pathlib import Path
from typing import TextIO

from formation.planning import Deadline, PlanResult, Progress, astar, rrtstar
from formation.planning.summary import margins, path_length, stretches
from formation.scenario import Scenario, ScenarioError, loads

EXIT_OK, EXIT_NO_PATH, EXIT_BAD_INPUT = 0, 1, 2


def load_scenario(path: str) -> Scenario:
    """Read and parse a scenario file; ScenarioError (naming the file) when it cannot be used."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ScenarioError(path, "", "no such file") from None
    except (OSError, UnicodeDecodeError) as e:
        raise ScenarioError(path, "", f"cannot read it: {e}") from None
    return loads(text, path)


class ProgressLine:
    """Throttled progress on stderr: a rewritten line on a terminal, a line every few seconds otherwise."""

    def __init__(self, stream: TextIO, min_interval_s: float = 0.5) -> None:
        self.stream = stream
        self.tty = stream.isatty()
        self.min_interval_s = min_interval_s if self.tty else 3.0
        self._last = time.monotonic()
        self._shown = False

    def __call__(self, p: Progress) -> None:
        now = time.monotonic()
        if now - self._last < self.min_interval_s:
            return
        self._last = now
        best = f", best cost {p.best_cost:.2f}" if p.best_cost is not None else ""
        msg = f"planning ({p.algorithm}): {p.nodes:,} nodes, {p.edges:,} edges evaluated{best}, {p.elapsed_s:.1f} s"
        if self.tty:
            self.stream.write("\r" + msg.ljust(90))
        else:
            self.stream.write(msg + "\n")
        self.stream.flush()
        self._shown = True

    def done(self) -> None:
        if self._shown and self.tty:
            self.stream.write("\r" + " " * 90 + "\r")
            self.stream.flush()


def run_planner(sc: Scenario, algorithm: str, seed: int | None, time_limit_s: float | None, progress: ProgressLine | None) -> PlanResult:
    deadline = Deadline(time_limit_s or sc.planner.time_limit_s, time.monotonic)
    if algorithm == "astar":
        return astar.plan(sc.problem(), sc.planner.astar, deadline, progress)
    opts = sc.planner.rrtstar
    opts = dataclasses.replace(opts, seed=sc.planner.seed if seed is None else seed)
    return rrtstar.plan(sc.problem(), opts, deadline, progress)


def summary_text(sc: Scenario, r: PlanResult) -> str:
    """The human-readable report (also stored in the recording)."""
    lines = [f"{sc.name}: {sc.description}" if sc.description else sc.name]
    st = r.stats
    lines.append(f"planner     {r.algorithm}" + (f" (resolution {sc.planner.astar.resolution} m)" if r.algorithm == "astar" else ""))
    if not r.ok:
        lines.append(f"status      {r.status}: {r.message}")
        lines.append(f"plan time   {st.time_s:.2f} s, {st.nodes_expanded:,} nodes, {st.edges_evaluated:,} edges evaluated")
        return "\n".join(lines)
    end = r.waypoints[-1].leader
    lines.append(f"status      ok: the leader reaches ({end[0]:.2f}, {end[1]:.2f}); goal ({sc.goal[0]:.2f}, {sc.goal[1]:.2f})")
    first = f", first solution after {st.first_solution_s:.2f} s" if st.first_solution_s is not None and r.algorithm == "rrtstar" else ""
    lines.append(
        f"plan time   {st.time_s:.2f} s{first}; {st.nodes_expanded:,} nodes, {st.edges_evaluated:,} edges evaluated"
        f" ({st.fast_edges:,} in closed form or reused)"
    )
    segs = stretches(r.waypoints)
    lines.append(f"path        {path_length(r.waypoints):.2f} m, {len(r.waypoints)} waypoints, {len(segs) - 1} switch(es)")
    w = sc.weights
    c = r.cost
    lines.append(
        f"cost        total {c.total:.2f} = length {c.length:.2f} + {w.formation}*g_f {c.formation:.3f}"
        f" + {w.obstacle}*g_o {c.obstacle:.2f} + {w.switch}*{c.switches} switch(es)"
    )
    lines.append("stretches")
    for s in segs:
        lines.append(
            f"  {s.formation:<10} x{s.scale:.2f}  ({s.start[0]:6.2f}, {s.start[1]:6.2f})"
            f" -> ({s.end[0]:6.2f}, {s.end[1]:6.2f})  {s.length:6.2f} m"
        )
    for a, b in itertools.pairwise(segs):
        lines.append(f"switch      {a.formation} x{a.scale:.2f} -> {b.formation} x{b.scale:.2f} at ({b.start[0]:.2f}, {b.start[1]:.2f})")
    m = margins(r.waypoints, sc.model)
    lines.append(
        f"margins     min clearance {m.min_clearance:.3f} m (agent {m.min_clearance_agent}), min pair distance"
        f" {m.min_pair_distance:.3f} m (safety {sc.model.pair_min:.3f} m)"
    )
    return "\n".join(lines)


def main(args: object, out: TextIO = sys.stdout, err: TextIO = sys.stderr) -> int:
    a = args  # argparse.Namespace
    try:
        sc = load_scenario(a.scenario)  # type: ignore[attr-defined]
    except ScenarioError as e:
        err.write(f"error: {e}\n")
        return EXIT_BAD_INPUT
    algorithm = a.algorithm or sc.planner.algorithm  # type: ignore[attr-defined]
    progress = ProgressLine(err)
    result = run_planner(sc, algorithm, a.seed, a.time_limit, progress)  # type: ignore[attr-defined]
    progress.done()
    text = summary_text(sc, result)
    out.write(text + "\n")
    stem = f"{sc.name}-{algorithm}"
    outdir = Path(a.out)  # type: ignore[attr-defined]
    png = Path(a.png) if a.png else outdir / f"{stem}.png"  # type: ignore[attr-defined]
    rrd = Path(a.rrd) if a.rrd else outdir / f"{stem}.rrd"  # type: ignore[attr-defined]
    written = []
    if not a.no_files:  # type: ignore[attr-defined]
        from launcher.figure import plan_figure
        from world_sim.recording import log_plan, log_world, open_recording, plan_blueprint

        status = "ok" if result.ok else result.status
        title = f"{sc.name} - {algorithm} - {status}" + (f" - cost {result.cost.total:.2f}" if result.ok else "")
        plan_figure(result, sc.model, png, title, sc.start, sc.goal)
        written.append(str(png))
        rec = open_recording(rrd, blueprint=plan_blueprint())
        log_world(rec, sc.world)
        log_plan(rec, result, sc.model, summary="```\n" + text + "\n```")
        rec.flush()
        written.append(str(rrd))
        out.write(f"wrote       {', '.join(written)}\n")
    if not result.ok:
        return EXIT_NO_PATH
    return EXIT_OK
