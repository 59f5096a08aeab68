"""Coverage renderer and the camera -> 28x28 pipeline on synthetic perspective frames (real OpenCV, real ArUco)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from firmware_proto.profile import load_profile
from runtime import vision
from runtime.render import CoverageCanvas, render_trajectory

PROFILE = load_profile()
BOX = PROFILE.box
PEN = PROFILE.pen
TRAJ = np.array([[6, 5, 5], [21, 6, 1.0], [14, 15, 2.0], [21, 23, 0.5], [7, 22, 3.5], [10, 10, 4.5], [8, 12, 0.0]])


def test_single_segment_area_matches_capsule_area() -> None:
    c = CoverageCanvas(PEN)
    z = 1.0
    w = PEN.width_px(z)
    c.add_segment((6.0, 10.0), (20.0, 12.0), z)
    length = float(np.hypot(14.0, 2.0))
    expected = length * w + np.pi * (w / 2) ** 2
    assert c.image().sum() == pytest.approx(expected, rel=0.03)


def test_pen_up_segment_leaves_no_ink_and_first_point_only_places() -> None:
    img = render_trajectory(np.array([[3, 3, 0.0], [20, 20, PEN.contact_z]]), PEN)
    assert img.sum() == 0.0
    img2 = render_trajectory(np.array([[3, 3, 5.0], [20, 20, 0.0]]), PEN)
    assert img2[3, 3] > 0.5 and img2[20, 20] > 0.5 and img2.max() <= 1.0


def test_renderer_agrees_with_trainer_data_rasteriser() -> None:
    # trainer/data/render.py wraps CoverageCanvas with a width callable instead of a Pen: same numbers
    tr = pytest.importorskip("trainer.data.render")
    ours = render_trajectory(TRAJ, PEN, supersample=4)
    theirs = tr.render_points(TRAJ, PEN.width_px, supersample=4)
    assert np.abs(ours - theirs).max() < 1e-6


def test_marker_corners_sit_diagonally_outside_the_box_corners() -> None:
    """`WritingBox.marker_corners_mm` (the one layout camera and vision share): upright squares of the
    marker size, one corner on each box corner (gap 0), the rest outside the box; a gap moves them out."""
    m = BOX.marker_size_mm
    layout = BOX.marker_corners_mm()
    assert list(layout) == list(BOX.marker_ids)
    on_box = (2, 3, 0, 1)  # ArUco corner index on the box's TL, TR, BR, BL corner
    for mid, k, box_corner in zip(BOX.marker_ids, on_box, BOX.corners_mm(), strict=True):
        c = np.array(layout[mid])
        assert np.allclose(c[k], box_corner)
        # printed upright: TL -> TR is +x, TL -> BL is -y (image down = toward the base), side = marker size
        assert np.allclose(c[1] - c[0], (m, 0)) and np.allclose(c[3] - c[0], (0, -m))
        assert np.allclose(c[2], c[1] + c[3] - c[0])
        paper = np.array([BOX.board_to_paper(*p) for p in c])
        eps = 1e-9
        assert ((paper <= eps) | (paper >= 28 - eps)).any(axis=1).all()  # no corner strictly inside the box
    gapped = BOX.marker_corners_mm(gap_mm=3.0)
    for mid, k, box_corner in zip(BOX.marker_ids, on_box, BOX.corners_mm(), strict=True):
        assert np.allclose(np.abs(np.array(gapped[mid][k]) - box_corner), (3.0, 3.0))
    assert all(np.array_equal(vision.marker_layout_mm(BOX)[mid], np.array(c)) for mid, c in layout.items())


def _synthetic_frame(board_ink: np.ndarray, px_per_mm: float = 4.0) -> tuple[np.ndarray, np.ndarray]:
    """A top-down board image (markers + ink) warped by a perspective homography like a tilted webcam."""
    layout = vision.marker_layout_mm(BOX)
    allc = np.concatenate(list(layout.values()))
    x0, y1 = allc[:, 0].min() - 15, allc[:, 1].max() + 15
    w = int((allc[:, 0].max() + 15 - x0) * px_per_mm)
    h = int((y1 - allc[:, 1].min() + 15) * px_per_mm)

    def to_px(bx, by):
        return (bx - x0) * px_per_mm, (y1 - by) * px_per_mm

    img = np.full((h, w), 235, np.uint8)
    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, BOX.marker_dict))
    for mid, c in layout.items():
        tl = np.array(to_px(*c[0]))
        side = int(round(BOX.marker_size_mm * px_per_mm))
        m = cv2.aruco.generateImageMarker(d, mid, side)
        r, cc = int(round(tl[1])), int(round(tl[0]))
        img[r:r + side, cc:cc + side] = m
    # paste the 280x280 ink mask into the box region
    bx0, by0 = to_px(*BOX.paper_to_board(0, 0))
    bx1, by1 = to_px(*BOX.paper_to_board(28, 28))
    ink = cv2.resize(board_ink.astype(np.uint8), (int(round(bx1 - bx0)), int(round(by1 - by0))),
                     interpolation=cv2.INTER_NEAREST).astype(bool)
    sub = img[int(round(by0)):int(round(by0)) + ink.shape[0], int(round(bx0)):int(round(bx0)) + ink.shape[1]]
    sub[ink] = 30
    # white margin so the outer markers have a quiet zone, then a perspective tilt
    src = np.float32([[0, 0], [w, 0], [w, h], [0, h]])
    dst = np.float32([[60, 40], [w - 20, 70], [w + 10, h + 30], [30, h + 10]])
    H = cv2.getPerspectiveTransform(src, dst)
    frame = cv2.warpPerspective(img, H, (w + 60, h + 80), flags=cv2.INTER_LINEAR, borderValue=235)
    return cv2.cvtColor(frame, cv2.COLOR_GRAY2BGR), H


def test_vision_recovers_rendered_ink_through_perspective() -> None:
    canvas = CoverageCanvas(PEN)
    for i in range(1, len(TRAJ)):
        canvas.add_segment(TRAJ[i - 1, :2], TRAJ[i, :2], TRAJ[i, 2])
    frame, _ = _synthetic_frame(canvas.mask)
    bv = vision.BoardVision(BOX)
    res = bv.process(frame)
    assert res.markers_seen == (0, 1, 2, 3)
    assert res.image.shape == (28, 28) and res.image.dtype == np.float32
    ref = canvas.image()
    corr = np.corrcoef(res.image.ravel(), ref.ravel())[0, 1]
    assert corr > 0.95, corr
    assert abs(res.image.sum() - ref.sum()) / ref.sum() < 0.1


def test_blank_board_is_blank_and_hidden_markers_reuse_last_homography() -> None:
    frame, _ = _synthetic_frame(np.zeros((280, 280), bool))
    bv = vision.BoardVision(BOX)
    assert bv.process(frame).image.max() == 0.0
    grey = cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
    blank = np.full_like(grey, 235)
    res = bv.process(blank)
    assert res.reused_homography and res.markers_seen == ()
    with pytest.raises(vision.VisionError, match="markers not found"):
        vision.BoardVision(BOX).process(blank)


def _ink_on_whiteboard(traj: np.ndarray):
    """hil_sim's whiteboard inked along the exact commanded segments (no arm dynamics)."""
    from hil_sim.board import Whiteboard

    wb = Whiteboard(PROFILE)
    for i in range(1, len(traj)):
        a, b, z = traj[i - 1, :2], traj[i, :2], traj[i, 2]
        if PEN.width_px(z) > 0:
            for t in np.linspace(0.0, 1.0, 400):
                x, y = a + t * (b - a)
                wb.sample(*BOX.paper_to_board(x, y), z)
        wb.lift()
    return wb


def test_virtual_camera_frame_matches_renderer_and_marker_layout() -> None:
    """The emulator's camera (perspective, distortion, blur, noise, JPEG) through our vision vs the renderer.

    Measure: Pearson correlation of the two 28x28 images and soft IoU (sum min / sum max). Threshold:
    corr >= 0.88 and IoU >= 0.65; marker corners within 0.6 paper units of our layout after the homography.
    """
    cam_mod = pytest.importorskip("hil_sim.camera")
    wb = _ink_on_whiteboard(TRAJ)
    cam = cam_mod.VirtualCamera(PROFILE, wb, seed=3)
    frame = cv2.imdecode(np.frombuffer(cam.jpeg(cam.render(wb.snapshot())), np.uint8), cv2.IMREAD_COLOR)
    bv = vision.BoardVision(BOX)
    res = bv.process(frame)
    assert res.markers_seen == (0, 1, 2, 3)
    grey = cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
    layout = vision.marker_layout_paper(BOX)
    for mid, corners in bv.find_markers(grey).items():
        mapped = cv2.perspectiveTransform(corners[None], bv.homography)[0] / vision.PX_PER_UNIT
        assert np.abs(mapped - layout[mid]).max() < 0.6, (mid, mapped, layout[mid])
    ref = render_trajectory(TRAJ, PEN)
    corr = np.corrcoef(res.image.ravel(), ref.ravel())[0, 1]
    iou = np.minimum(res.image, ref).sum() / np.maximum(res.image, ref).sum()
    assert corr >= 0.88 and iou >= 0.65, (corr, iou)


def test_canvas_without_pen_takes_explicit_radii_only() -> None:
    c = CoverageCanvas(None, supersample=4)
    c.add_capsule((10.0, 10.0), (10.0, 10.0), 2.0)  # a dot: a disc of radius 2
    assert c.image().sum() == pytest.approx(np.pi * 4.0, rel=0.05)
    with pytest.raises(ValueError, match="needs a pen"):
        c.add_segment((1.0, 1.0), (5.0, 5.0), 0.0)


def test_incremental_image_equals_full_pooling() -> None:
    from runtime.render import pool_coverage

    c = CoverageCanvas(PEN)
    rng = np.random.default_rng(0)
    for _ in range(12):
        a, b = rng.uniform(-2, 30, 2), rng.uniform(-2, 30, 2)
        c.add_segment(a, b, rng.uniform(0, 4))
        assert np.array_equal(c.image(), pool_coverage(c.mask, 10))


def test_marker_search_falls_back_to_whole_frame_when_the_camera_moved() -> None:
    frame, _ = _synthetic_frame(np.zeros((280, 280), bool))
    bv = vision.BoardVision(BOX)
    assert bv.process(frame).markers_seen == (0, 1, 2, 3)
    roi = bv._roi
    h, w = frame.shape[:2]
    moved = np.full((h + 300, w + 300, 3), 235, np.uint8)
    moved[300:, 300:] = frame  # the whole view shifted down-right, beyond the remembered region
    res = bv.process(moved)
    assert res.markers_seen == (0, 1, 2, 3) and not res.reused_homography
    assert bv._roi != roi
