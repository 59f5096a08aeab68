"""Planner: trapezoid profile bounds, fused segment IK == the reference IK, segment semantics of the motions."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_proto.profile import load_profile
from runtime import kinematics as K
from runtime.planner import PEN_UP_Z, STREAM_PERIOD_S, Planner, trapezoid

PROFILE = load_profile()
GEOM = K.ArmGeometry.from_profile(PROFILE)
BOX = PROFILE.box


@settings(max_examples=200, deadline=None)
@given(st.floats(0.0, 200.0), st.floats(5.0, 300.0), st.floats(100.0, 5000.0))
def test_trapezoid_is_monotone_ends_at_target_and_respects_speed_and_accel(length, v, a) -> None:
    f = trapezoid(length, v, a)
    assert f[-1] == 1.0 and (np.diff(f) >= -1e-12).all() and (f > 0).all()
    if length > 0:
        s = np.concatenate([[0.0], f * length])
        vel = np.diff(s) / STREAM_PERIOD_S
        assert vel.max() <= v * 1.0001 + 1e-9
        # velocity changes by at most a * dt between samples (plus the last-sample snap)
        assert np.abs(np.diff(vel[:-1])).max(initial=0.0) <= a * STREAM_PERIOD_S * 1.01 + 1e-6


@settings(max_examples=200, deadline=None)
@given(st.floats(0, 28), st.floats(0, 28), st.floats(0, 28), st.floats(0, 28), st.floats(0, 5))
def test_fused_segment_ik_equals_reference_ik(x0, y0, x1, y1, z) -> None:
    pl = Planner(GEOM, BOX)
    m = pl.segment(np.array([x0, y0, 2.0]), np.array([x1, y1, z]), 1)
    ref = K.paper_to_joints(GEOM, BOX, m.paper[:, 0], m.paper[:, 1], z)
    assert np.allclose(m.joints_deg, ref, atol=1e-9)
    assert np.array_equal(m.ticks, K.deg_to_ticks(ref))
    assert np.allclose(m.paper[-1], [x1, y1, z])
    # the straight line is straight in the board frame: FK of every waypoint lies on it
    bx, by = K.forward(GEOM, m.joints_deg[:, 0], m.joints_deg[:, 1])
    px, py = K.board_to_paper(BOX, bx, by)
    assert np.allclose(px, m.paper[:, 0], atol=1e-6) and np.allclose(py, m.paper[:, 1], atol=1e-6)


def test_segment_through_unreachable_region_is_refused_before_any_setpoint() -> None:
    far = K.ArmGeometry(100.0, 100.0, "right", K.Limits(-10, 179), K.Limits(-150, 150), K.Limits(0, 90))
    import dataclasses

    box = dataclasses.replace(BOX, center_mm=(0.0, 180.0))  # the box's top edge is 208 mm out
    with pytest.raises(K.UnreachableError):
        Planner(far, box).segment(np.array([14.0, 27.0, 2.0]), np.array([14.0, 0.0, 2.0]), 1)


def test_step_semantics_place_pen_up_then_pen_then_line() -> None:
    pl = Planner(GEOM, BOX)
    home = np.array([PROFILE.shoulder.home_deg, PROFILE.elbow.home_deg, PROFILE.pen_joint.home_deg])
    first = pl.step(None, np.array([5.0, 6.0, 1.0]), 0, home, None)
    assert [m.kind for m in first] == ["place"]
    assert np.allclose(first[-1].joints_deg[:, 2], K.pen_deg(GEOM, PEN_UP_Z))  # pen up all the way
    assert np.allclose(first[-1].paper[-1, :2], [5.0, 6.0], atol=1e-6)
    second = pl.step(np.array([5.0, 6.0, 1.0]), np.array([20.0, 6.0, 1.5]), 1, first[-1].joints_deg[-1],
                     np.array([5.0, 6.0, 1.0]))
    assert [m.kind for m in second] == ["pen", "segment"]
    pen, seg = second
    assert np.allclose(pen.joints_deg[:, :2], first[-1].joints_deg[-1, :2])  # pen changes in place
    assert pen.joints_deg[-1, 2] == pytest.approx(float(K.pen_deg(GEOM, 1.5)))
    assert np.allclose(seg.joints_deg[:, 2], K.pen_deg(GEOM, 1.5))


@settings(max_examples=150, deadline=None)
@given(st.lists(st.tuples(st.floats(0, 28), st.floats(0, 28), st.floats(0, 5)), min_size=2, max_size=9),
       st.floats(5.0, 300.0))
def test_property_every_streamed_setpoint_is_within_the_joint_limits(points, speed) -> None:
    """Whatever the GRU samples inside the box, no setpoint of any planned motion leaves the limits."""
    pl = Planner(GEOM, BOX, speed_mm_s=speed)
    joints = np.array([PROFILE.shoulder.home_deg, PROFILE.elbow.home_deg, PROFILE.pen_joint.home_deg])
    prev = None
    lims = [(j.min_deg, j.max_deg) for j in PROFILE.joints]
    tick_lims = [tuple(K.deg_to_ticks([lo, hi])) for lo, hi in lims]
    for i, q in enumerate(points):
        for m in pl.step(prev, q, i, joints, prev):
            for j, (lo, hi) in enumerate(lims):
                assert (m.joints_deg[:, j] >= lo).all() and (m.joints_deg[:, j] <= hi).all()
                assert (m.ticks[:, j] >= tick_lims[j][0]).all() and (m.ticks[:, j] <= tick_lims[j][1]).all()
            joints = m.joints_deg[-1]
        prev = q
