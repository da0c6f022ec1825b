"""`formation plan SCENARIO`: plan offline, print a readable summary, write the figure and the recording.
`formation plan --request FILE` does the same for a plan request the planner service kept (a request
it answered without a plan, `formation planner --keep-failed DIR`), to see offline why it failed."""

from __future__ import annotations

import dataclasses
import itertools
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TextIO

from formation.params import SEED_MAX
from formation.planning import Deadline, PlanResult, Problem, Progress, astar, rrtstar
from formation.planning.astar import AStarOptions
from formation.planning.rrtstar import RRTStarOptions
from formation.planning.summary import margins, path_length, stretches, switch_text
from formation.scenario import Scenario, ScenarioError, loads
from launcher.tool import check_writable, unmake
from protocol.exits import EXIT_BAD_INPUT, EXIT_FAIL, EXIT_OK

EXIT_NO_PATH = EXIT_FAIL  # a plan's own word for it


def read_input(path: str) -> bytes:
    """The bytes of an input file; ScenarioError (naming the file) when it cannot be read."""
    try:
        return Path(path).read_bytes()
    except FileNotFoundError:
        raise ScenarioError(path, "", "no such file") from None
    except OSError as e:
        raise ScenarioError(path, "", f"cannot read it: {e}") from None


def load_scenario(path: str) -> Scenario:
    """Read and parse a scenario file; ScenarioError (naming the file) when it cannot be used."""
    try:
        text = read_input(path).decode("utf-8")
    except UnicodeDecodeError as e:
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


@dataclass(frozen=True)
class Job:
    """One offline planning job: from a scenario, or from a kept plan request."""

    name: str
    description: str
    problem: Problem
    options: AStarOptions | RRTStarOptions
    time_limit_s: float

    @property
    def algorithm(self) -> str:
        return "astar" if isinstance(self.options, AStarOptions) else "rrtstar"

    @staticmethod
    def of_scenario(sc: Scenario, algorithm: str, seed: int | None = None, time_limit_s: float | None = None) -> Job:
        opts: AStarOptions | RRTStarOptions = sc.planner.astar
        if algorithm == "rrtstar":
            opts = sc.planner.rrtstar if seed is None else dataclasses.replace(sc.planner.rrtstar, seed=seed)  # it carries planner.seed
        return Job(sc.name, sc.description, sc.problem(), opts, time_limit_s or sc.planner.time_limit_s)

    @staticmethod
    def of_request(path: str, seed: int | None = None, time_limit_s: float | None = None) -> Job:
        """The job of a PlanRequest file (msgpack, as the planner received it); ScenarioError (naming
        the file and the reason) when it cannot be read or is not a usable request."""
        from protocol.codec import decode_as
        from protocol.convert import RequestError, problem_from_request
        from protocol.messages import DecodeError, PlanRequest

        data = read_input(path)
        try:
            req = decode_as(data, PlanRequest)
            problem, opts = problem_from_request(req)
        except DecodeError as e:
            raise ScenarioError(path, "", f"not a plan request: {e}") from None
        except RequestError as e:
            raise ScenarioError(path, "", f"not a usable plan request: {e}") from None
        if seed is not None and isinstance(opts, RRTStarOptions):
            opts = dataclasses.replace(opts, seed=seed)
        n = len(problem.library[0].offsets) if problem.library else 0
        desc = f"a kept plan request: N = {n}, from ({problem.start[0]:.2f}, {problem.start[1]:.2f}) as {problem.start_formation}"
        return Job(req.request_id or Path(path).stem, desc, problem, opts, time_limit_s or req.time_limit_s)


def load_kernels(err: TextIO) -> None:
    """Load the compiled kernels before the plan's time limit starts; say so when they must be
    compiled first (the first run after an install or an edit of formation/kernels)."""
    from formation.kernels import _cache
    from formation.warmup import warm

    if not _cache.is_warm():
        err.write("formation plan: compiling the planning kernels for this version (once; about a minute on 2 cores)...\n")
        err.flush()
    warm()


def run_planner(job: Job, progress: ProgressLine | None) -> PlanResult:
    deadline = Deadline(job.time_limit_s, time.monotonic)
    if isinstance(job.options, AStarOptions):
        return astar.plan(job.problem, job.options, deadline, progress)
    return rrtstar.plan(job.problem, job.options, deadline, progress)


def summary_text(job: Job, r: PlanResult) -> str:
    """The human-readable report (also stored in the recording)."""
    lines = [f"{job.name}: {job.description}" if job.description else job.name]
    st = r.stats
    res = ""
    if isinstance(job.options, AStarOptions):
        o, min_scale = job.options, job.problem.min_scale
        # A* shrinks shapes only with scale levels (planner.scales): say so where min_scale asks for it
        unused = f"; scale 1 only: planner.scales = 1 leaves min_scale {min_scale:g} to RRT*" if min_scale < 1 and o.scales == 1 else ""
        res = f" (resolution {o.resolution} m{unused})"
    lines.append(f"planner     {r.algorithm}{res}")
    if not r.ok:
        lines.append(f"status      {r.status}: {r.message}")
        lines.append(f"plan time   {st.time_s:.2f} s, {st.nodes_expanded:,} nodes, {st.edges_evaluated:,} edges evaluated")
        return "\n".join(lines)
    end = r.waypoints[-1].leader
    goal = job.problem.goal
    lines.append(f"status      ok: the leader reaches ({end[0]:.2f}, {end[1]:.2f}); goal ({goal[0]:.2f}, {goal[1]:.2f})")
    first = f", first solution after {st.first_solution_s:.2f} s" if st.first_solution_s is not None and r.algorithm == "rrtstar" else ""
    lines.append(
        f"plan time   {st.time_s:.2f} s{first}; {st.nodes_expanded:,} nodes, {st.edges_evaluated:,} edges evaluated"
        f" ({st.fast_edges:,} in closed form or reused)"
    )
    segs = stretches(r.waypoints)
    lines.append(f"path        {path_length(r.waypoints):.2f} m, {len(r.waypoints)} waypoints, {len(segs) - 1} switch(es)")
    w = job.problem.weights
    c = r.cost
    lines.append(
        f"cost        total {c.total:.2f} = length {c.length:.2f} + {w.formation}*g_f {c.formation:.3f}"
        f" + {w.obstacle}*g_o {c.obstacle:.2f} + {w.switch}*{c.switches} switch(es)"
    )
    lines.append("            (g_f and g_o add up per edge: compare totals of one planner at one resolution, not A* with RRT*)")
    lines.append("stretches")
    for s in segs:
        lines.append(
            f"  {s.formation:<10} x{s.scale:.2f}  ({s.start[0]:6.2f}, {s.start[1]:6.2f})"
            f" -> ({s.end[0]:6.2f}, {s.end[1]:6.2f})  {s.length:6.2f} m"
        )
    for a, b in itertools.pairwise(segs):
        lines.append(f"switch      {switch_text(a, b)}")
    model = job.problem.model
    m = margins(r.waypoints, model)
    lines.append(
        f"margins     min clearance {m.min_clearance:.3f} m (agent {m.min_clearance_agent}), min pair distance"
        f" {m.min_pair_distance:.3f} m (safety {model.pair_min:.3f} m)"
    )
    return "\n".join(lines)


def main(args: object, out: TextIO = sys.stdout, err: TextIO = sys.stderr) -> int:
    a = args  # argparse.Namespace
    scenario, request = a.scenario, a.request  # type: ignore[attr-defined]
    if (scenario is None) == (request is None):
        err.write("formation plan: error: give a scenario file or --request FILE (one of the two)\n")
        return EXIT_BAD_INPUT
    if a.seed is not None and not 0 <= a.seed <= SEED_MAX:  # type: ignore[attr-defined]
        err.write(f"formation plan: error: --seed must be in 0..{SEED_MAX} (as plan requests carry it), got {a.seed}\n")  # type: ignore[attr-defined]
        return EXIT_BAD_INPUT
    if request is not None and a.algorithm:  # type: ignore[attr-defined]
        err.write("formation plan: error: --algorithm does not go with --request: the request names its planner\n")
        return EXIT_BAD_INPUT
    try:
        if request is not None:
            job = Job.of_request(request, a.seed, a.time_limit)  # type: ignore[attr-defined]
        else:
            sc = load_scenario(scenario)
            job = Job.of_scenario(sc, a.algorithm or sc.planner.algorithm, a.seed, a.time_limit)  # type: ignore[attr-defined]
    except ScenarioError as e:
        err.write(f"formation plan: error: {e}\n")
        return EXIT_BAD_INPUT
    algorithm = job.algorithm
    if a.seed is not None and algorithm == "astar":  # type: ignore[attr-defined]
        err.write("formation plan: note: --seed has no effect on A* (it is deterministic); it seeds RRT* (--algorithm rrtstar)\n")
    stem = f"{job.name}-{algorithm}"
    outdir = Path(a.out)  # type: ignore[attr-defined]
    png = Path(a.png) if a.png else outdir / f"{stem}.png"  # type: ignore[attr-defined]
    rrd = Path(a.rrd) if a.rrd else outdir / f"{stem}.rrd"  # type: ignore[attr-defined]
    if a.no_files and (a.png or a.rrd):  # type: ignore[attr-defined]
        err.write("formation plan: error: --no-files does not go with --png or --rrd\n")
        return EXIT_BAD_INPUT
    if not a.no_files:  # type: ignore[attr-defined]
        made: list[Path] = []
        try:  # before planning: a path that cannot be written must not cost the plan
            check_writable(png, "--png" if a.png else "--out", made)  # type: ignore[attr-defined]
            check_writable(rrd, "--rrd" if a.rrd else "--out", made)  # type: ignore[attr-defined]
        except ValueError as e:
            unmake(made)
            err.write(f"formation plan: error: {e}\n")
            return EXIT_BAD_INPUT
    load_kernels(err)
    progress = ProgressLine(err)
    result = run_planner(job, progress)
    progress.done()
    text = summary_text(job, result)
    out.write(text + "\n")
    written = []
    if not a.no_files:  # type: ignore[attr-defined]
        from launcher.figure import plan_figure
        from protocol.recording import open_recording
        from world_sim.recording import log_plan, log_world, plan_blueprint

        status = "ok" if result.ok else result.status
        title = f"{job.name} - {algorithm} - {status}" + (f" - cost {result.cost.total:.2f}" if result.ok else "")
        model = job.problem.model
        plan_figure(result, job.problem, png, title)
        written.append(str(png))
        rec, _ = open_recording(rrd, blueprint=plan_blueprint())
        log_world(rec, model.world)
        log_plan(rec, result, model, summary="```\n" + text + "\n```")
        rec.flush()
        rec.disconnect()  # the file's footer is written now, not whenever the stream is collected
        written.append(str(rrd))
        out.write(f"wrote       {', '.join(written)}\n")
    if not result.ok:
        return EXIT_NO_PATH
    return EXIT_OK
