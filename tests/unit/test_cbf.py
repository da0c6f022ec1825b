import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from scipy.optimize import minimize

from formation.control import Model, step_followers
from formation.geometry import Box, World
from formation.kernels.controller import solve_qp
from formation.params import ControlParams, Safety
from formation.shapes import make


@given(seed=st.integers(0, 100_000), c=st.integers(1, 7))
@settings(max_examples=150, deadline=None)
def test_small_qp_solver_matches_a_general_solver(seed, c):
    rng = np.random.default_rng(seed)
    u_nom = rng.normal(0, 2, 2)
    a = rng.normal(0, 1, (c, 2))
    b = np.abs(rng.normal(0, 1, c))  # u = 0 feasible, as in a safe state
    ux, uy, ok = solve_qp(u_nom[0], u_nom[1], a, b, c)
    u = np.array([ux, uy])
    assert ok
    assert np.all(a @ u <= b + 1e-7)
    ref = minimize(
        lambda v: np.sum((v - u_nom) ** 2),
        np.zeros(2),
        constraints=[{"type": "ineq", "fun": lambda v: b - a @ v}],
        method="SLSQP",
        tol=1e-12,
    )
    assert np.sum((u - u_nom) ** 2) <= ref.fun + 1e-6


def test_an_unconstrained_nominal_velocity_passes_unchanged():
    ux, uy, ok = solve_qp(0.3, -0.2, np.array([[1.0, 0.0]]), np.array([5.0]), 1)
    assert ok and (ux, uy) == (0.3, -0.2)


def test_infeasible_problems_are_flagged():
    a = np.array([[1.0, 0.0], [-1.0, 0.0]])
    b = np.array([-1.0, -1.0])  # x <= -1 and x >= 1
    ux, uy, ok = solve_qp(0.0, 0.0, a, b, 2)
    assert not ok and (ux, uy) == (0.0, 0.0)


@given(seed=st.integers(0, 10_000), n=st.integers(2, 6))
@settings(max_examples=25, deadline=None)
def test_cbf_mode_never_crosses_the_safety_distances(seed, n):
    rng = np.random.default_rng(seed)
    obs = (Box("o", (6.0, 6.0, 1.0), (2.0, 2.0, 2.0), float(rng.uniform(0, 3))),)
    model = Model(World(((0, 0), (12, 12)), obs), Safety(), ControlParams(mode="cbf"))
    x = rng.uniform(1, 11, (n, 2))
    d = np.linalg.norm(x[:, None] - x[None], axis=-1) + np.eye(n) * 99
    assume(d.min() > model.pair_min * 1.05 and model.world.clearance(x).min() > model.clear.c_s * 2 and model.world.in_bounds(x).all())
    tau = rng.uniform(-3, 3, (n, 2))
    tau[0] = 0
    for _ in range(30):
        x = step_followers(x, tau, model)
        d = np.linalg.norm(x[:, None] - x[None], axis=-1) + np.eye(n) * 99
        assert d.min() >= model.pair_min - 1e-9
        assert model.world.clearance(x).min() >= model.clear.c_s - 1e-9


def test_cbf_followers_reach_their_slots_and_a_symmetric_swap_does_not_deadlock():
    model = Model(World(((0, 0), (40, 40)), ()), control=ControlParams(mode="cbf"))
    # leader at the centre; followers 1 and 2 must swap sides through each other's path
    tau_now = np.array([[0.0, 0.0], [-2.0, 0.0], [2.0, 0.0]])
    x = np.array([20.0, 20.0]) + tau_now
    tau = np.array([[0.0, 0.0], [2.0, 0.0], [-2.0, 0.0]])
    x[0] = [20.0, 25.0]  # leader out of the way
    tau = tau + np.array([0.0, -5.0]) * np.array([[0], [1], [1]])
    for _ in range(600):
        x = step_followers(x, tau, model)
    assert np.abs(x - (x[0] + tau)).max() < 0.05


def test_cbf_mode_is_selected_in_scenarios():
    from formation.scenario import loads

    sc = loads("[world]\nbounds=[[0,0],[9,9]]\n[team]\nn=3\n[control]\nmode='cbf'\n[mission]\nstart=[2,4]\ngoal=[7,4]\n", "c.toml")
    assert sc.model.control.mode == "cbf"
    with pytest.raises(ValueError, match=r"control\.mode"):
        ControlParams(mode="magic")
    assert math.isclose(sc.model.control.cbf_gamma, 5.0)


def test_the_planner_predicts_with_the_cbf_filter_when_selected():
    from formation.planning.prediction import simulate_edge

    model = Model(World(((0, 0), (40, 40)), ()), control=ControlParams(mode="cbf"))
    tau = make("circle", 5, 1.2).offsets
    x0 = np.array([20.0, 20.0]) + tau
    out = simulate_edge(x0, np.array([21.0, 20.0]), tau, model)
    assert out.ok and not out.fast  # no closed-form shortcut for the filter
    assert np.abs(out.x - (out.x[0] + tau)).max() < model.control.settle_tol


def test_the_compiled_filter_predicts_every_edge_as_its_numpy_form_did():
    # the CBF mode's edges (no closed form) near the narrow passage's walls: the kernel's run equals
    # the numpy oracle's bit for bit (outcome, steps, halvings, every state)
    import dataclasses

    from formation.planning.prediction import EdgeRequest, simulate_edges
    from tests.conftest import load
    from tests.oracle import oracle_model
    from tests.oracle.prediction import EdgeRequest as OracleRequest
    from tests.oracle.prediction import simulate_edges as oracle_simulate

    sc = load("narrow_passage")
    model = Model(sc.world, sc.model.safety, dataclasses.replace(sc.model.control, mode="cbf"))
    om = oracle_model(model)
    rng = np.random.default_rng(3)
    tau0 = sc.library[0].offsets
    outcomes = set()
    for _ in range(30):
        a = np.array([rng.uniform(8, 26), rng.uniform(17, 23)])
        x0 = a + tau0 + rng.normal(0, 0.15, tau0.shape)
        x0[0] = a
        b = a + rng.choice([-1.0, 0.0, 1.0], 2)
        tau = sc.library[int(rng.integers(len(sc.library)))].offsets
        want = oracle_simulate([OracleRequest(x0, b, tau, None)], om, record=True, allow_fast=False)[0]
        got = simulate_edges([EdgeRequest(x0, b, tau)], model, record=True, allow_fast=False)[0]
        assert (got.ok, got.reason, got.steps, got.halvings) == (want.ok, want.reason, want.steps, want.halvings)
        assert len(got.states) == len(want.states) and all(np.array_equal(p, q) for p, q in zip(got.states, want.states, strict=True))
        outcomes.add((got.ok, got.halvings > 0))
    assert len(outcomes) >= 3, outcomes  # successes and failures, with and without back-off
