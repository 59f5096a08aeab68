"""Analytic IK/FK of the writing arm: round trip across the box, refusals, limits (property test)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_proto.profile import load_profile
from runtime import kinematics as K

PROFILE = load_profile()
GEOM = K.ArmGeometry.from_profile(PROFILE)
BOX = PROFILE.box


def test_fk_of_ik_is_identity_across_the_box() -> None:
    u = np.linspace(0.0, 28.0, 57)
    xx, yy = np.meshgrid(u, u)
    q = K.paper_to_joints(GEOM, BOX, xx, yy, 2.0)
    bx, by = K.paper_to_board(BOX, xx, yy)
    fx, fy = K.forward(GEOM, q[..., 0], q[..., 1])
    assert np.abs(fx - bx).max() < 1e-9 and np.abs(fy - by).max() < 1e-9
    # the fixed branch: elbow angle keeps one sign across the whole box (no flips mid-stroke)
    assert (q[..., 1] > 0).all()


def test_paper_to_board_matches_profile_scalar_definition() -> None:
    for x, y in [(0, 0), (28, 0), (14, 14), (3.5, 27.25)]:
        assert np.allclose(K.paper_to_board(BOX, x, y), BOX.paper_to_board(x, y))


def test_left_branch_also_round_trips_and_mirrors_the_elbow() -> None:
    left = dataclasses.replace(GEOM, elbow_branch="left", elbow=K.Limits(-150, 150),
                               shoulder=K.Limits(-180, 179.9))
    bx, by = np.array([10.0, -20.0]), np.array([120.0, 150.0])
    q1r, q2r = K.inverse(GEOM, bx, by)
    q1l, q2l = K.inverse(left, bx, by)
    assert np.allclose(q2l, -q2r)
    assert np.allclose(K.forward(left, q1l, q2l), (bx, by))


@pytest.mark.parametrize("point", [(0.0, 200.5), (150.0, 150.0), (-300.0, 0.0)])
def test_unreachable_points_are_refused(point) -> None:
    with pytest.raises(K.UnreachableError, match="reaches"):
        K.inverse(GEOM, [point[0]], [point[1]])


def test_point_at_the_shoulder_needs_a_folded_elbow_and_is_refused() -> None:
    # Equal links reach the shoulder axis only fully folded (180 deg), beyond the elbow's 150.
    with pytest.raises(K.KinematicsError):
        q1, q2 = K.inverse(GEOM, [0.0], [0.5])
        K.check_limits(GEOM, q1, q2, 0.0)


def test_joint_limit_violation_is_refused_not_clipped() -> None:
    # Reachable (160 mm) but the shoulder would need about -50 deg (limit -10): must raise, not clip.
    bx, by = 120.0, -105.0
    q1, q2 = K.inverse(GEOM, bx, by)
    assert not GEOM.shoulder.min_deg <= float(q1) <= GEOM.shoulder.max_deg
    with pytest.raises(K.JointLimitError, match="shoulder"):
        K.check_limits(GEOM, q1, q2, 10.0)


def test_box_fit_check_detects_a_box_outside_the_reach() -> None:
    assert K.box_fits(GEOM, BOX) is None
    far = dataclasses.replace(BOX, center_mm=(0.0, 185.0))
    msg = K.box_fits(GEOM, far)
    assert msg is not None and "does not fit" in msg


def test_pen_angle_is_linear_in_z_and_matches_profile() -> None:
    for z in (0.0, 1.0, 4.0, 5.0):
        assert K.pen_deg(GEOM, z) == pytest.approx(PROFILE.pen_z_to_deg(z))


def test_limits_outside_the_tick_range_are_refused_at_construction() -> None:
    with pytest.raises(K.KinematicsError, match="tick range"):
        dataclasses.replace(GEOM, shoulder=K.Limits(-10.0, 190.0))


def test_nan_pose_is_refused() -> None:
    with pytest.raises(K.JointLimitError, match="elbow"):
        K.check_limits(GEOM, [40.0], [float("nan")], [10.0])


def test_ticks_follow_contract() -> None:
    assert K.deg_to_ticks(0.0) == 2048
    assert K.deg_to_ticks(90.0) == 2048 + 1024
    assert K.deg_to_ticks(-180.0) == 0


@settings(max_examples=300, deadline=None)
@given(st.floats(-250, 250), st.floats(-250, 250), st.floats(-1, 6),
       st.sampled_from(["right", "left"]), st.floats(-60, 60), st.floats(20, 170))
def test_property_a_returned_pose_is_always_within_limits(bx, by, z, branch, smin, span) -> None:
    try:
        g = dataclasses.replace(GEOM, elbow_branch=branch, shoulder=K.Limits(smin, min(smin + span, 179.9)))
        q1, q2 = K.inverse(g, [bx], [by])
        qp = K.pen_deg(g, z)
        K.check_limits(g, q1, q2, qp)
    except K.KinematicsError:
        return  # refusing is always allowed
    assert g.shoulder.min_deg <= q1[0] <= g.shoulder.max_deg
    assert g.elbow.min_deg <= q2[0] <= g.elbow.max_deg
    assert g.pen.min_deg <= qp <= g.pen.max_deg
    assert np.allclose(K.forward(g, q1, q2), ([bx], [by]), atol=1e-6)
    assert 0 <= K.deg_to_ticks(q1[0]) <= 4095 and 0 <= K.deg_to_ticks(q2[0]) <= 4095
