"""Every edge the planners predicted before the compiled kernels (tests/data/golden), predicted again
by the kernel from its recorded inputs, comes out as the numpy controller answered it.

The reference of an edge is the numpy controller's answer to it alone (the search's own outcome,
or, where a cache hit or a batched step made that differ in the last bits, the oracle's outcome
alone, recorded beside it). Equal means: the same success or failure and the same words of its
reason, the same step count and back-off halvings; the end state and (of a success) its
clearances within 1e-9 m, and g_f and g_o within 1e-9 relative. An edge that differs must have had
a threshold test within 1e-9 of flipping (the kernel's margin): such edges are listed as warnings.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from formation.params import Weights
from formation.planning.prediction import EdgeRequest, predict, simulate_edges
from formation.shapes import rms_radius
from tests.equivalence import golden
from tests.oracle.costs import edge_costs

TOL_M = 1e-9
TOL_REL = 1e-9
CASES = [(s, a) for s in golden.SCENARIOS for a in golden.ALGORITHMS]


def reference(g: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Each edge's outcome of the controller alone: the record, with the oracle's where it differs."""
    ref = {k: g[k].copy() for k in ("ok", "reason", "steps", "n_states", "x", "c_o")}
    for q, k in enumerate(g["alone_index"].tolist()):
        for key in ref:
            ref[key][k] = g[f"alone_{key}"][q]
    return ref


def close(a: np.ndarray, b: np.ndarray, tol: float) -> bool:
    """Equal within tol, infinities (no obstacle near) equal to each other."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    same_inf = np.isinf(a) & np.isinf(b) & (np.sign(a) == np.sign(b))
    return bool(np.all(same_inf | (np.abs(np.where(same_inf, 0.0, a - b)) <= tol)))


@pytest.mark.parametrize(("name", "algorithm"), CASES)
def test_every_recorded_edge_comes_out_of_the_kernel_as_the_numpy_controller_answered_it(name, algorithm):
    g = golden.load(name, algorithm)
    m = len(g["ok"])
    if m == 0:
        assert str(g["status"]) == "no_path"  # the start and goal checks answer without an edge
        return
    sc = golden.load_scenario(name)
    model = sc.model
    ref = reference(g)
    beta = np.array([rms_radius(t) for t in g["tau"]])
    got: dict[int, tuple] = {}
    for allow_fast in (True, False):
        for snap in (True, False):
            sel = np.nonzero(~g["record"] & (g["allow_fast"] == allow_fast) & (g["snap"] == snap))[0]
            if sel.size:
                out = predict(
                    model, g["x0"][sel], g["b"][sel], g["tau"][sel], g["c_start"][sel], beta[sel], allow_fast=allow_fast, snap=snap
                )
                for q, k in enumerate(sel.tolist()):
                    o = out.outcome(q, model)
                    got[k] = (o, 0, out.g[q])
            sel = np.nonzero(g["record"] & (g["snap"] == snap))[0]
            if sel.size and not allow_fast:
                reqs = [EdgeRequest(g["x0"][k], g["b"][k], g["tau"][k], g["c_start"][k]) for k in sel.tolist()]
                for k, o in zip(sel.tolist(), simulate_edges(reqs, model, record=True, allow_fast=False, snap=snap), strict=True):
                    got[k] = (o, len(o.states), None)
    assert sorted(got) == list(range(m))
    ok = np.nonzero(ref["ok"])[0].tolist()
    want_g = dict(
        zip(
            ok,
            edge_costs(
                [1.0] * len(ok),
                [ref["x"][k] for k in ok],
                [g["tau"][k] for k in ok],
                beta[ok].tolist(),
                [ref["c_o"][k] for k in ok],
                [g["c_start"][k] for k in ok],
                model.safety.o_s,
                [False] * len(ok),
                Weights(),
            ),
            strict=True,
        )
    )
    bitwise, differ, unexplained = 0, [], []
    for k in range(m):
        o, n_states, gk = got[k]
        why = []
        if o.ok != bool(ref["ok"][k]) or o.reason != str(ref["reason"][k]):
            why.append(f"outcome {o.ok} {o.reason!r} against {bool(ref['ok'][k])} {str(ref['reason'][k])!r}")
        if o.steps != int(ref["steps"][k]) or o.halvings != int(g["halvings"][k]):
            why.append(f"steps/halvings {o.steps}/{o.halvings} against {int(ref['steps'][k])}/{int(g['halvings'][k])}")
        if g["record"][k] and n_states != int(ref["n_states"][k]):
            why.append(f"{n_states} recorded states against {int(ref['n_states'][k])}")
        if not close(o.x, ref["x"][k], TOL_M):
            why.append(f"end state {float(np.max(np.abs(o.x - ref['x'][k]))):.1e} m away")
        if o.ok and ref["ok"][k] and not close(o.c_o, ref["c_o"][k], TOL_M):
            why.append("clearances differ")
        if gk is not None and o.ok and ref["ok"][k]:
            e = want_g[k]
            for got_v, want_v, term in ((gk[0], e.formation, "g_f"), (gk[1], e.obstacle, "g_o")):
                if abs(got_v - want_v) > TOL_REL * max(abs(want_v), 1e-3):
                    why.append(f"{term} {got_v!r} against {want_v!r}")
        if not why:
            same = np.array_equal(o.x, ref["x"][k]) and (not o.ok or np.array_equal(o.c_o, ref["c_o"][k]))
            bitwise += int(same)
            continue
        (differ if o.margin < TOL_M else unexplained).append(f"edge {k}: {'; '.join(why)} (margin {o.margin:.1e})")
    for line in differ:
        warnings.warn(f"{name} {algorithm}: a threshold test within 1e-9 of flipping: {line}", stacklevel=1)
    print(f"{name} {algorithm}: {m} edges, {bitwise} bit for bit, {m - bitwise - len(differ)} within the tolerances, {len(differ)} listed")
    assert not unexplained, "\n".join(unexplained[:20])
