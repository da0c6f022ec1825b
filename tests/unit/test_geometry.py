import math

import numpy as np
from hypothesis import given, settings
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


@given(box=boxes, pts=st.lists(st.tuples(st.floats(-8, 8), st.floats(-8, 8)), min_size=1, max_size=20))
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
            assert abs(dq - f) < 1e-5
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
