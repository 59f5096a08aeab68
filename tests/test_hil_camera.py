"""The emulator's camera as an IP camera: cv2.VideoCapture and plain HTTP on 127.0.0.1.

After a stroke is written over the pty, a frame read with cv2.VideoCapture(snapshot URL) shows
the new ink where it was written (rectified with the host's own runtime.vision through the four
ArUco markers, which must all be detected); the MJPEG stream is readable by VideoCapture and by
a plain HTTP GET (multipart/x-mixed-replace with JPEG parts).
"""

from __future__ import annotations

import urllib.request

import cv2
import numpy as np
import pytest

from firmware_proto.link import open_link
from firmware_proto.profile import load_profile
from runtime import kinematics as K
from runtime.vision import BoardVision

# the camera server's own behaviour: no firmware takes part: on the Python device only
pytestmark = [pytest.mark.hil, pytest.mark.firmware("python")]
PROFILE = load_profile()
GEOM = K.ArmGeometry.from_profile(PROFILE)


def _grab(url: str) -> np.ndarray:
    cap = cv2.VideoCapture(url)
    try:
        ok, frame = cap.read()
    finally:
        cap.release()
    assert ok and frame is not None, f"cv2.VideoCapture could not read {url}"
    return frame


def _ticks(x: float, y: float, z: float) -> tuple[int, int, int]:
    return tuple(int(t) for t in K.deg_to_ticks(K.paper_to_joints(GEOM, PROFILE.box, x, y, z).reshape(3)))


def _wait_still(link) -> None:
    for _ in range(100):
        got = link.sync_read(122, 1, (1, 2, 3))
        if not any(v[0] for v in got.values()):
            return
    raise AssertionError("the arm never settled")


def test_snapshot_after_a_move_shows_the_new_ink(hil_module) -> None:
    hil = hil_module
    vision = BoardVision(PROFILE.box)
    before = vision.process(_grab(hil.camera))
    assert before.markers_seen == (0, 1, 2, 3)
    assert before.image.sum() < 1.0  # a clean board
    with open_link("serial", hil.serial, timeout_s=0.5) as link:
        assert link.read_field(PROFILE.bridge_id, "camera_url") == hil.camera
        for sid in (1, 2, 3):
            link.write_field(sid, "torque_enable", 1)
        link.stream_setpoints([_ticks(8.0, 14.0, 5.0)] * 40, 0.0)
        _wait_still(link)
        # a horizontal stroke across the middle of the box, pen pressed to z = 1.5
        stroke = [_ticks(8.0, 14.0, 1.5)] * 15 + [_ticks(8.0 + 12.0 * k / 60, 14.0, 1.5) for k in range(61)]
        link.stream_setpoints(stroke, 0.0)
        _wait_still(link)
        link.stream_setpoints([_ticks(20.0, 14.0, 5.0)] * 15, 0.0)
        _wait_still(link)
    after = vision.process(_grab(hil.camera))
    assert after.markers_seen == (0, 1, 2, 3)
    ink = after.image
    assert ink.sum() > 15.0, ink.sum()
    rows = ink.sum(axis=1)
    assert 12 <= int(np.argmax(rows)) <= 15  # the stroke is at paper y = 14
    cols = np.nonzero(ink[int(np.argmax(rows))] > 0.5)[0]
    assert cols.min() <= 9 and cols.max() >= 19, cols  # from x ~ 8 to x ~ 20
    assert ink[:8].sum() < 0.5 and ink[21:].sum() < 0.5  # nothing far from it


def test_stream_is_mjpeg_for_videocapture_and_plain_http(hil_module) -> None:
    hil = hil_module
    frame = _grab(hil.stream)
    assert frame.shape == (PROFILE.camera.height, PROFILE.camera.width, 3)
    with urllib.request.urlopen(hil.stream, timeout=5) as r:
        ctype = r.headers["Content-Type"]
        assert ctype.startswith("multipart/x-mixed-replace") and "boundary=" in ctype
        boundary = ctype.split("boundary=", 1)[1].encode()
        head = r.readline()
        assert head.strip() == b"--" + boundary
        headers = {}
        while (line := r.readline().strip()):
            k, _, v = line.decode().partition(":")
            headers[k.strip().lower()] = v.strip()
        assert headers["content-type"] == "image/jpeg"
        jpg = r.read(int(headers["content-length"]))
    img = cv2.imdecode(np.frombuffer(jpg, np.uint8), cv2.IMREAD_COLOR)
    assert img is not None and img.shape == frame.shape
    with urllib.request.urlopen(hil.camera, timeout=5) as r:
        assert r.headers["Content-Type"] == "image/jpeg"
        assert cv2.imdecode(np.frombuffer(r.read(), np.uint8), cv2.IMREAD_COLOR) is not None


def test_markers_sit_where_the_pinhole_model_puts_the_box_corners() -> None:
    """In-process: the ArUco corner on each box corner is found where `VirtualCamera.project` maps that
    corner (pose, intrinsics and distortion agree with the renderer), and every marker corner (the box's and
    the page's) sits where `DeviceProfile.markers_mm` (the one layout, also the host vision's) says."""
    from hil_sim.board import Whiteboard
    from hil_sim.camera import VirtualCamera

    board = Whiteboard(PROFILE)
    cam = VirtualCamera(PROFILE, board, seed=1)
    frame = cam.render(board.snapshot())
    det = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, PROFILE.box.marker_dict)),
                                  cv2.aruco.DetectorParameters())
    corners, ids, _ = det.detectMarkers(cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY))
    found = {int(i): c.reshape(4, 2) for c, i in zip(corners, ids.ravel(), strict=True)}
    assert sorted(found) == sorted(PROFILE.markers_mm) == [0, 1, 2, 3, 4, 5, 6, 7]  # the box's and the page's
    # ArUco corner order is TL, TR, BR, BL of the printed marker; the one on the box corner is the
    # marker's BR for the box's TL, BL for TR, TL for BR, TR for BL
    on_box = (2, 3, 0, 1)
    for mid, k, corner_mm in zip(PROFILE.box.marker_ids, on_box, PROFILE.box.corners_mm(), strict=True):
        u, v = cam.project(*corner_mm)
        assert np.hypot(*(found[mid][k] - (u, v))) < 1.5, (mid, found[mid][k], (u, v))
    for mid, corners_mm in PROFILE.markers_mm.items():
        for k, corner_mm in enumerate(corners_mm):
            u, v = cam.project(*corner_mm)
            assert np.hypot(*(found[mid][k] - (u, v))) < 1.5, (mid, k, found[mid][k], (u, v))
