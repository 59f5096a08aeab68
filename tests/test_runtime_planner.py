"""Planner: trapezoid profile bounds, fused segment IK == the reference IK, segment semantics of the motions."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_proto.profile import load_profile
from runtime import kinematics as K
from runtime.planner import PEN_UP_Z, STREAM_PERIOD_S, Planner, clip_to_box, trapezoid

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


# --- the fused per-step fast path, pinned to the plain implementations ---------------------------------------

# geometries / boxes that also exercise the error paths: a short arm that cannot reach the top of the box,
# the mirrored elbow branch, and tightened limits that refuse part of the box
_NARROW = K.ArmGeometry(GEOM.upper_mm, GEOM.fore_mm, GEOM.elbow_branch,
                        K.Limits(GEOM.shoulder.min_deg + 20, GEOM.shoulder.max_deg - 20),
                        K.Limits(GEOM.elbow.min_deg + 15, GEOM.elbow.max_deg - 15),
                        K.Limits(GEOM.pen.min_deg + 5, GEOM.pen.max_deg))
_CASES = [(GEOM, BOX), (_NARROW, BOX),
          (K.ArmGeometry(GEOM.upper_mm, GEOM.fore_mm, "left", K.Limits(-179, 179), K.Limits(-170, 170), GEOM.pen), BOX),
          (K.ArmGeometry(100.0, 100.0, "right", K.Limits(-10, 179), K.Limits(-150, 150), K.Limits(0, 90)),
           dataclasses.replace(BOX, center_mm=(0.0, 180.0)))]


def _outcome(fn, *args):
    """(result, None) or (None, (error type, message)) of a planning call fn(*args)."""
    try:
        return fn(*args), None
    except K.KinematicsError as e:
        return None, (type(e), str(e))


@settings(max_examples=300, deadline=None)
@given(st.integers(0, len(_CASES) - 1), st.tuples(st.floats(0, 28), st.floats(0, 28), st.floats(0, 5)),
       st.tuples(st.floats(0, 28), st.floats(0, 28), st.floats(-1, 6)),
       st.tuples(st.floats(-10, 100), st.floats(-100, 100), st.floats(0, 90)),
       st.sampled_from([20.0, 80.0, 250.0]), st.sampled_from([300.0, 800.0, 4000.0]))
def test_fused_step_equals_pen_move_then_segment(case, p0, p1, joints, speed, accel) -> None:
    """Planner.step plans pen move + segment in one buffer; it must give exactly what the two plain calls give
    (values, ticks, durations, ends, paper waypoints) and the same typed error with the same message."""
    g, box = _CASES[case]
    pl = Planner(g, box, speed_mm_s=speed, accel_mm_s2=accel)
    cur = np.array(joints)
    got, got_err = _outcome(lambda: pl.step(p0, p1, 3, cur, p0))
    ref, ref_err = _outcome(lambda: [pl.pen_move(cur, np.array(p0), float(p1[2]), 3),
                                     pl.segment(np.array(p0), np.array(p1), 3)])
    assert got_err == ref_err
    if ref is None:
        return
    assert len(got) == len(ref) == 2
    for m, r in zip(got, ref, strict=True):
        assert (m.kind, m.point_index, m.setpoints, m.duration_s) == (r.kind, r.point_index, r.setpoints, r.duration_s)
        assert np.array_equal(m.joints_deg, r.joints_deg) and np.array_equal(m.ticks, r.ticks)
        assert m.ticks.dtype == np.int64 and np.array_equal(m.end, r.end) and np.array_equal(m.paper, r.paper)


def _reference_trapezoid(length: float, v: float, a: float, period: float) -> np.ndarray:
    """The profile written the plain way: each sample's phase chosen by np.where."""
    if length <= 1e-9:
        return np.ones(1)
    if length >= v * v / a:
        ta, tt, vt = v / a, 2 * v / a + (length - v * v / a) / v, v
    else:
        ta = math.sqrt(length / a)
        tt, vt = 2 * ta, a * ta
    n = max(1, math.ceil(tt / period - 1e-9))
    t = np.arange(1, n + 1) * period
    s = np.where(t <= ta, 0.5 * a * t * t / length,
                 np.where(t <= tt - ta, (0.5 * a * ta * ta + vt * (t - ta)) / length,
                          1.0 - 0.5 * a * (tt - t) ** 2 / length))
    s[-1] = 1.0
    return s


def test_fast_path_ticks_equal_a_straightforward_reference_on_random_segments() -> None:
    """Over many random segments (every geometry above): the fast path's waypoints are the reference profile's,
    IK'd by paper_to_joints (inverse + check_limits) and rounded by deg_to_ticks, tick for tick; and whenever
    the reference refuses a waypoint the fast path refuses the step too (it checks the whole line, so it
    may refuse more: a limit crossed between waypoints or at the segment's start)."""
    rng = np.random.default_rng(7)
    compared = refused = 0
    for _ in range(3000):
        g, box = _CASES[int(rng.integers(len(_CASES)))]
        speed, accel = float(rng.choice([20.0, 80.0, 250.0])), float(rng.choice([300.0, 800.0, 4000.0]))
        pl = Planner(g, box, speed_mm_s=speed, accel_mm_s2=accel)
        p0 = tuple(rng.uniform([0, 0, 0], [28, 28, 5]).tolist())
        p1 = tuple(rng.uniform([0, 0, 0], [28, 28, 5]).tolist())
        cur = np.array([rng.uniform(-10, 100), rng.uniform(-100, 100), rng.uniform(g.pen.min_deg, g.pen.max_deg)])
        got, _ = _outcome(pl.step, p0, p1, 1, cur, p0)
        f = _reference_trapezoid(math.hypot(p1[0] - p0[0], p1[1] - p0[1]) * box.mm_per_unit, speed, accel,
                                 STREAM_PERIOD_S)
        ref, ref_err = _outcome(K.paper_to_joints, g, box, p0[0] + f * (p1[0] - p0[0]), p0[1] + f * (p1[1] - p0[1]),
                                p1[2])
        if ref is None:
            assert got is None, f"reference refused ({ref_err}) but the fast path planned {p0} -> {p1}"
            refused += 1
            continue
        if got is None:
            continue
        seg = got[1]
        assert seg.ticks.shape == ref.shape
        assert np.allclose(seg.joints_deg, ref, atol=1e-9, rtol=0)
        assert np.array_equal(seg.ticks, K.deg_to_ticks(ref))
        compared += 1
    assert compared > 1000 and refused > 100  # both outcomes were exercised


@settings(max_examples=200, deadline=None)
@given(st.tuples(st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.sampled_from([-0.0, 0.0, 28.0, 5.0])),
                 st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.sampled_from([-0.0, 0.0, 28.0])),
                 st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.sampled_from([-0.0, 0.0, 5.0]))))
def test_clip_to_box_is_min_max_clipping(q) -> None:
    got = clip_to_box(q)
    want = (min(max(q[0], 0.0), 28.0), min(max(q[1], 0.0), 28.0), min(max(q[2], 0.0), 5.0))
    for a, b in zip(got, want, strict=True):
        assert type(a) is float and (a == b and math.copysign(1, a) == math.copysign(1, b) or (a != a and b != b))


def test_changing_a_planner_parameter_after_construction_takes_effect() -> None:
    """The fast path's per-planner constants are re-derived when a parameter changes."""
    pl = Planner(GEOM, BOX)
    home = np.array([PROFILE.shoulder.home_deg, PROFILE.elbow.home_deg, PROFILE.pen_joint.home_deg])
    at = pl.place(home, np.array([5.0, 5.0, 1.0])).joints_deg[-1]
    slow = pl.step((5.0, 5.0, 1.0), (20.0, 5.0, 1.0), 1, at, None)
    pl.speed = 2 * pl.speed
    fast = pl.step((5.0, 5.0, 1.0), (20.0, 5.0, 1.0), 1, at, None)
    assert fast[1].setpoints < slow[1].setpoints
    assert fast[1].setpoints == len(trapezoid(15.0 * BOX.mm_per_unit, pl.speed, pl.accel))


def _curved(p0, p1, bend: float) -> np.ndarray:
    """A 5-point path p0 -> p1 bowed sideways by `bend` paper units (a stand-in for a Catmull-Rom segment)."""
    u = np.linspace(0.0, 1.0, 5)[:, None]
    a, b = np.asarray(p0[:2], float), np.asarray(p1[:2], float)
    normal = np.array([a[1] - b[1], b[0] - a[0]])
    path = a + u * (b - a) + bend * np.sin(np.pi * u) * normal / max(np.hypot(*normal), 1e-9)
    path[0], path[-1] = a, b
    return path


@settings(max_examples=300, deadline=None)
@given(st.integers(0, len(_CASES) - 1), st.tuples(st.floats(0, 28), st.floats(0, 28), st.floats(0, 5)),
       st.tuples(st.floats(0, 28), st.floats(0, 28), st.floats(-1, 6)), st.floats(-6, 6),
       st.tuples(st.floats(-10, 100), st.floats(-100, 100), st.floats(0, 90)))
def test_fused_curved_step_equals_pen_move_then_path_segment_and_reference_ik(case, p0, p1, bend, joints) -> None:
    """Planner.step with a path plans pen move + path in one buffer: exactly pen_move + path_segment (values,
    ticks, ends, waypoints, the same typed error), and the path's joints are the reference IK's."""
    g, box = _CASES[case]
    pl = Planner(g, box)
    cur, path = np.array(joints), _curved(p0, p1, bend)
    got, got_err = _outcome(lambda: pl.step(p0, p1, 3, cur, p0, path))
    ref, ref_err = _outcome(lambda: [pl.pen_move(cur, np.array(p0), float(p1[2]), 3),
                                     pl.path_segment(path, float(p1[2]), 3)])
    assert got_err == ref_err
    if ref is None:  # the reference IK refuses the same path (typed, if not word for word)
        pen, ref_ik = _outcome(lambda: pl.pen_move(cur, np.array(p0), float(p1[2]), 3))
        if ref_ik is None:
            z = float(p1[2])
            assert _outcome(lambda: K.paper_to_joints(g, box, path[:, 0], path[:, 1], min(max(z, 0.0), 5.0)))[1]
        return
    for m, r in zip(got, ref, strict=True):
        assert (m.kind, m.setpoints, m.duration_s) == (r.kind, r.setpoints, r.duration_s)
        assert np.array_equal(m.joints_deg, r.joints_deg) and np.array_equal(m.ticks, r.ticks)
        assert np.array_equal(m.end, r.end) and np.array_equal(m.paper, r.paper)
    seg = got[1]
    assert np.array_equal(seg.path, path)
    ref_j = K.paper_to_joints(g, box, seg.paper[:, 0], seg.paper[:, 1], seg.paper[0, 2].clip(0, 5))
    assert np.allclose(seg.joints_deg, ref_j, atol=1e-9)
    assert np.array_equal(seg.ticks, K.deg_to_ticks(ref_j))
