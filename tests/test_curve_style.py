"""Round strokes and per-sample style: one curve definition in writer, renderer and planner; the style's
transform, its inverse and the camera mapping; limit checks on every curve waypoint; the lag schedule."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch

from firmware_proto.profile import load_profile
from runtime import kinematics as K
from runtime.curve import Curve, CurveError, inked_mask, segment_path, spline, trajectory_paths
from runtime.planner import Planner
from runtime.render import CoverageCanvas, render_trajectory
from runtime.style import Style, StyleDistribution, StyleError, measure
from runtime.vision import CanonicalView, canonical_image
from trainer import native
from trainer.writer import BatchCanvas, WriterConfig, render_batch

PROFILE = load_profile()
GEOM = K.ArmGeometry.from_profile(PROFILE)
BOX = PROFILE.box
CR = Curve("catmull-rom", 6)
# a 0-like loop with a pen lift into a second stroke (z >= contact 4.0 lifts)
POINTS = np.array([[14, 5, 5], [8, 9, 2], [8, 19, 2], [14, 23, 2.5], [20, 18, 2], [19, 8, 2], [14, 5, 4.5],
                   [10, 12, 4.5], [18, 12, 1.5]], dtype=np.float64)


def test_spline_passes_through_its_knots_and_phantoms_follow_the_stroke() -> None:
    ink = inked_mask(POINTS, 4.0)
    assert ink.tolist() == [False, True, True, True, True, True, False, False, True]
    for i in (1, 2, 5, 8):
        p = segment_path(POINTS, ink, i, CR)
        assert p.shape == (7, 2)
        np.testing.assert_array_equal(p[0], POINTS[i - 1, :2])
        np.testing.assert_array_equal(p[-1], POINTS[i, :2])
    # interior segments really bend; a two-point stroke (phantoms on both sides) is the straight chord
    assert np.abs(np.diff(segment_path(POINTS, ink, 3, CR), axis=0)).std() > 0.1
    line = segment_path(POINTS, ink, 8, CR)
    chord = POINTS[7, :2] + np.linspace(0, 1, 7)[:, None] * (POINTS[8, :2] - POINTS[7, :2])
    np.testing.assert_allclose(line, chord, atol=1e-9)
    assert [i for i, _ in trajectory_paths(POINTS, 4.0, CR)] == [1, 2, 3, 4, 5, 8]


def test_same_points_give_the_same_path_in_writer_renderer_planner_to_1e6() -> None:
    ink = inked_mask(POINTS, 4.0)
    planner = Planner(GEOM, BOX)
    for i, ref in trajectory_paths(POINTS, 4.0, CR):
        # the writer evaluates the very same function on torch tensors (float64 here)
        t = torch.from_numpy(POINTS)
        w = segment_path(t, inked_mask(t, 4.0), i, CR).numpy()
        np.testing.assert_allclose(w, ref, atol=1e-9, rtol=0)
        # the planner: the motion carries that path and every waypoint lies on it
        m = planner.step(POINTS[i - 1], POINTS[i], i, GEOM_HOME, None, path=segment_path(POINTS, ink, i, CR))[-1]
        np.testing.assert_array_equal(m.path, ref)
        assert _distance_to_polyline(m.paper[:, :2], ref).max() < 1e-6
        np.testing.assert_allclose(m.paper[-1, :2], POINTS[i, :2], atol=1e-12)
    if native.available():  # the C kernel's float32 copy of the formula
        lib = native.load()
        for i, ref in trajectory_paths(POINTS, 4.0, CR):
            p0, p1, p2, p3 = (np.asarray(v, np.float32) for v in _neighbours(POINTS, ink, i))
            out = np.zeros((CR.samples + 1) * 2, np.float32)
            lib.curve_path(np.concatenate([p0, p1, p2, p3]).ctypes.data, CR.samples, out.ctypes.data)
            assert np.abs(out.reshape(-1, 2) - ref).max() < 2e-5  # float32 rounding of coordinates up to 28


GEOM_HOME = np.array([0.0, 90.0, 80.0])


def _neighbours(points, ink, i):
    from runtime.curve import neighbours

    return neighbours(points, ink, i)


def _distance_to_polyline(pts: np.ndarray, poly: np.ndarray) -> np.ndarray:
    a, b = poly[:-1][None], poly[1:][None]
    d = b - a
    t = np.clip(((pts[:, None] - a) * d).sum(-1) / np.maximum((d * d).sum(-1), 1e-18), 0, 1)
    return np.linalg.norm(pts[:, None] - (a + t[..., None] * d), axis=-1).min(1)


def test_writer_and_renderer_ink_the_same_curve() -> None:
    pen = PROFILE.pen
    ref = render_trajectory(POINTS, pen, curve=CR)
    straight = render_trajectory(POINTS, pen)
    wcfg = WriterConfig(pen=pen, supersample=8, curve=CR)
    with torch.no_grad():
        w = render_batch(torch.from_numpy(POINTS.astype(np.float32))[None], wcfg)[0].numpy()
    assert np.abs(ref - straight).max() > 0.3  # the curve changes the ink ...
    assert np.abs(w - ref).mean() < 0.01 and np.abs(w - ref).max() < 0.2  # ... and both renderers agree on it
    # the incremental canvases: the renderer's add_path and the writer's draw_segment
    canvas = CoverageCanvas(pen)
    bc = BatchCanvas(1, wcfg)
    t = torch.from_numpy(POINTS.astype(np.float32))[None]
    for i, path in trajectory_paths(POINTS, pen.contact_z, CR):
        canvas.add_path(path, POINTS[i, 2])
        img = bc.draw_segment(t, inked_mask(t, pen.contact_z), i)[0].numpy()
    np.testing.assert_array_equal(canvas.image(), ref)
    np.testing.assert_allclose(img, w, atol=1e-6)


def test_limit_checks_see_every_curve_waypoint() -> None:
    """A shoulder limit between the chord's range and the curve's: the line passes, the curve is refused."""
    ink = inked_mask(POINTS, 4.0)
    tested = 0
    for i, path in trajectory_paths(POINTS, 4.0, CR):
        curve = K.paper_to_joints(GEOM, BOX, path[:, 0], path[:, 1], 2.0)[:, 0]
        f = np.linspace(0, 1, 200)[:, None]
        xy = POINTS[i - 1, :2] + f * (POINTS[i, :2] - POINTS[i - 1, :2])
        chord = K.paper_to_joints(GEOM, BOX, xy[:, 0], xy[:, 1], 2.0)[:, 0]
        lim = GEOM.shoulder
        if curve.max() > chord.max() + 0.05:
            lim = K.Limits(lim.min_deg, (curve.max() + chord.max()) / 2)
        elif curve.min() < chord.min() - 0.05:
            lim = K.Limits((curve.min() + chord.min()) / 2, lim.max_deg)
        else:
            continue
        planner = Planner(dataclasses.replace(GEOM, shoulder=lim), BOX)
        planner.segment(POINTS[i - 1], POINTS[i], i)  # the straight line is inside the limits
        with pytest.raises(K.JointLimitError):
            planner.path_segment(segment_path(POINTS, ink, i, CR), 2.0, i)
        tested += 1
    assert tested >= 2


def test_style_transform_and_inverse_round_trip() -> None:
    st = Style(log_height=0.1, slant=-0.3, log_width=-0.2)
    back = st.invert(st.apply(POINTS))
    np.testing.assert_allclose(back, POINTS, atol=1e-12)
    np.testing.assert_array_equal(st.apply(POINTS)[:, 2], POINTS[:, 2])
    assert Style().identity and not st.identity
    # the camera mapping: the styled ink, mapped back, is the canonical ink (up to resampling at 10 px/unit)
    pen = PROFILE.pen
    styled = st.apply(POINTS)
    canvas = CoverageCanvas(pen)
    for i, path in trajectory_paths(styled, pen.contact_z, CR):
        canvas.add_path(path, styled[i, 2])
    canon = render_trajectory(POINTS, pen, curve=CR)
    seen = canonical_image(canvas.mask, st)
    assert np.abs(seen - canon).mean() < 0.035  # what remains: the pen width is not styled
    assert np.abs(canvas.image() - canon).mean() > 3 * np.abs(seen - canon).mean()


def test_style_distribution_measure_sample_and_metadata() -> None:
    rng = np.random.default_rng(0)
    base = render_trajectory(POINTS, PROFILE.pen, curve=CR)
    imgs = []
    for _ in range(40):  # a known family: slanted and widened copies of one digit
        st = Style(0.0, rng.normal(0, 0.2), rng.normal(0, 0.1))
        c = CoverageCanvas(PROFILE.pen)
        q = st.apply(POINTS)
        for i, p in trajectory_paths(q, 4.0, CR):
            c.add_path(p, q[i, 2])
        imgs.append(c.image())
    dist = measure(np.array(imgs))
    sd = np.sqrt(np.diag(dist.cov))
    assert 0.12 < sd[1] < 0.3 and 0.05 < sd[2] < 0.16 and sd[0] < 0.05
    again = StyleDistribution.from_metadata(json.loads(json.dumps(dist.as_metadata())))
    np.testing.assert_allclose(again.cov, dist.cov, rtol=1e-5)
    draws = np.array([dataclasses.astuple(again.sample(rng)) for _ in range(400)])
    maha = np.sqrt(np.einsum("ni,ij,nj->n", draws, np.linalg.pinv(np.asarray(dist.cov)), draws))
    assert maha.max() < 2.5 + 1e-3 and maha.mean() > 1.0  # clipped at 2.5 sigma, not collapsed
    with pytest.raises(StyleError, match="3x3"):
        StyleDistribution(cov=((1.0, 0.0), (0.0, 1.0)))
    with pytest.raises(StyleError, match="needs"):
        measure(base[None])
    del base


def test_bad_curve_names_are_refused() -> None:
    with pytest.raises(CurveError, match="curve must be one of polyline, catmull-rom"):
        Curve("bezier")
    with pytest.raises(CurveError, match="1..64"):
        Curve("catmull-rom", 0)


def test_lag_schedule() -> None:
    assert [Curve().due(i, 4) for i in range(4)] == [[0], [1], [2], [3]]
    assert [CR.due(i, 4) for i in range(4)] == [[], [0], [1], [2, 3]]


def test_spline_of_coincident_points_is_finite() -> None:
    p = np.array([3.0, 4.0])
    out = spline(p, p, p, p + 1, np.linspace(0, 1, 5))
    assert np.isfinite(out).all()


def test_runtime_loop_writes_the_styled_curve_and_feeds_the_gru_the_canonical_view(tmp_path) -> None:
    """A format-2 model (curve + style) through the runtime loop on the renderer: what is inked is exactly the
    styled points' curve, each segment one step late, and the GRU's inputs are the canonical view."""
    from test_runtime_policy import CURVE_META, STYLE_META, write_step_model

    from runtime.loop import SampleRecord, SimulatedExecutor, write_sample
    from runtime.policy import load_policy

    write_step_model(tmp_path / "digit_3.onnx", 3, meta_over={"format_version": "2", "curve": CURVE_META,
                                                              "style": STYLE_META})
    pol = load_policy(tmp_path, 3)
    home = np.array([PROFILE.shoulder.home_deg, PROFILE.elbow.home_deg, PROFILE.pen_joint.home_deg])
    inputs = []
    step = pol.step

    def spy(image, h):
        inputs.append(np.array(image))
        return step(image, h)

    pol.step = spy
    ex = SimulatedExecutor(GEOM, PROFILE.pen, home)
    rec = write_sample(pol, Planner(GEOM, BOX), ex, PROFILE.pen, np.random.default_rng(5), SampleRecord(3, 0, 5, pol.k))
    pts = rec.points
    np.testing.assert_array_equal(rec.final.image, render_trajectory(pts, PROFILE.pen, curve=pol.info.curve))
    # the last input is the canonical view of segments 1..k-3 (lag 1: at step k-2 segment k-3 was drawn),
    # each along its curve with its real neighbours
    st = _style_of(pol, 5)
    canon = st.invert(pts)
    canvas = CoverageCanvas(PROFILE.pen)
    for i, path in trajectory_paths(canon, PROFILE.pen.contact_z, pol.info.curve):
        if i <= pol.k - 3:
            canvas.add_path(path, canon[i, 2])
    expect = canvas.image()
    assert np.abs(inputs[-1] - expect).mean() < 0.02
    assert np.abs(inputs[-1] - expect).mean() < 0.5 * np.abs(rec.final.image - expect).mean()
    assert [len(s.motions) > 0 for s in rec.steps][0] is False  # step 0 moves nothing: its placing waits a step


def _style_of(pol, seed):
    rng = np.random.default_rng(seed)
    pol.initial_hidden(rng)
    return pol.info.style.sample(rng)


def test_canonical_view_matches_the_full_warp_at_every_step() -> None:
    """vision.CanonicalView (the loop's incremental mapping) gives exactly canonical_image after each segment,
    for styles up to the extremes (strong slant, large and small scales), from the canvas's changed rectangle."""
    rng = np.random.default_rng(3)
    pen = PROFILE.pen
    styles = [Style(log_height=0.1, slant=-0.3, log_width=-0.2), Style(log_height=-0.4, slant=0.6, log_width=0.3)]
    styles += [Style(*rng.uniform([-0.5, -0.7, -0.5], [0.5, 0.7, 0.5])) for _ in range(6)]
    for st in styles:
        canvas = CoverageCanvas(pen)
        view = CanonicalView(st)
        assert np.array_equal(view.image(canvas.mask, canvas.take_changed()), canonical_image(canvas.mask, st))
        pts = np.c_[rng.uniform(0, 28, (12, 2)), rng.uniform(0, 2.5, 12)]
        for i, path in trajectory_paths(pts, pen.contact_z, CR):
            canvas.add_path(path, pts[i, 2])
            changed = canvas.take_changed()
            assert changed[0] < changed[1] and changed[2] < changed[3]
            assert np.array_equal(view.image(canvas.mask, changed), canonical_image(canvas.mask, st)), st
        assert canvas.take_changed() == (0, 0, 0, 0)  # nothing new: the view's copy is the answer
        assert np.array_equal(view.image(canvas.mask, (0, 0, 0, 0)), canonical_image(canvas.mask, st))
        assert np.array_equal(CanonicalView(st).image(canvas.mask), canonical_image(canvas.mask, st))
        canvas.clear()  # the erased ink is a change too
        assert np.array_equal(view.image(canvas.mask, canvas.take_changed()), canonical_image(canvas.mask, st))
        assert not view.image(canvas.mask, (0, 0, 0, 0)).any()
