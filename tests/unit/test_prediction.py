import itertools

import numpy as np
import pytest

from formation.control import Model
from formation.geometry import Box, World
from formation.kernels import edge as kernel
from formation.params import Safety
from formation.planning.prediction import EdgeRequest, assign_slots, predict, reason, simulate_edge, simulate_edges
from formation.shapes import make

FREE = Model(World(((0, 0), (60, 60)), ()))


def test_closed_form_translation_agrees_with_the_full_controller_in_free_space():
    tau = make("circle", 6, 1.2).offsets
    x0 = np.array([20.0, 20.0]) + tau
    b = np.array([20.7, 20.4])
    fast = simulate_edge(x0, b, tau, FREE)
    full = simulate_edge(x0, b, tau, FREE, allow_fast=False, record=True)
    assert fast.fast and fast.ok and full.ok
    assert np.abs(fast.x - full.x).max() <= FREE.control.settle_tol


def test_the_closed_form_past_an_obstacle_agrees_with_the_controller_and_its_sweep_is_sound():
    # Near an obstacle the closed form needs every robot's whole segment (measured at points 0.2 m
    # apart) clear of the barrier band, not only both ends with half the edge to spare; each edge it
    # takes that way must come out of the full controller at the same place, never feeling the
    # obstacle, and the sweep must never call free a segment that a dense measurement finds inside.
    world = World(((0, 0), (40, 40)), (Box("a", (20, 20, 1), (3, 3, 2), 0.4), Box("b", (14, 26, 1), (2, 4, 2))))
    model = Model(world)
    tau = make("grid", 9, 1.5).offsets
    need = model.clear.c_c + model.control.settle_tol
    rng = np.random.default_rng(8)
    taken = 0
    for _ in range(400):
        a = rng.uniform(10, 28, 2)
        b = a + rng.choice([-1.0, 0.0, 1.0], 2)
        x0 = a + tau
        c0 = world.clearance(x0)
        if c0.min() <= need or not np.any(b != a):
            continue
        length = float(np.linalg.norm(b - a))
        obs, poly, _ = world.kernel_arrays
        swept = bool(kernel.swept_free(a[0], a[1], b[0] - a[0], b[1] - a[1], tau, length, need, obs, poly, np.full(1, np.inf)))
        dense = a + tau[None] + np.linspace(0, 1, 201)[:, None, None] * (b - a)
        assert not swept or world.clearance(dense.reshape(-1, 2)).min() > need
        ends_only = min(c0.min(), world.clearance(b + tau).min()) > need + 0.5 * length
        if not swept or ends_only:
            continue
        taken += 1
        fast = simulate_edge(x0, b, tau, model, c_start=c0)
        full = simulate_edge(x0, b, tau, model, c_start=c0, allow_fast=False, record=True)
        assert fast.fast and fast.ok and full.ok
        assert np.abs(fast.x - full.x).max() <= model.control.settle_tol
        assert min(float(world.clearance(s).min()) for s in full.states) >= model.clear.c_c
    assert taken >= 10, taken


def test_slot_assignment_minimises_squared_travel():
    rng = np.random.default_rng(4)
    new = make("wedge", 5).offsets
    for _ in range(20):
        x = rng.uniform(-3, 3, (5, 2))
        out = assign_slots(x, new)
        assert np.allclose(out[0], new[0])
        assert sorted(map(tuple, np.round(out, 9))) == sorted(map(tuple, np.round(new, 9)))
        best = min(
            sum(np.sum((x[1 + i] - (x[0] + new[1 + p])) ** 2) for i, p in enumerate(perm)) for perm in itertools.permutations(range(4))
        )
        got = sum(np.sum((x[i] - (x[0] + out[i])) ** 2) for i in range(1, 5))
        assert got == pytest.approx(best)


def test_an_edge_into_an_obstacle_is_rejected_with_a_reason():
    world = World(((0, 0), (30, 30)), (Box("wall", (12, 10, 1), (1, 10, 2)),))
    tau = make("column", 3).offsets
    out = simulate_edge(np.array([10.0, 10.0]) + tau, np.array([13.0, 10.0]), tau, Model(world))
    assert not out.ok and "obstacle" in out.reason


def _run(req: EdgeRequest, model: Model) -> tuple[int, int]:
    """The controller run of an edge alone, without the closed forms or the check for edges certain
    to fail: (outcome code, steps)."""
    obs, poly, box = model.world.kernel_arrays
    pr = model.kernel_params
    n = req.x0.shape[0]
    work = kernel.new_work(n, obs.shape[0], pr)
    code, steps, *_ = kernel.run(
        req.x0,
        req.b,
        req.tau,
        req.c_start,
        False,
        False,
        obs,
        poly,
        box,
        pr,
        work,
        np.zeros((n, 2)),
        np.zeros(n),
        np.zeros(4),
        np.zeros((0, n, 2)),
    )
    return code, steps


def test_edges_rejected_before_stepping_also_fail_when_stepped():
    # The shortcut rejects an edge whose leader path touches an obstacle or whose slot lies too deep
    # in one; running the controller on every such edge must fail as well.
    world = World(
        ((0, 0), (30, 30)), (Box("a", (15, 15, 1), (3, 3, 2), 0.4), Box("b", (10, 19, 1), (2, 4, 2)), Box("c", (19, 9, 1), (4, 1, 2)))
    )
    model = Model(world)
    obs, poly, _ = world.kernel_arrays
    rng = np.random.default_rng(3)
    shapes = [make("circle", 6).offsets, make("grid", 9, 1.2).offsets, make("line", 5).offsets]
    doomed_edges = []
    while len(doomed_edges) < 40:
        tau = shapes[len(doomed_edges) % 3]
        a = rng.uniform(6, 24, 2)
        x0 = a + tau
        if not (world.in_bounds(x0).all() and world.clearance(x0).min() >= model.clear.c_s):
            continue
        b = a + rng.uniform(-1.5, 1.5, 2)
        req = EdgeRequest(x0, b, tau, world.clearance(x0))
        info = np.zeros(4)
        code = kernel.doomed(req.x0, req.b, req.tau, req.c_start, obs, poly, model.kernel_params, info, np.full(1, np.inf))
        if code != kernel.OK:
            doomed_edges.append((req, reason(code, info, model.kernel_params)))
            # the prediction itself answers so, before any step
            out = simulate_edge(req.x0, req.b, req.tau, model, c_start=req.c_start, allow_fast=False)
            assert (out.ok, out.reason, out.steps) == (False, doomed_edges[-1][1], 0)
    reasons = {why.split(" ")[0] for _, why in doomed_edges}
    assert reasons == {"leader", "followers"}, reasons
    runs = [_run(r, model) for r, _ in doomed_edges]
    assert all(code != kernel.OK for code, _ in runs), [
        (why, c) for (_, why), (c, _) in zip(doomed_edges, runs, strict=True) if c == kernel.OK
    ]


def test_skipping_robots_known_to_be_far_from_obstacles_changes_no_prediction(monkeypatch):
    # The run keeps lower bounds of the clearances (1-Lipschitz, at most one step of travel per
    # period) and does not measure robots whose bound is beyond the obstacle reach; the edges must
    # come out exactly as when every robot is measured at every step (the numpy oracle, with its
    # own skipping turned off).
    import tests.oracle.prediction as oracle_prediction
    from tests.oracle import oracle_model

    world = World(((0, 0), (30, 30)), (Box("a", (15, 15, 1), (3, 3, 2), 0.4), Box("b", (10, 19, 1), (2, 4, 2))))
    model = Model(world)
    rng = np.random.default_rng(5)
    tau = make("grid", 16, 1.2).offsets
    reqs = []
    while len(reqs) < 24:
        a = rng.uniform(8, 22, 2)
        x0 = a + tau + rng.normal(0, 0.1, tau.shape)
        c0 = world.clearance(x0)
        if world.in_bounds(x0).all() and c0.min() >= model.clear.c_s:
            towards = np.array([15.0, 15.0]) - a  # every other edge heads for the rotated box
            step = 1.5 * towards / np.linalg.norm(towards) if len(reqs) % 2 else rng.uniform(-1.5, 1.5, 2)
            reqs.append(EdgeRequest(x0, a + step, tau, c0))
    real = oracle_prediction.step_checked
    monkeypatch.setattr(oracle_prediction, "step_checked", lambda x, t, m, far=None: real(x, t, m))
    om = oracle_model(model)
    measured = [
        oracle_prediction.simulate_edges([oracle_prediction.EdgeRequest(r.x0, r.b, r.tau, r.c_start)], om, record=True, allow_fast=False)[0]
        for r in reqs
    ]
    got = simulate_edges(reqs, model, record=True, allow_fast=False)
    assert any(o.ok for o in measured) and not all(o.ok for o in measured)
    for a, b in zip(got, measured, strict=True):
        assert (a.ok, a.reason, a.steps) == (b.ok, b.reason, b.steps)
        assert len(a.states) == len(b.states) and all(np.array_equal(p, q) for p, q in zip(a.states, b.states, strict=True))


def test_an_edge_comes_out_the_same_in_any_batch():
    # The search predicts edges in batches of any size and mix; each edge's outcome (status, reason,
    # steps, end state, clearances, cost terms) must be what predicting it alone gives. Edges near a
    # rotated box and a bound, with switches of shape, so that runs take different lengths and some
    # fail; some in closed form.
    world = World(((0, 0), (30, 30)), (Box("a", (15, 15, 1), (3, 3, 2), 0.4), Box("b", (10, 19, 1), (2, 4, 2))))
    model = Model(world)
    rng = np.random.default_rng(8)
    shapes = [make(s, 6, 1.2).offsets for s in ("circle", "line", "column", "wedge")]
    reqs = []
    while len(reqs) < 30:
        a = rng.uniform([7.0, 10.0], [20.0, 29.0])
        tau0 = shapes[len(reqs) % 4]
        x0 = a + tau0 + (rng.normal(0, 0.05, tau0.shape) if len(reqs) % 2 else 0.0)
        c0 = world.clearance(x0)
        if world.in_bounds(x0).all() and c0.min() >= model.clear.c_s:
            tau = assign_slots(x0, shapes[(len(reqs) + 1) % 4]) if len(reqs) % 3 == 0 else tau0
            reqs.append(EdgeRequest(x0, a + rng.uniform(-2.5, 2.5, 2), tau, c0))
    stack = [np.stack([getattr(r, f) for r in reqs]) for f in ("x0", "b", "tau", "c_start")]
    together = predict(model, *stack)
    for i, r in enumerate(reqs):
        alone = predict(model, r.x0[None], r.b[None], r.tau[None], r.c_start[None])
        for f in ("code", "steps", "halvings", "fast", "x", "c_o", "g"):
            assert np.array_equal(getattr(alone, f)[0], getattr(together, f)[i]), (i, f)
    outs = [together.outcome(i, model) for i in range(len(reqs))]
    assert 3 <= sum(not o.ok for o in outs) <= 27  # both outcomes occur
    assert any(o.fast for o in outs) and len({o.steps for o in outs}) > 5  # closed forms and runs of many lengths


def test_a_leader_alone_is_predicted_in_closed_form_as_the_run_would():
    # Without followers the run steps nobody: an edge ends at its target after one step per leader
    # sub-step, or fails where a sub-step comes within c_s of an obstacle or leaves the bounds. The
    # closed form must give the run's outcome, edges near a rotated box and the bounds included.
    world = World(((0, 0), (30, 30)), (Box("a", (15, 15, 1), (3, 3, 2), 0.4), Box("b", (10, 19, 1), (2, 4, 2))))
    model = Model(world)
    rng = np.random.default_rng(3)
    tau = np.zeros((1, 2))
    reqs = []
    while len(reqs) < 200:
        a = rng.uniform([-0.5, -0.5], [30.5, 30.5]) if len(reqs) % 4 == 0 else rng.uniform([6.0, 9.0], [20.0, 24.0])
        if world.clearance(a[None])[0] >= model.clear.c_s:
            reqs.append(EdgeRequest(a[None], a + rng.uniform(-2.0, 2.0, 2) * (len(reqs) % 7 != 0), tau))
    closed = simulate_edges(reqs, model)
    stepped = simulate_edges(reqs, model, allow_fast=False)
    for q, (c, s) in enumerate(zip(closed, stepped, strict=True)):
        assert (c.ok, c.reason, c.steps) == (s.ok, s.reason, s.steps), q
        assert np.array_equal(c.x, s.x) and np.array_equal(c.c_o, s.c_o), q
    assert sum(c.fast for c in closed) > 100  # the closed form answered most
    assert 10 <= sum(not s.ok for s in stepped) <= 190  # and edges fail both ways
    assert any(s.reason.startswith("leader leaves") for s in stepped)


def test_a_team_of_forty_is_predicted_as_its_numpy_form_bit_for_bit():
    # teams beyond 32 robots sum a robot's pair terms over its collision-band neighbours only (the
    # numpy form's sparse path); no golden record has such a team: the oracle, edge by edge
    from tests.oracle import oracle_model
    from tests.oracle.prediction import EdgeRequest as OracleRequest
    from tests.oracle.prediction import simulate_edges as oracle_simulate

    rng = np.random.default_rng(11)
    boxes = tuple(
        Box(f"b{i}", (float(rng.uniform(5, 35)), float(rng.uniform(5, 35)), 1.0), (2.0, 2.0, 2.0), float(rng.uniform(0, 1.5)))
        for i in range(10)
    )
    world = World(((0, 0), (40, 40)), boxes)
    model = Model(world, Safety(r_s=60.0))
    om = oracle_model(model)
    shapes = [make(s, 40, 1.05).offsets for s in ("grid", "circle", "hexagon")]
    checked = {True: 0, False: 0}
    while sum(checked.values()) < 16:
        a = rng.uniform(10, 30, 2)
        x0 = a + shapes[0] + rng.normal(0, 0.08, shapes[0].shape)
        x0[0] = a
        if world.clearance(x0).min() < 0.1 or not world.in_bounds(x0).all():
            continue
        b = a + rng.uniform(-1.5, 1.5, 2)
        tau = shapes[sum(checked.values()) % 3]
        want = oracle_simulate([OracleRequest(x0, b, tau, None)], om, record=True, allow_fast=False)[0]
        got = simulate_edges([EdgeRequest(x0, b, tau)], model, record=True, allow_fast=False)[0]
        assert (got.ok, got.reason, got.steps, got.halvings) == (want.ok, want.reason, want.steps, want.halvings)
        assert len(got.states) == len(want.states) and all(np.array_equal(p, q) for p, q in zip(got.states, want.states, strict=True))
        checked[got.ok] += 1
    assert min(checked.values()) > 0, checked  # edges that succeed and edges that fail
