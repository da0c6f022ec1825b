import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from formation.control import Model, follower_velocities, pair_sq, potential, potential_gradient, step_followers
from formation.geometry import Box, World
from formation.kernels import controller as kc
from formation.kernels import edge as ke
from formation.mission import follower_command
from formation.params import ControlParams, Safety
from formation.shapes import make
from tests.oracle import control as oracle_control
from tests.oracle import oracle_model

WORLD = World(((0, 0), (30, 30)), (Box("a", (15, 15, 1), (3, 3, 2), 0.4), Box("b", (10, 19, 1), (2, 4, 2))))


def _valid_state(rng, model, n, center, spread):
    for _ in range(2000):
        x = center + rng.uniform(-spread, spread, (n, 2))
        d = np.linalg.norm(x[:, None] - x[None], axis=-1) + np.eye(n) * 99
        c = model.world.clearance(x)
        if (
            d.min() > model.pair_min * 1.03
            and (d - np.eye(n) * 99).max() < model.safety.r_s * 0.98
            and c.min() > model.clear.c_s * 1.5
            and model.world.in_bounds(x).all()
        ):
            return x
    return None


@pytest.mark.parametrize("seed", range(8))
def test_potential_gradient_matches_finite_differences(seed):
    # small r_s and d_c so that connectivity and collision bands are exercised too
    model = Model(WORLD, Safety(r_s=3.0, d_c=1.2), ControlParams(k_m=0.5, k_o=0.7, k_c=0.8))
    rng = np.random.default_rng(seed)
    n = 5
    tau = make("circle", n, 1.2).offsets
    x = _valid_state(rng, model, n, np.array([15.0, 18.0]), 1.6)
    assert x is not None
    g = potential_gradient(x, tau, model)
    fd = np.zeros_like(x)
    e = 1e-7
    for i in range(n):
        for k in range(2):
            xp, xm = x.copy(), x.copy()
            xp[i, k] += e
            xm[i, k] -= e
            fd[i, k] = (potential(xp, tau, model) - potential(xm, tau, model)) / (2 * e)
    assert np.allclose(g, fd, rtol=1e-5, atol=1e-5 * (1 + np.abs(g).max()))


def test_followers_converge_to_their_slots_in_free_space():
    model = Model(World(((0, 0), (30, 30)), ()))
    tau = make("hexagon", 7, 1.0).offsets
    rng = np.random.default_rng(1)
    x = np.array([15.0, 15.0]) + tau + rng.normal(0, 0.2, tau.shape)
    x[0] = [15.0, 15.0]
    for _ in range(200):
        x = step_followers(x, tau, model)
    assert np.abs(x - (x[0] + tau)).max() < 1e-3


def test_velocity_is_saturated_and_the_leader_row_is_zero():
    model = Model(World(((0, 0), (100, 100)), ()), control=ControlParams(v_max=0.5, v_leader=0.4))
    tau = make("line", 4, 1.0).offsets
    x = np.array([50.0, 50.0]) + tau
    x[1:] += 10.0  # far from the slots
    u = follower_velocities(x, tau, model)
    assert np.allclose(u[0], 0.0)
    assert np.all(np.linalg.norm(u[1:], axis=1) <= 0.5 + 1e-12)
    with pytest.raises(ValueError):
        follower_command(0, x, tau, model, 0.1)


@given(
    seed=st.integers(0, 10_000),
    n=st.integers(2, 8),
    n_obs=st.integers(0, 6),
    dt=st.floats(0.05, 0.3),
    v_max=st.floats(0.3, 2.0),
    k=st.floats(0.5, 5.0),
)
@settings(max_examples=60, deadline=None)
def test_no_discrete_controller_step_ever_crosses_the_safety_distances(seed, n, n_obs, dt, v_max, k):
    rng = np.random.default_rng(seed)
    obs = tuple(
        Box(
            f"o{i}",
            (float(rng.uniform(2, 10)), float(rng.uniform(2, 10)), 1.0),
            (float(rng.uniform(0.5, 3)), float(rng.uniform(0.5, 3)), 2.0),
            float(rng.uniform(0, 3)),
        )
        for i in range(n_obs)
    )
    control = ControlParams(dt=dt, v_max=v_max, v_leader=v_max * 0.8, k=k)
    model = Model(World(((0, 0), (12, 12)), obs), Safety(), control)
    x = _valid_state(rng, model, n, np.array([6.0, 6.0]), 4.0)
    assume(x is not None)
    # targets deliberately through each other and into obstacles
    tau = rng.uniform(-3, 3, (n, 2))
    tau[0] = 0
    c_s = model.clear.c_s
    for _ in range(40):
        x_new = step_followers(x, tau, model)
        assert np.allclose(x_new[0], x[0])
        d = np.linalg.norm(x_new[:, None] - x_new[None], axis=-1) + np.eye(n) * 99
        assert d.min() >= model.pair_min - 1e-9
        assert model.world.clearance(x_new).min() >= c_s - 1e-9 if n_obs else True
        assert model.world.in_bounds(x_new).all()
        assert np.all(np.linalg.norm(x_new - x, axis=1) <= v_max * dt + 1e-9)
        x = x_new


def test_the_step_guard_flags_exactly_the_agents_the_full_check_flags():
    # The back-off checks only the pairs, clearances and bounds one step can reach; over crowded
    # scenes near obstacles and the bounds it must flag exactly what the full check flags (the numpy
    # oracle's check of every pair, clearance and bound).
    model = Model(WORLD)
    om = oracle_model(model)
    obs, poly, box = model.world.kernel_arrays
    pr = model.kernel_params
    dt = model.control.dt
    flagged = 0
    for seed in range(300):
        rng = np.random.default_rng(seed)
        n = int(rng.integers(2, 14))
        centre = np.array([[13.0, 15.0], [10.0, 16.6], [1.0, 5.0]][seed % 3])  # by a rotated box, a box, the bounds
        x = centre + rng.uniform(-1.6, 1.6, (n, 2))
        speed = rng.uniform(0, model.control.v_max, (n, 1))
        ang = rng.uniform(0, 2 * math.pi, n)
        u = speed * np.stack([np.cos(ang), np.sin(ang)], axis=-1)
        h = rng.choice([0.0, dt / 4, dt / 2, dt], n)
        trial = x + h[:, None] * u
        reach = dt * float(np.linalg.norm(u, axis=-1).max()) * (1 + 1e-9) + 1e-12
        clear = model.world.clearance(x, cap=model.clear.c_s + reach + 1e-9)
        guard = kc.new_guard(n)
        kc.pair_scan(x, guard.pp, reach, pr)
        kc.set_guard(guard, x, clear, box, pr, reach)
        bad = np.zeros(n, dtype=bool)
        kc.mark_unsafe(guard, trial, obs, poly, box, pr, bad, np.full(1, np.inf))
        want = oracle_control.unsafe_agents(trial, x, om)
        assert np.array_equal(bad, want), seed
        flagged += int(want.sum())
    assert flagged > 100  # the scenes do put agents at the limits


def test_the_steps_pair_check_equals_the_full_check_of_its_result():
    # A step reports whether the new positions keep every pair >= pair_min and < r_s, looking only
    # at the pairs one step can bring below pair_min and at teams wide enough to reach r_s; it must
    # agree with the check of all pairs. Small r_s makes some teams wide, the leader placed near
    # followers makes pairs close.
    model = Model(WORLD, Safety(r_s=4.0))
    om = oracle_model(model)
    obs, poly, box = model.world.kernel_arrays
    seen = {True: 0, False: 0}
    for seed in range(300):
        rng = np.random.default_rng(seed)
        n = int(rng.integers(2, 10))
        x = np.array([5.0, 25.0]) + rng.uniform(-1.2, 1.2, (n, 2)) * rng.uniform(0.3, 1.8)
        tau = rng.uniform(-2.0, 2.0, (n, 2))
        tau[0] = 0.0
        new, clear = np.empty_like(x), np.empty(n)
        ok, _ = ke.team_step(x, tau, obs, poly, box, model.kernel_params, new, clear)
        want = bool(oracle_prediction_pairs_ok(new, om))
        assert ok == want, seed
        seen[want] += 1
    assert min(seen.values()) > 40, seen  # both outcomes occur often


def oracle_prediction_pairs_ok(x: np.ndarray, om: object) -> bool:
    from tests.oracle.prediction import _pairs_ok

    return bool(_pairs_ok(x[None], om)[0])  # type: ignore[arg-type]


def test_robots_marked_far_are_not_measured_and_the_step_is_unchanged():
    # The run may mark robots it knows to be beyond the obstacle reach (their clearance's lower
    # bound); the step must be exactly the one that measures every robot, and the clearances of the
    # others exact below the reach.
    model = Model(WORLD)
    obs, poly, box = model.world.kernel_arrays
    pr = model.kernel_params
    reach = model.obstacle_reach
    skipped = 0
    for seed in range(80):
        rng = np.random.default_rng(seed)
        n = int(rng.integers(2, 14))
        x = np.array([13.0, 15.0]) + rng.uniform(-2.5, 2.5, (n, 2))
        tau = make("grid", n, 1.0).offsets
        exact = model.world.clearance(x)
        got = []
        for lb in (np.full(n, -np.inf), np.where(exact >= reach, exact, -np.inf)):
            w = ke.new_work(n, obs.shape[0], pr)
            w.x[:] = x
            w.lb[:] = lb
            ke.step(w, tau, obs, poly, box, pr, True)
            got.append((w.new.copy(), w.clear.copy()))
        (new_all, clear_all), (new_far, clear_far) = got
        assert np.array_equal(new_all, new_far), seed
        near = exact < reach
        assert np.array_equal(clear_all[near], clear_far[near]) and np.array_equal(clear_far[near], exact[near]), seed
        assert np.all(np.isinf(clear_far[~near])), seed
        skipped += int((~near).sum())
    assert skipped > 100


@pytest.mark.parametrize("n", [12, 40])
def test_the_dense_and_the_sparse_pair_terms_agree(monkeypatch, n):
    # small teams sum a row's pair terms relative to agent 0 (the numpy form's dense product), large
    # ones visit the pairs inside a band only: each agrees with the numpy form of the other
    import tests.oracle.control as oc

    model = Model(World(((0, 0), (30, 30)), ()), Safety(r_s=6.0))
    rng = np.random.default_rng(5)
    x = 15 + rng.uniform(-2.8, 2.8, (n, 2))  # pairs in the collision band and beyond r_a = 5.4
    tau = rng.uniform(-2, 2, (n, 2))
    sq = pair_sq(x)
    assert (sq < 1.0).any() and (sq > 5.4**2).any()
    monkeypatch.setattr(oc, "_DENSE_PAIRS", 0 if n * n <= kc.DENSE_PAIRS else 10**9)  # the numpy form of the other path
    other = oc.potential_gradient(x[None], tau[None], oracle_model(model))[0]
    assert np.allclose(potential_gradient(x, tau, model), other, rtol=1e-12, atol=1e-9)


def test_clearance_threshold_keeps_a_straight_step_clear_of_convex_obstacles():
    model = Model(WORLD)
    cl = model.clear
    assert cl.c_s > 0.5 * model.control.step_max
    assert cl.c_c > cl.c_s
    assert math.isclose(cl.c_c - cl.c_s, 0.5 * (model.safety.d_c - model.safety.d_s))


@given(st.integers(2, 12), st.integers(0, 10_000), st.floats(0.3, 3.0))
def test_a_followers_command_is_its_row_of_the_step_the_planner_predicts(n, seed, spread):
    """What a follower process commands (formation.mission.follower_command) over a control period is
    exactly its row of the team step the planner predicts (one kernel: the law, the joint back-off
    with the leader held, one set of constants), near obstacles and neighbours too."""
    rng = np.random.default_rng(seed)
    boxes = (Box("a", (10.0, 10.0, 1.0), (2.0, 1.0, 2.0), 0.4), Box("b", (6.0, 12.0, 1.0), (1.0, 1.0, 2.0)))
    world = World(((0.0, 0.0), (20.0, 20.0)), boxes)
    model = Model(world)
    x = np.array([10.0, 12.2]) + rng.normal(0.0, spread, (n, 2))
    tau = rng.normal(0.0, 1.5, (n, 2))
    tau[0] = 0.0
    dt = model.control.dt
    predicted = (step_followers(x, tau, model) - x) / dt
    for k in range(1, n):
        assert np.allclose(follower_command(k, x, tau, model, dt), predicted[k], rtol=0, atol=1e-12)


@pytest.mark.parametrize("seed", range(4))
def test_the_pair_terms_do_not_depend_on_where_the_team_stands(seed):
    """Without obstacles the law is translation-invariant; the pair sums (relative to agent 0) must
    keep that far from the origin, where a naive x_i sum - C x loses digits."""
    model = Model(World(((-1e4, -1e4), (1e4, 1e4)), ()), Safety(r_s=3.0, d_c=1.2), ControlParams(k_m=0.5, k_c=0.8))
    rng = np.random.default_rng(seed)
    n = 6
    tau = make("circle", n, 1.2).offsets
    x = _valid_state(rng, model, n, np.array([0.0, 0.0]), 1.4)
    assert x is not None
    shift = np.array([7321.25, -4410.5])
    g0, g1 = potential_gradient(x, tau, model), potential_gradient(x + shift, tau, model)
    assert np.abs(g0).max() > 0.1  # the pair barriers are active in this state
    assert np.allclose(g1, g0, rtol=0, atol=1e-9 * (1 + np.abs(g0).max()))
