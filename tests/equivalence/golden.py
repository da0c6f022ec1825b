"""Golden records of the planners (tests/data/golden/): every edge prediction a plan asked for, with
its inputs and outcome, and the plan itself, for every scenario and both algorithms, planned with a
clockless deadline (no step of the search stops on the clock) and the scenario's RRT* seed.

`python -m tests.equivalence.golden [NAME ...]` records them anew from the code as it is: do that
only for a deliberate change of the planners' behaviour, and say so in the commit; `--plans`
records only the plans, beside the edge records (RRT*'s plans since its rewiring re-predicts a
rewired node's descendants: the edges recorded before stay the kernel's test). The record was
made at commit 0469354, before the compiled kernels (with the capture of that commit, which read
the numpy EdgePool), with the numpy oracle (tests/oracle) run on every edge alone for its back-off
halvings and, where the search's outcome was not bit for bit the controller's alone, its outcome.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from formation.kernels import edge as kernel
from formation.planning import Deadline, PlanResult, astar, prediction, rrtstar
from formation.planning import final_pass as final_pass
from formation.scenario import Scenario, loads

ROOT = Path(__file__).resolve().parents[2]
GOLDEN = ROOT / "tests" / "data" / "golden"
SCENARIOS = ("narrow_passage", "zigzag", "forest", "single_file", "no_path", "open_field", "crowd20")
ALGORITHMS = ("astar", "rrtstar")
MODES = ("allow_fast", "record", "snap", "cached")  # an edge's prediction options (EdgePool's)


def load_scenario(name: str) -> Scenario:
    path = ROOT / "scenarios" / f"{name}.toml"
    return loads(path.read_text(), str(path))


def plan(sc: Scenario, algorithm: str) -> PlanResult:
    """The scenario planned as the golden records were: its own options, a clockless deadline."""
    if algorithm == "astar":
        return astar.plan(sc.problem(), sc.planner.astar, Deadline())
    return rrtstar.plan(sc.problem(), sc.planner.rrtstar, Deadline())


@dataclass
class Capture:
    """What a plan predicted: one row per edge, in the order the edges were submitted."""

    rows: list[dict[str, Any]] = field(default_factory=list)
    paths: list[list[tuple[float, float, str, float]]] = field(default_factory=list)  # per final pass: (x, y, shape, scale)


@contextmanager
def capturing() -> Iterator[Capture]:
    """Record every edge the compiled kernel predicts (its options, inputs and outcome; a batch's
    edges in order) and the path of every final pass, while the block runs."""
    cap = Capture()
    predict, recorded, verify = kernel.predict, kernel.predict_recorded, final_pass.verify_path

    def row(x0: Any, b: Any, tau: Any, c0: Any, mode: dict[str, bool], pr: Any, out: tuple[Any, ...]) -> dict[str, Any]:
        code, info, x, c_o, steps, fast, n_states = out
        return {
            "x0": np.array(x0), "b": np.array(b), "tau": np.array(tau), "c_start": np.array(c0), **mode,
            "ok": code == kernel.OK, "reason": prediction.reason(code, info, pr), "x": np.array(x), "c_o": np.array(c_o),
            "steps": int(steps), "fast": bool(fast), "n_states": int(n_states),
        }  # fmt: skip

    def predict_rec(x0: Any, b: Any, tau: Any, c0: Any, beta: Any, allow_fast: bool, snap: bool, *rest: Any) -> None:
        predict(x0, b, tau, c0, beta, allow_fast, snap, *rest)
        code, info, xout, cout, steps, _halvings, fast = rest[4:11]
        mode = {"allow_fast": allow_fast, "record": False, "snap": snap, "cached": False}
        for e in range(x0.shape[0]):
            cap.rows.append(row(x0[e], b[e], tau[e], c0[e], mode, rest[3], (int(code[e]), info[e], xout[e], cout[e], steps[e], fast[e], 0)))

    def recorded_rec(x0: Any, b: Any, tau: Any, c0: Any, snap: bool, *rest: Any) -> Any:
        out = recorded(x0, b, tau, c0, snap, *rest)
        xout, cout, info = rest[4:7]
        mode = {"allow_fast": False, "record": True, "snap": snap, "cached": False}
        cap.rows.append(row(x0, b, tau, c0, mode, rest[3], (int(out[0]), info, xout, cout, out[1], False, len(out[4]))))
        return out

    def verify_rec(x0: Any, path: Any, goal: Any, m: Any, *args: Any, **kwargs: Any) -> Any:
        cap.paths.append([(float(nd.p[0]), float(nd.p[1]), nd.name, float(nd.scale)) for nd in path])
        return verify(x0, path, goal, m, *args, **kwargs)

    kernel.predict, kernel.predict_recorded = predict_rec, recorded_rec
    modules = [m for m in (final_pass, astar, rrtstar) if getattr(m, "verify_path", None) is verify]
    for m in modules:
        m.verify_path = verify_rec  # type: ignore[attr-defined]
    try:
        yield cap
    finally:
        kernel.predict, kernel.predict_recorded = predict, recorded
        for m in modules:
            m.verify_path = verify  # type: ignore[attr-defined]


def oracle_alone(sc: Scenario, rows: list[dict[str, Any]]) -> dict[str, np.ndarray]:
    """Each edge predicted again alone by the numpy oracle with its recorded options, without a cache:
    the controller's own answer to that request. Returns its back-off halvings for every edge, and,
    for the edges where its outcome is not bit for bit the search's (a cache hit is a stored outcome
    translated, its key rounded to 1e-9 m, and of a failed edge it keeps the end's clearances; a
    batched step sums in another order than a step alone), its outcome ("alone_*")."""
    from tests.oracle import oracle_model
    from tests.oracle.prediction import EdgeRequest, simulate_edges

    model = oracle_model(sc.model)
    halvings = np.zeros(len(rows), dtype=np.int64)
    differ: list[tuple[int, Any]] = []
    for k, r in enumerate(rows):
        o = simulate_edges(
            [EdgeRequest(r["x0"], r["b"], r["tau"], r["c_start"])], model, record=r["record"], allow_fast=r["allow_fast"], snap=r["snap"]
        )[0]
        halvings[k] = o.halvings
        same = (
            o.ok == r["ok"]
            and o.reason == r["reason"]
            and o.steps == r["steps"]
            and len(o.states) == r["n_states"]
            and np.array_equal(o.x, r["x"])
            and np.array_equal(o.c_o, r["c_o"])
        )
        if not same:
            differ.append((k, o))
    n = rows[0]["x0"].shape[0] if rows else 1
    return {
        "halvings": halvings,
        "alone_index": np.array([k for k, _ in differ], dtype=np.int64),
        "alone_ok": np.array([o.ok for _, o in differ], dtype=bool),
        "alone_reason": np.array([o.reason for _, o in differ], dtype=str),
        "alone_steps": np.array([o.steps for _, o in differ], dtype=np.int64),
        "alone_n_states": np.array([len(o.states) for _, o in differ], dtype=np.int64),
        "alone_x": np.array([o.x for _, o in differ], dtype=float).reshape(-1, n, 2),
        "alone_c_o": np.array([o.c_o for _, o in differ], dtype=float).reshape(-1, n),
    }


def plan_arrays(result: PlanResult, n: int) -> dict[str, np.ndarray]:
    """A plan as arrays: status, message, waypoints, cost, stats, tree."""
    wps = result.waypoints
    return {
        "status": np.array(result.status),
        "message": np.array(result.message),
        "wp_leader": np.array([w.leader for w in wps], dtype=float).reshape(-1, 2),
        "wp_formation": np.array([w.formation for w in wps], dtype=str),
        "wp_scale": np.array([w.scale for w in wps], dtype=float),
        "wp_offsets": np.array([w.offsets for w in wps], dtype=float).reshape(-1, n, 2),
        "wp_followers": np.array([w.followers for w in wps], dtype=float).reshape(-1, n - 1, 2),
        "cost": np.array([result.cost.total, result.cost.length, result.cost.formation, result.cost.obstacle], dtype=float),
        "switches": np.array(result.cost.switches),
        "stats": np.array([result.stats.nodes_expanded, result.stats.edges_evaluated, result.stats.fast_edges, result.stats.iterations]),
        "tree": np.array([[a, b] for a, b, _ in result.tree], dtype=float).reshape(-1, 2, 2),
        "tree_formation": np.array([f for _, _, f in result.tree], dtype=str),
    }


def record(name: str, algorithm: str) -> dict[str, np.ndarray]:
    """The golden record of one scenario and algorithm, as arrays (see `save`)."""
    sc = load_scenario(name)
    with capturing() as cap:
        result = plan(sc, algorithm)
    rows = cap.rows
    n = sc.n
    arrays: dict[str, np.ndarray] = {
        "n": np.array(n),
        **oracle_alone(sc, rows),
        **plan_arrays(result, n),
        "path_call": np.array([i for i, p in enumerate(cap.paths) for _ in p], dtype=np.int64),
        "path_p": np.array([(x, y) for p in cap.paths for x, y, _, _ in p], dtype=float).reshape(-1, 2),
        "path_formation": np.array([f for p in cap.paths for _, _, f, _ in p], dtype=str),
        "path_scale": np.array([s for p in cap.paths for _, _, _, s in p], dtype=float),
    }
    for key in ("x0", "tau", "x"):
        arrays[key] = np.array([r[key] for r in rows], dtype=float).reshape(-1, n, 2)
    for key in ("c_start", "c_o"):
        arrays[key] = np.array([r[key] for r in rows], dtype=float).reshape(-1, n)
    arrays["b"] = np.array([r["b"] for r in rows], dtype=float).reshape(-1, 2)
    for key in ("steps", "n_states"):
        arrays[key] = np.array([r[key] for r in rows], dtype=np.int64)
    for key in ("ok", "fast", *MODES):
        arrays[key] = np.array([r[key] for r in rows], dtype=bool)
    arrays["reason"] = np.array([r["reason"] for r in rows], dtype=str)
    return arrays


def path_of(name: str, algorithm: str, plan_only: bool = False) -> Path:
    return GOLDEN / f"{name}-{algorithm}{'-plan' if plan_only else ''}.npz"


def save(name: str, algorithm: str, arrays: dict[str, np.ndarray], plan_only: bool = False) -> Path:
    GOLDEN.mkdir(parents=True, exist_ok=True)
    p = path_of(name, algorithm, plan_only)
    np.savez_compressed(p, **arrays)  # type: ignore[arg-type]
    return p


def load(name: str, algorithm: str) -> dict[str, np.ndarray]:
    with np.load(path_of(name, algorithm), allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def load_plan(name: str, algorithm: str) -> dict[str, np.ndarray]:
    """The plan a scenario's search should give: recorded again (`--plans`) where a deliberate
    change of the planner's behaviour changed it (RRT*'s rewiring: PLAN_RECORDS), else the record's."""
    p = path_of(name, algorithm, plan_only=True)
    if not p.exists():
        return load(name, algorithm)
    with np.load(p, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("names", nargs="*", help=f"scenarios (default: all of {', '.join(SCENARIOS)})")
    ap.add_argument("--algorithm", choices=ALGORITHMS, action="append", help="only this algorithm (repeatable)")
    ap.add_argument("--plans", action="store_true", help="record the plans only, beside the edge records (NAME-ALGORITHM-plan.npz)")
    args = ap.parse_args(argv)
    for name in args.names or SCENARIOS:
        for algorithm in args.algorithm or ALGORITHMS:
            t0 = time.perf_counter()
            if args.plans:
                sc = load_scenario(name)
                p = save(name, algorithm, {"n": np.array(sc.n), **plan_arrays(plan(sc, algorithm), sc.n)}, plan_only=True)
                print(f"{name:15s} {algorithm:8s} plan  {p.stat().st_size / 1e6:6.2f} MB  {time.perf_counter() - t0:6.1f} s", flush=True)
                continue
            arrays = record(name, algorithm)
            p = save(name, algorithm, arrays)
            print(
                f"{name:15s} {algorithm:8s} {arrays['status']!s:9s} {len(arrays['ok']):6d} edges"
                f" ({len(arrays['alone_index'])} end otherwise alone)  {p.stat().st_size / 1e6:6.2f} MB  {time.perf_counter() - t0:6.1f} s",
                flush=True,
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
