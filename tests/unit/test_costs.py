import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from formation.costs import CostBreakdown, EdgeCost, edge_cost, edge_costs, formational_error, g_formation, g_obstacle
from formation.params import Weights
from formation.shapes import make


def test_formational_error_is_zero_in_formation_anywhere():
    f = make("star", 6)
    x = np.array([3.0, -7.0]) + f.offsets
    assert formational_error(x, f.offsets) == pytest.approx(0.0, abs=1e-12)
    assert g_formation(x, f.offsets, f.beta) == pytest.approx(0.0, abs=1e-12)


def test_formational_error_counts_each_pair_once():
    tau = np.zeros((3, 2))
    x = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 0.0]])
    # pairs (0,1) and (1,2) are 1 m off, (0,2) is 0: E_f = (1 + 1) = 2 (eq. 1 halves the double sum)
    assert formational_error(x, tau) == pytest.approx(2.0)
    assert g_formation(x, tau, 0.5) == pytest.approx(2.0 / (9 * 0.5))


@given(c=st.lists(st.floats(0, 60), min_size=2, max_size=8), shift=st.floats(-3, 3))
def test_obstacle_cost_is_nonnegative_and_is_the_paper_formula_inside_the_range(c, shift):
    o_s = 30.0
    co = np.array(c)
    cp = np.clip(co + shift, 0, None)
    g = g_obstacle(co, cp, o_s)
    assert g >= 0.0
    cc, cpc = np.clip(co, 0, o_s), np.clip(cp, 0, o_s)
    a = (o_s - cc.min()) / o_s
    assert g == pytest.approx(a * math.exp(-a * float(np.mean(cc - cpc))))


def test_obstacle_cost_vanishes_beyond_the_sensing_range():
    assert g_obstacle(np.array([40.0, 50.0]), np.array([35.0, 45.0]), 30.0) == 0.0


def test_edge_cost_adds_the_weighted_terms_and_the_switch():
    w = Weights(formation=0.88, obstacle=0.33, switch=0.5, length=1.0)
    e = EdgeCost.of(2.0, 0.1, 0.4, True, w)
    assert e.total == pytest.approx(2.0 + 0.088 + 0.132 + 0.5)
    total = CostBreakdown().add(e).add(EdgeCost.of(1.0, 0.0, 0.0, False, w))
    assert total.total == pytest.approx(e.total + 1.0)
    assert total.switches == 1 and total.length == pytest.approx(3.0)


@given(st.integers(0, 10_000), st.integers(1, 7), st.integers(1, 5))
@settings(max_examples=50, deadline=None)
def test_edge_costs_of_a_batch_equal_edge_cost_edge_by_edge(seed, n, m):
    rng = np.random.default_rng(seed)
    w = Weights()
    x, tau = rng.normal(0, 2, (m, n, 2)), rng.normal(0, 2, (m, n, 2))
    c, cp = rng.uniform(-0.5, 40, (m, n)), rng.uniform(-0.5, 40, (m, n))
    length, beta = rng.uniform(0, 2, m), np.where(rng.random(m) < 0.2, 0.0, rng.uniform(0.1, 3, m))
    switched = rng.random(m) < 0.5
    batch = edge_costs(length, x, tau, beta, c, cp, 30.0, switched, w)
    assert edge_costs([], [], [], [], [], [], 30.0, [], w) == []
    for k in range(m):
        one = edge_cost(float(length[k]), x[k], tau[k], float(beta[k]), c[k], cp[k], 30.0, bool(switched[k]), w)
        assert batch[k].switched == one.switched
        for f in ("length", "formation", "obstacle", "total"):
            assert math.isclose(getattr(batch[k], f), getattr(one, f), rel_tol=1e-12, abs_tol=1e-12), f
