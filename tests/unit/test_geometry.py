import math

import numpy as np
from hypothesis import example, given, settings
from hypothesis import strategies as st

from formation.geometry import Box, FclWorld, World
from formation.params import Robot

boxes = st.builds(
    lambda cx, cy, cz, sx, sy, sz, yaw, axis: Box(
        "b", (cx, cy, cz), (sx, sy, sz), yaw if not axis else math.pi / 2 * round(yaw / (math.pi / 2))
    ),
    st.floats(-5, 5),
    st.floats(-5, 5),
    st.floats(-0.5, 3.0),
    st.floats(0.2, 4),
    st.floats(0.2, 4),
    st.floats(0.2, 3),
    st.floats(-math.pi, math.pi),
    st.booleans(),
)


def _footprint_distance(q, box):
    """Exact distance between the robot's footprint at q and the box's footprint (disjoint convex
    polygons): the least vertex-to-edge distance either way."""
    hx, hy = Robot().size[0] / 2, Robot().size[1] / 2
    rob = np.asarray(q) + np.array([[hx, hy], [-hx, hy], [-hx, -hy], [hx, -hy]])
    obs = box.corners_xy()

    def vertex_edge(pts, poly):
        best = math.inf
        for a, b in zip(poly, np.roll(poly, -1, axis=0), strict=True):
            t = np.clip((pts - a) @ (b - a) / ((b - a) @ (b - a)), 0.0, 1.0)
            best = min(best, float(np.min(np.linalg.norm(pts - (a + t[:, None] * (b - a)), axis=1))))
        return best

    return min(vertex_edge(rob, obs), vertex_edge(obs, rob))


@given(box=boxes, pts=st.lists(st.tuples(st.floats(-8, 8), st.floats(-8, 8)), min_size=1, max_size=20))
@example(box=Box("b", (0.0, 0.0, 0.32), (1.0, 1.0, 1.0), -math.pi / 2), pts=[(2.0, 0.0)])  # the FCL case above
@settings(max_examples=200, deadline=None)
def test_analytic_clearance_matches_fcl_and_never_reports_free_inside(box, pts):
    world = World(((-20, -20), (20, 20)), (box,), Robot())
    fw = FclWorld(world)
    p = np.array(pts, dtype=float)
    d = world.clearance(p)
    z_lo, z_hi = box.center[2] - box.size[2] / 2, box.center[2] + box.size[2] / 2
    dz = max(0.0, z_lo - Robot().size[2], -z_hi)
    for q, dq in zip(p, d, strict=True):
        if fw.collides(q):
            assert dq <= 1e-9, f"analytic says free ({dq}) where FCL reports a collision at {q}"
            continue
        f = fw.distance(q)
        # FCL's GJK distance carries ~1e-6 m of numerical error (seen: a box yawed by 1e-5 rad, FCL
        # 1.5e-6 m above the exact value), hence 1e-5
        assert dq <= f + 1e-5, "never more optimistic than FCL"
        if dz == 0.0:
            # python-fcl 0.7's box-box distance is wrong in a degenerate case (seen: an obstacle yawed
            # by exactly -pi/2 whose centre is level with the robot's top face: 1.557 m for 1.2825 m),
            # so where FCL disagrees the exact footprint distance decides
            exact = _footprint_distance(q, box)
            assert abs(dq - exact) < 1e-9
            assert abs(dq - f) < 1e-5 or abs(f - exact) >= 1e-5
        else:
            # FCL's box-box distance overestimates some stacked configurations (python-fcl 0.7 returns
            # a corner-to-corner distance for boxes whose faces overlap in x-y); the exact value is at
            # least the vertical gap
            assert dq >= dz - 1e-9


@given(box=boxes, x=st.floats(-8, 8), y=st.floats(-8, 8))
@settings(max_examples=200, deadline=None)
def test_clearance_gradient_matches_finite_differences(box, x, y):
    world = World(((-20, -20), (20, 20)), (box,), Robot())
    p = np.array([[x, y]])
    d, g = world.clearances(p)
    e = 1e-6
    fd = np.array(
        [
            (world.clearances(p + np.array([[e, 0]]), False)[0] - world.clearances(p - np.array([[e, 0]]), False)[0])[0, 0] / (2 * e),
            (world.clearances(p + np.array([[0, e]]), False)[0] - world.clearances(p - np.array([[0, e]]), False)[0])[0, 0] / (2 * e),
        ]
    )
    # skip points on a kink of the distance function (the medial axis inside, a z-gap corner)
    d_plus = world.clearances(p + 1e-4 * g[0], False)[0][0, 0]
    d_minus = world.clearances(p - 1e-4 * g[0], False)[0][0, 0]
    slope = np.linalg.norm(g[0, 0])
    if abs((d_plus - d[0, 0]) / 1e-4 - slope) < 1e-3 and abs((d[0, 0] - d_minus) / 1e-4 - slope) < 1e-3:
        assert np.allclose(fd, g[0, 0], atol=1e-4)


@given(scene=st.lists(boxes, min_size=3, max_size=12), seed=st.integers(0, 1000))
@settings(max_examples=60, deadline=None)
def test_exact_clearance_of_many_points_measures_only_the_obstacles_that_can_be_nearest(scene, seed):
    # clearance() of many points prunes obstacles by their bounding boxes; it must equal the minimum
    # over every obstacle measured
    world = World(((-20, -20), (20, 20)), tuple(Box(f"b{i}", b.center, b.size, b.yaw) for i, b in enumerate(scene)), Robot())
    p = np.random.default_rng(seed).uniform(-9, 9, (300, 2))
    every = world.clearances(p, grad=False)[0].min(axis=1)
    assert np.allclose(world.clearance(p), every, rtol=0, atol=1e-12)


@given(scene=st.lists(boxes, min_size=1, max_size=8), seed=st.integers(0, 1000), c=st.floats(-1.5, 1.5))
@settings(max_examples=60, deadline=None)
def test_closer_than_matches_the_exact_clearance(scene, seed, c):
    world = World(((-20, -20), (20, 20)), tuple(Box(f"b{i}", b.center, b.size, b.yaw) for i, b in enumerate(scene)), Robot())
    p = np.random.default_rng(seed).uniform(-7, 7, (400, 2))
    assert np.array_equal(world.closer_than(p, c), world.clearance(p) < c)


@given(scene=st.lists(boxes, min_size=1, max_size=8), seed=st.integers(0, 1000), margin=st.floats(0.0, 2.0))
@settings(max_examples=60, deadline=None)
def test_a_region_said_clear_has_every_robot_in_it_beyond_the_margin_by_fcl(scene, seed, margin):
    # boxes_clear is a sufficient test (it may say "not sure"); whatever it calls clear must be
    world = World(((-20, -20), (20, 20)), tuple(Box(f"b{i}", b.center, b.size, b.yaw) for i, b in enumerate(scene)), Robot())
    fcl = FclWorld(world)
    rng = np.random.default_rng(seed)
    lo = rng.uniform(-10, 10, (40, 2))
    hi = lo + rng.uniform(0.0, 4.0, (40, 2))
    said = world.boxes_clear(lo, hi, margin)
    for i in np.nonzero(said)[0]:
        # the region's corners and random points inside it (clearance is not convex, so both)
        pts = np.vstack([lo[i], hi[i], [lo[i][0], hi[i][1]], [hi[i][0], lo[i][1]], rng.uniform(lo[i], hi[i], (20, 2))])
        assert float(world.clearance(pts).min()) > margin
        assert min(fcl.distance(q) for q in pts) > margin - 1e-6


@given(scene=st.lists(boxes, min_size=1, max_size=8), seed=st.integers(0, 1000), n=st.integers(1, 12))
@settings(max_examples=40, deadline=None)
def test_the_broadphase_team_check_finds_the_first_robot_fcl_finds_one_by_one(scene, seed, n):
    world = World(((-20, -20), (20, 20)), tuple(Box(f"b{i}", b.center, b.size, b.yaw) for i, b in enumerate(scene)), Robot())
    fw = FclWorld(world)
    teams = list(np.random.default_rng(seed).uniform(-9, 9, (6, n, 2)))
    one_by_one = next(((t, a) for t, team in enumerate(teams) for a, p in enumerate(team) if fw.collides(p)), None)
    assert fw.first_collision(teams) == one_by_one
    assert fw.first_collision(np.stack(teams)) == one_by_one  # the same teams as one (T, N, 2) array


def test_robots_collide_with_fcl_exactly_when_closer_than_box_extents():
    fw = FclWorld(World(((0, 0), (10, 10)), ()))
    assert fw.robots_collide(np.array([1.0, 1.0]), np.array([1.4, 1.4]))
    assert not fw.robots_collide(np.array([1.0, 1.0]), np.array([1.0 + math.hypot(0.435, 0.456), 1.0]))


def test_world_rejects_bad_bounds_and_duplicate_ids():
    import pytest

    with pytest.raises(ValueError, match="bounds"):
        World(((0, 0), (0, 5)), ())
    with pytest.raises(ValueError, match="unique"):
        World(((0, 0), (5, 5)), (Box("a", (1, 1, 1), (1, 1, 1)), Box("a", (3, 3, 1), (1, 1, 1))))
    with pytest.raises(ValueError, match="size"):
        Box("neg", (0, 0, 0), (1, -1, 1))


def test_a_box_is_outside_bounds_only_when_its_whole_footprint_is_beyond_a_side():
    b = ((0.0, 0.0), (10.0, 10.0))
    assert Box("a", (12.0, 5.0, 1.0), (2.0, 2.0, 2.0)).outside(b)
    assert not Box("a", (10.5, 5.0, 1.0), (2.0, 2.0, 2.0)).outside(b)  # overlaps the edge
    assert not Box("a", (11.1, 5.0, 1.0), (2.0, 2.0, 2.0), yaw=math.pi / 4).outside(b)  # turned, a corner reaches in
    assert Box("a", (5.0, -2.0, 1.0), (2.0, 2.0, 2.0)).outside(b)
