"""Calibration maths without a device: the offsets + link-length fit, the servo frame, the profile writer, keys."""

from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np
import pytest

from firmware_proto.profile import DEFAULT_PROFILE, ProfileError, load_profile
from firmware_proto.profile_edit import format_value, save_profile, set_keys
from runtime import kinematics as K
from runtime import servo_frame as SF
from runtime.calibrate_arm import CalibrationError, fit_arm, pen_xy
from tools.cal_proto.jog_keys import decode_keys

PROFILE = load_profile()
TRUE = (3.0, -3.0, 102.0, 98.0)  # planted: zero offsets (deg), link lengths (mm)
NOMINAL = (0.0, 0.0, 100.0, 100.0)


def _readings(points: np.ndarray, truth=TRUE) -> np.ndarray:
    """The servo readings of an arm built as `truth` with its pen on each board point."""
    o1, o2, l1, l2 = truth
    g = K.ArmGeometry(l1, l2, "right", K.Limits(-180, 179), K.Limits(-170, 170), K.Limits(0, 90))
    q1, q2 = K.inverse(g, points[:, 0], points[:, 1])
    return np.stack([q1 + o1, q2 + o2], 1)


def test_fit_recovers_planted_offsets_and_links_exactly_from_four_corners() -> None:
    corners = np.array(PROFILE.box.corners_mm())
    fit = fit_arm(_readings(corners), corners, NOMINAL)
    assert fit.zero_offset_deg == pytest.approx(TRUE[:2], abs=1e-9)
    assert (fit.upper_mm, fit.fore_mm) == pytest.approx(TRUE[2:], abs=1e-9)
    assert fit.rms_mm < 1e-9 and fit.points == 4


def test_fit_with_reading_noise_stays_near_truth_and_reports_its_residual() -> None:
    """Tick-quantised readings (0.088 deg) and 0.1 mm placement noise on 16 marker corners."""
    rng = np.random.default_rng(1)
    pts = np.array([c for cs in PROFILE.box.marker_corners_mm().values() for c in cs])
    s = _readings(pts + rng.normal(0, 0.1, pts.shape))
    s = np.round(s * 4096 / 360) * 360 / 4096
    fit = fit_arm(s, pts, NOMINAL)
    assert np.abs(np.array(fit.zero_offset_deg) - TRUE[:2]).max() < 0.3
    assert abs(fit.upper_mm - TRUE[2]) < 0.3 and abs(fit.fore_mm - TRUE[3]) < 0.3
    assert 0.02 < fit.rms_mm < 0.3 and all(0 < v < 0.3 for v in fit.std)


def test_fit_refuses_too_few_and_degenerate_points() -> None:
    corners = np.array(PROFILE.box.corners_mm())
    with pytest.raises(CalibrationError, match="at least the four box corners"):
        fit_arm(_readings(corners[:2]), corners[:2], NOMINAL)
    same = np.repeat(corners[:1], 5, axis=0)  # one point recorded five times
    with pytest.raises(CalibrationError, match="cannot tell"):
        fit_arm(_readings(same), same, NOMINAL)
    with pytest.raises(CalibrationError, match="matching"):
        fit_arm(_readings(corners), corners[:3], NOMINAL)


def test_pen_xy_is_forward_kinematics_in_the_servo_frame() -> None:
    s = np.array([[93.0, 87.0], [45.0, 60.0]])
    x, y = K.forward(K.ArmGeometry.from_profile(PROFILE), s[:, 0] - 3.0, s[:, 1] + 3.0)
    assert pen_xy(s, (3.0, -3.0), 100.0, 100.0) == pytest.approx(np.stack([x, y], 1))


def test_servo_frame_round_trip_and_limits_in_the_servo_frame(tmp_path: Path) -> None:
    path = tmp_path / "arm.toml"
    path.write_text(set_keys(DEFAULT_PROFILE.read_text(), {("joints.shoulder", "zero_offset_deg"): 4.0,
                                                           ("joints.elbow", "zero_offset_deg"): -2.5}))
    p = load_profile(path)
    bx, by = np.array([-20.0, 0.0, 25.0]), np.array([110.0, 130.0, 150.0])
    s = SF.board_to_servo(p, bx, by, 45.0)
    x, y = SF.servo_to_board(p, s[:, 0], s[:, 1])
    assert x == pytest.approx(bx) and y == pytest.approx(by)
    g0 = K.ArmGeometry.from_profile(PROFILE)
    q1, q2 = K.inverse(g0, bx, by)
    assert s[:, 0] == pytest.approx(q1 + 4.0) and s[:, 1] == pytest.approx(q2 - 2.5)
    # a point whose servo angle would pass the servo's own max (179 deg) once the offset is added
    x, y = K.forward(g0, 177.0, 10.0)
    K.check_limits(g0, *K.inverse(g0, x, y), 45.0)  # fine without the offset
    with pytest.raises(K.JointLimitError, match="shoulder would need 181"):
        SF.board_to_servo(p, x, y, 45.0)
    # an offset that moves the servo limits past the tick range's edge in the geometric frame is fine
    path.write_text(set_keys(DEFAULT_PROFILE.read_text(), {("joints.shoulder", "zero_offset_deg"): -3.0}))
    q = SF.board_to_servo(load_profile(path), bx, by, 45.0)
    assert q[:, 0] == pytest.approx(K.inverse(g0, bx, by)[0] - 3.0)


def test_set_keys_replaces_in_place_keeps_comments_and_adds_missing_keys() -> None:
    text = DEFAULT_PROFILE.read_text()
    out = set_keys(text, {("links", "upper_mm"): 101.25, ("joints.elbow", "zero_offset_deg"): -3.0,
                          ("camera", "intrinsics_px"): [554.2, 554.3, 319.5, 239.5]})
    assert "upper_mm = 101.25              # shoulder -> elbow" in out
    raw = tomllib.loads(out)
    assert raw["links"]["upper_mm"] == 101.25 and raw["joints"]["elbow"]["zero_offset_deg"] == -3.0
    assert raw["joints"]["shoulder"].get("zero_offset_deg") is None
    assert raw["camera"]["intrinsics_px"] == [554.2, 554.3, 319.5, 239.5]
    assert out.count("#") == text.count("#")  # every comment kept
    assert set_keys(out, {("links", "upper_mm"): 101.25}) == out  # idempotent
    assert "[calibration]\nk = 1" in set_keys(text, {("calibration", "k"): 1})


def test_format_value_refuses_nan_and_bools() -> None:
    assert format_value(2.0) == "2.0" and format_value([1, 2.5]) == "[1.0, 2.5]"
    for bad in (float("nan"), float("inf"), True):
        with pytest.raises(ProfileError):
            format_value(bad)


def test_save_profile_is_atomic_with_a_backup_and_refuses_a_bad_result(tmp_path: Path) -> None:
    path = tmp_path / "arm.toml"
    path.write_text(DEFAULT_PROFILE.read_text())
    old = path.read_text()
    prof, backup = save_profile(path, {("links", "fore_mm"): 98.5})
    assert prof.fore_mm == 98.5 and backup.read_text() == old and backup.parent == tmp_path
    assert oct(path.stat().st_mode & 0o777) == oct(backup.stat().st_mode & 0o777)
    _, backup2 = save_profile(path, {("links", "fore_mm"): 98.0})
    assert backup2 != backup and load_profile(backup2).fore_mm == 98.5
    before = path.read_text()
    with pytest.raises(ProfileError, match="not saved"):
        save_profile(path, {("camera", "intrinsics_px"): [1.0, 2.0]})  # the schema refuses it
    assert path.read_text() == before
    assert not [f for f in tmp_path.iterdir() if ".tmp" in f.name]  # no temp file left behind
    path.write_text(before.replace("[links]", "[linkz]"))
    with pytest.raises(ProfileError, match="unknown key"):
        save_profile(path, {("links", "fore_mm"): 99.0})


def test_decode_keys_arrows_shift_pen_enter_quit() -> None:
    data = b"\x1b[A\x1b[1;2D\x1b[B\x1bOC p\rq\x1b[1;2"
    assert decode_keys(data) == ["up", "shift-left", "down", "right", "p", "enter", "q"]
    assert decode_keys(b"\x03") == ["q"]


def test_kinematics_with_zero_offsets_fused_and_plain_paths_agree(tmp_path: Path) -> None:
    """ArmGeometry.zero_deg: inverse / forward add and remove the offsets; the planner's fused line and path
    kernels give the same servo angles and refuse the same limits (elbow limits shifted by the offset)."""
    g = K.ArmGeometry(102.0, 98.0, "right", K.Limits(-10, 179), K.Limits(-150, 150), K.Limits(0, 90),
                      zero_deg=(3.0, -3.0))
    g0 = K.ArmGeometry(102.0, 98.0, "right", K.Limits(-10, 179), K.Limits(-150, 150), K.Limits(0, 90))
    box = PROFILE.box
    f = np.linspace(0.0, 1.0, 9)
    joints = K.line_to_joints(g, box, (2.0, 3.0), (25.0, 20.0), f, 45.0)
    bx, by = K.paper_to_board(box, 2.0 + f * 23.0, 3.0 + f * 17.0)
    q1, q2 = K.inverse(g, bx, by)
    assert joints[:, 0] == pytest.approx(q1) and joints[:, 1] == pytest.approx(q2)
    p1, p2 = K.inverse(g0, bx, by)
    assert q1 == pytest.approx(p1 + 3.0) and q2 == pytest.approx(p2 - 3.0)
    x, y = K.forward(g, q1, q2)
    assert x == pytest.approx(bx) and y == pytest.approx(by)
    out = np.empty((3, len(f)))
    px, py = 2.0 + f * 23.0, 3.0 + f * 17.0
    assert K.path_joints_into(K.line_consts(g, box), g, px, py, 45.0, out)[:, :2] == pytest.approx(joints[:, :2])
    # the elbow limit applies to the servo angle: a pose at geometric 148 deg passes without the offset (limit
    # 150) and fails with a +3 deg offset (151)
    near = K.ArmGeometry(100.0, 100.0, "right", K.Limits(-10, 179), K.Limits(-150, 150), K.Limits(0, 90))
    x, y = K.forward(near, 60.0, 148.0)
    K.check_limits(near, *K.inverse(near, x, y), 45.0)
    off = K.ArmGeometry(100.0, 100.0, "right", K.Limits(-10, 179), K.Limits(-150, 150), K.Limits(0, 90),
                        zero_deg=(0.0, 3.0))
    b = box.board_to_paper(float(x), float(y))
    with pytest.raises(K.JointLimitError, match="elbow would need 151"):
        K.line_to_joints(off, box, b, b, np.array([0.0, 1.0]), 45.0)
    with pytest.raises(K.JointLimitError, match="elbow"):
        K.check_limits(off, *K.inverse(off, x, y), 45.0)
