import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from formation.params import Robot, Safety
from formation.shapes import SHAPES, Formation, from_offsets, make, scales_for, validate

SAFETY = Safety()
ROBOT = Robot()


@given(shape=st.sampled_from(sorted(SHAPES)), n=st.integers(2, 12), spacing=st.floats(1.0, 1.6), yaw=st.floats(-math.pi, math.pi))
@settings(max_examples=150, deadline=None)
def test_library_shapes_are_valid_leader_relative_and_spaced(shape, n, spacing, yaw):
    f = make(shape, n, spacing, yaw)
    assert f.n == n
    assert np.allclose(f.offsets[0], 0.0)
    assert f.min_pair_distance() == pytest.approx(spacing, rel=1e-9)
    if f.max_pair_distance() < (SAFETY.r_s - SAFETY.d_s) / 2:
        validate(f, SAFETY, ROBOT)  # does not raise
    else:
        with pytest.raises(ValueError, match="condition 3"):
            validate(f, SAFETY, ROBOT)


@given(n=st.integers(2, 10), dx=st.floats(-50, 50), dy=st.floats(-50, 50))
def test_beta_is_the_rms_radius_and_translation_invariant(n, dx, dy):
    f = make("circle", n, 1.0)
    shifted = from_offsets("c", f.offsets + np.array([dx, dy]))
    assert shifted.beta == pytest.approx(f.beta)
    # a regular polygon's RMS radius is its circumradius
    assert f.beta == pytest.approx(1.0 / (2 * math.sin(math.pi / n)), rel=1e-9)
    assert f.beta != pytest.approx(float(np.std(f.offsets)))  # the flat np.std METHOD.md warns about


def test_validate_names_the_pair_and_condition_when_too_close():
    f = from_offsets("tight", [[0, 0], [0.8, 0], [0, 2]])
    with pytest.raises(ValueError, match=r"agents 0 and 1 are 0\.800 m apart.*condition 1"):
        validate(f, SAFETY, ROBOT)


def test_validate_rejects_shared_slots_and_pairs_beyond_the_proximity_radius():
    with pytest.raises(ValueError, match="share a slot"):
        validate(from_offsets("dup", [[0, 0], [1, 0], [1, 0]]), SAFETY, ROBOT)
    with pytest.raises(ValueError, match="condition 2"):
        validate(from_offsets("far", [[0, 0], [25, 0]]), SAFETY, ROBOT)


def test_scaled_copies_keep_pairs_above_the_pair_safety_distance():
    f = make("rectangle", 6, 1.0)
    scales = scales_for(f, SAFETY, ROBOT, min_scale=0.3, count=4)
    assert scales[0] == 1.0 and len(scales) == 4
    for s in scales[1:]:
        g = f.scaled(s)
        assert g.scale == pytest.approx(s)
        assert g.min_pair_distance() > SAFETY.pair_min(ROBOT)
        validate(g, SAFETY, ROBOT)
    with pytest.raises(ValueError, match="scaled copies"):
        validate(f.scaled(0.5), SAFETY, ROBOT)


def test_pair_safety_distance_covers_the_robot_box_diagonal():
    # the paper's d_s = 0.5 m is below the 0.631 m diagonal of its own robot boxes
    assert SAFETY.pair_min(ROBOT) == pytest.approx(math.hypot(0.435, 0.456))


def test_bad_shape_requests_say_what_is_wrong():
    with pytest.raises(ValueError, match="unknown formation shape 'blob'"):
        make("blob", 4)
    with pytest.raises(ValueError, match="n >= 2"):
        make("circle", 1)
    with pytest.raises(ValueError, match="shape"):
        Formation("x", np.zeros((3, 3)))
