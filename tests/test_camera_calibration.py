"""Camera calibration: synthetic ChArUco views through the emulated lens, OpenCV's fit, the vision path using it.

The emulated camera (hil_sim/camera.py) is a pinhole from the profile's field of view with radial
k1 = -0.08; `hil_sim.camera_views` renders a printed ChArUco board held at 16 poses through that lens.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from firmware_proto.profile import DEFAULT_PROFILE, load_profile
from hil_sim.camera import VirtualCamera, intrinsics
from hil_sim.camera_views import calibration_poses, render_sheet
from runtime import vision
from runtime.calibrate_camera import CharucoSpec, calibrate
from runtime.camera_check import check_frame
from runtime.render import render_trajectory
from tools.cal_proto.cli import main

PROFILE = load_profile()
SPEC = CharucoSpec()
TRUE = (*intrinsics(PROFILE.camera), PROFILE.camera.distortion_k1)  # fx, fy, cx, cy, k1


@pytest.fixture(scope="module")
def views() -> list[np.ndarray]:
    img = SPEC.image(4.0)
    return [render_sheet(PROFILE, img, 0.25, pose, seed=i)
            for i, pose in enumerate(calibration_poses(PROFILE, SPEC.size_mm, n=16, seed=1))]


@pytest.fixture(scope="module")
def views_dir(views, tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("charuco")
    for i, v in enumerate(views):
        cv2.imwrite(str(d / f"view_{i:02d}.png"), v)
    return d


def _figures(lens) -> tuple[float, ...]:
    return (*lens.intrinsics_px, lens.distortion[0])


def test_charuco_views_recover_fx_fy_cx_cy_and_k1_within_two_percent(views) -> None:
    """Goal (issue 18): within 2 %. Measured (model k1, 16 views): fx +0.10 %, fy +0.08 %, cx +0.02 %,
    cy +0.17 %, k1 +0.2 % (the figures are printed)."""
    fit = calibrate(views, SPEC, model="k1")
    got = _figures(fit.lens)
    rel = [abs(g - w) / abs(w) for g, w in zip(got, TRUE, strict=True)]
    print("fx fy cx cy k1 recovered / true:", [f"{g:.4f}/{w:.4f}" for g, w in zip(got, TRUE, strict=True)],
          f"rms {fit.rms_px:.3f} px")
    assert max(rel) < 0.02, (got, TRUE)
    assert fit.views == 16 and fit.rms_px < 0.5


def test_the_default_two_term_model_trades_k1_against_k2(views) -> None:
    """k1k2 (the default, for real webcams) also fits k2 on a lens that has none: its intrinsics stay within
    2 %, its k1 moves by a few % (measured +2.6 %) with a small k2 (~ +0.008) taking up the same curve."""
    fit = calibrate(views, SPEC)
    got = _figures(fit.lens)
    assert max(abs(g - w) / abs(w) for g, w in zip(got[:4], TRUE[:4], strict=True)) < 0.02
    assert abs(got[4] - TRUE[4]) / abs(TRUE[4]) < 0.06 and abs(fit.lens.distortion[1]) < 0.05
    assert fit.rms_px < 0.5


def test_undistorted_views_of_a_flat_board_are_a_homography(views) -> None:
    """Held-out views (the board filling the frame, where the lens bends most): a flat board seen by a pinhole
    camera maps to its image by a homography. Raw corners miss it by the lens's bend; undistorted with the
    calibrated lens, by the detector's own noise. Measured: raw 0.43 / 1.11 / 0.85 px rms, with the lens
    0.04 / 0.05 / 0.06 px."""
    lens = calibrate(views, SPEC).lens
    img = SPEC.image(4.0)
    board = SPEC.board()
    det = cv2.aruco.CharucoDetector(board)
    rms = {"raw": [], "lens": []}
    w, h = SPEC.size_mm
    f = TRUE[0]
    for i, z in enumerate((0.92, 1.0, 1.1)):  # the board (almost) filling the frame, square on to the camera
        z *= w * f / PROFILE.camera.width
        pose = (np.eye(3), np.array([-w / 2, -h / 2, z]))
        grey = cv2.cvtColor(render_sheet(PROFILE, img, 0.25, pose, seed=100 + i), cv2.COLOR_BGR2GRAY)
        corners, ids, _, _ = det.detectBoard(grey)
        obj, pts = board.matchImagePoints(corners, ids)
        obj = obj.reshape(-1, 3)[:, :2]
        for name, p in (("raw", pts.reshape(-1, 2)), ("lens", cv2.undistortPoints(
                pts.reshape(-1, 1, 2), lens.matrix, np.array(lens.distortion), P=lens.matrix).reshape(-1, 2))):
            H, _ = cv2.findHomography(obj, p, 0)
            err = cv2.perspectiveTransform(obj[None].astype(np.float64), H)[0] - p
            rms[name].append(float(np.sqrt((err ** 2).sum(1).mean())))
    print("homography residual per held-out view, px:", rms)
    assert max(rms["lens"]) < 0.3 and np.mean(rms["lens"]) < 0.35 * np.mean(rms["raw"]), rms


def test_vision_with_the_lens_keeps_the_renderer_thresholds(views) -> None:
    """The box sits at the frame's centre, where k1 = -0.08 moves a pixel by < 0.2 px: the undistorted camera
    path meets the thresholds of test_runtime_render_vision (corr >= 0.88, IoU >= 0.65), as the raw one does."""
    from test_runtime_render_vision import TRAJ, _ink_on_whiteboard

    lens = calibrate(views, SPEC).lens
    wb = _ink_on_whiteboard(TRAJ)
    cam = VirtualCamera(PROFILE, wb, seed=3)
    frame = cv2.imdecode(np.frombuffer(cam.jpeg(cam.render(wb.snapshot())), np.uint8), cv2.IMREAD_COLOR)
    res = vision.BoardVision(PROFILE.box, lens=lens).process(frame)
    ref = render_trajectory(TRAJ, PROFILE.pen)
    corr = np.corrcoef(res.image.ravel(), ref.ravel())[0, 1]
    iou = np.minimum(res.image, ref).sum() / np.maximum(res.image, ref).sum()
    assert corr >= 0.88 and iou >= 0.65, (corr, iou)
    # the camera check draws the box on the rectified view and fits the sheet to under a millimetre
    chk = check_frame(frame, PROFILE.box, lens)
    assert chk.seen == (0, 1, 2, 3) and chk.residual_mm < 1.0 and chk.view.ndim == 3 and chk.lens


def test_calibrate_camera_command_saves_into_the_profile_with_a_backup(views_dir: Path, tmp_path: Path,
                                                                       capsys) -> None:
    arm = tmp_path / "arm.toml"
    arm.write_text(DEFAULT_PROFILE.read_text())
    assert main(["calibrate-camera", "--profile", str(arm), "--images", str(views_dir), "--dry-run"]) == 0
    assert arm.read_text() == DEFAULT_PROFILE.read_text() and "not saved" in capsys.readouterr().out
    assert main(["calibrate-camera", "--profile", str(arm), "--images", str(views_dir), "--model", "k1",
                 "--json"]) == 0
    out = capsys.readouterr().out
    doc = json.loads(next(line for line in out.splitlines() if line.startswith("{")))
    cam = load_profile(arm).camera
    assert cam.intrinsics_px == pytest.approx(doc["intrinsics_px"], abs=1e-3)
    assert max(abs(g - w) / abs(w) for g, w in zip((*cam.intrinsics_px, cam.distortion[0]), TRUE,
                                                   strict=True)) < 0.02
    assert cam.calibration_rms_px == pytest.approx(doc["rms_px"], abs=1e-3)
    assert list(tmp_path.glob("arm.toml.*.bak")) and "saved into" in out
    assert vision.Lens.from_profile(load_profile(arm)).size == (640, 480)


def test_calibrate_camera_refusals_are_one_line(views_dir: Path, tmp_path: Path, capsys) -> None:
    arm = tmp_path / "arm.toml"
    arm.write_text(DEFAULT_PROFILE.read_text())
    few = tmp_path / "few"
    few.mkdir()
    for f in sorted(views_dir.iterdir())[:3]:
        (few / f.name).write_bytes(f.read_bytes())
    cases = [(["--images", str(few)], "need >= 6"),
             (["--images", str(tmp_path / "none.png")], "not an image"),
             (["--images", str(views_dir), "--squares", "5", "4"], "need >= 6"),
             (["--images", str(views_dir), "--dict", "DICT_NOPE"], "unknown ArUco dictionary")]
    for extra, msg in cases:
        assert main(["calibrate-camera", "--profile", str(arm), *extra]) == 1
        err = capsys.readouterr().err.strip()
        assert msg in err and err.count("\n") == 0 and err.startswith("error:"), err
    assert main(["calibrate-camera", "--images", str(views_dir)]) == 1  # no --profile to save into
    assert "--profile" in capsys.readouterr().err
    assert arm.read_text() == DEFAULT_PROFILE.read_text()


def test_a_profile_lens_of_another_size_is_refused_by_the_vision_path() -> None:
    lens = vision.Lens((500.0, 500.0, 160.0, 120.0), (0.0, 0.0, 0.0, 0.0), (320, 240))
    bv = vision.BoardVision(PROFILE.box, lens=lens)
    with pytest.raises(vision.VisionError, match="calibrate this camera mode again"):
        bv.process(np.zeros((480, 640, 3), np.uint8))


def _models() -> Path:
    return Path(__file__).resolve().parents[1] / "runtime" / "models"


@pytest.mark.hil
def test_camera_path_through_the_calibrated_lens_meets_the_bridge_thresholds(hil_factory, views_dir: Path,
                                                                               tmp_path: Path) -> None:
    """cal-runtime --profile with the calibration: the profile's lens undistorts every frame, and the camera path
    meets the thresholds test_runtime_hil.test_hil_camera_path_agrees_with_renderer holds the bridge path to
    (corr >= 0.9, IoU >= 0.65 for 0, 3, 8), at the emulator's default k1 = -0.08."""
    from test_runtime_hil import check_outputs

    from runtime import cli
    from runtime.policy import load_policy

    arm = tmp_path / "arm.toml"
    arm.write_text(DEFAULT_PROFILE.read_text())
    assert main(["calibrate-camera", "--profile", str(arm), "--images", str(views_dir)]) == 0
    assert load_profile(arm).camera.intrinsics_px is not None
    scores = []
    for digit in (0, 3, 8):
        h = hil_factory("--fast", "--serial", "pty")
        out = tmp_path / str(digit)
        assert cli.main(["--port", h.serial, "--profile", str(arm), "--digit", str(digit), "--models",
                         str(_models()), "--save", str(out), "--no-home"]) == 0
        doc = check_outputs(out, digit)
        cam = cv2.imread(str(out / f"digit{digit}_000.png"), cv2.IMREAD_GRAYSCALE).astype(np.float32) / 255.0
        ref = render_trajectory(np.array(doc["points"]), PROFILE.pen, curve=load_policy(_models(), digit).info.curve)
        corr = float(np.corrcoef(cam.ravel(), ref.ravel())[0, 1])
        iou = float(np.minimum(cam, ref).sum() / np.maximum(cam, ref).sum())
        scores.append((digit, round(corr, 3), round(iou, 3)))
    from runtime.session import Session

    with Session.open("serial", h.serial, profile=load_profile(arm)) as s:  # what cal-runtime --profile builds
        assert s.lens == vision.Lens.from_profile(load_profile(arm)) and s.lens is not None
    print("corr, IoU through the calibrated lens:", scores)
    assert all(c >= 0.9 and i >= 0.65 for _, c, i in scores), scores


@pytest.mark.hil
def test_camera_check_saves_the_rectified_view_or_names_the_missing_markers(hil, views_dir: Path, tmp_path: Path,
                                                                             capsys) -> None:
    arm = tmp_path / "arm.toml"
    arm.write_text(DEFAULT_PROFILE.read_text())
    assert main(["calibrate-camera", "--profile", str(arm), "--images", str(views_dir)]) == 0
    out = tmp_path / "check.png"
    assert main(["camera-check", "--profile", str(arm), "--camera", hil.camera, "--out", str(out)]) == 0
    said = capsys.readouterr().out
    assert "markers [0, 1, 2, 3] found" in said and "with the profile's lens" in said
    view = cv2.imread(str(out))
    assert view is not None and view.shape[0] > 200
    assert (view[..., 1] > 150).sum() > 500 and (view[..., 0] < 80).sum() > 500  # the green box is drawn
    wrong = tmp_path / "wrong.toml"  # a sheet printed with other ids than the profile's
    wrong.write_text(DEFAULT_PROFILE.read_text().replace("marker_ids = [0, 1, 2, 3]", "marker_ids = [0, 1, 12, 13]"))
    bad = tmp_path / "x.png"
    assert main(["camera-check", "--profile", str(wrong), "--camera", hil.camera, "--out", str(bad)]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: markers [12, 13] not found") and "\n" not in err, err
    assert not bad.exists()
