"""Jog and arm calibration against the emulator over a real pty: planted errors recovered.

The emulator's profile plants the errors (zero offsets +3 / -3 deg, links 102 / 98 mm): its physics is
that arm, its control table speaks the servos' frame. The host's profile is the nominal one (0 deg,
100 + 100 mm), as a maker's first profile would be. The "operator" is `camera_operator` below, a
documented stand-in for a person at the arm: it jogs the pen (cal-proto jog) onto each target, touches a
dot, finds the dot in the camera (difference of frames before / after, undistorted with the lens the
ChArUco calibration gave, mapped to board mm by the four markers' homography), jogs by the miss, touches
again, and records the second dot's measured position with the servos' readings (cal-proto jog --record).
A person would instead look at the pen on the printed corners; the fit is the same.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from firmware_proto.control_table import deg_to_ticks
from firmware_proto.link_serial import SerialLink
from firmware_proto.profile import DEFAULT_PROFILE, load_profile
from firmware_proto.profile_edit import set_keys
from runtime.calibrate_camera import CharucoSpec, calibrate
from runtime.camera import open_camera
from runtime.camera_check import board_homography
from runtime.vision import BoardVision, Lens
from tools.cal_proto.cli import main

pytestmark = pytest.mark.hil
PLANTED = {("links", "upper_mm"): 102.0, ("links", "fore_mm"): 98.0,
           ("joints.shoulder", "zero_offset_deg"): 3.0, ("joints.elbow", "zero_offset_deg"): -3.0}
FRAMES_PER_LOOK = 3  # frames averaged per look at the board (sensor noise)
INK_LEVELS = 20  # a pixel darker by this much after a touch is the new dot


def _lens(profile) -> Lens:
    from hil_sim.camera_views import calibration_poses, render_sheet

    spec = CharucoSpec()
    img = spec.image(4.0)
    views = [render_sheet(profile, img, 0.25, pose, seed=i)
             for i, pose in enumerate(calibration_poses(profile, spec.size_mm, n=16, seed=1))]
    return calibrate(views, spec).lens


def _look(cam, bv: BoardVision) -> np.ndarray:
    grey = [bv.undistort(cv2.cvtColor(cam.grab(), cv2.COLOR_BGR2GRAY)).astype(np.float32)
            for _ in range(FRAMES_PER_LOOK)]
    return np.mean(grey, 0)


def _touch_and_find(base: list[str], cam, bv: BoardVision) -> np.ndarray:
    """Touch a dot where the pen is; its centre in board mm, as the camera sees it."""
    before = _look(cam, bv)
    assert main(["jog", *base, "--dot"]) == 0
    after = _look(cam, bv)
    diff = np.clip(before - after, 0, None)
    n, lab, stats, _ = cv2.connectedComponentsWithStats((diff > INK_LEVELS).astype(np.uint8))
    assert n > 1, "the touch left no dot the camera sees"
    k = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    ys, xs = np.nonzero(lab == k)
    w = diff[ys, xs]
    centre = np.array([[[(xs * w).sum() / w.sum(), (ys * w).sum() / w.sum()]]])
    H, _, _ = board_homography(bv.box, bv.find_markers(np.clip(np.round(after), 0, 255).astype(np.uint8)))
    return cv2.perspectiveTransform(centre, H)[0, 0]


def camera_operator(base: list[str], camera_url: str, profile, lens: Lens, targets, points: Path) -> None:
    bv = BoardVision(profile.box, lens=lens)
    with open_camera(camera_url) as cam:
        for x, y in targets:
            assert main(["jog", *base, f"--to={x},{y}"]) == 0
            miss = np.array([x, y]) - _touch_and_find(base, cam, bv)
            assert main(["jog", *base, f"--by={miss[0]:.4f},{miss[1]:.4f}"]) == 0
            mx, my = _touch_and_find(base, cam, bv)
            assert main(["jog", *base, f"--record={mx:.4f},{my:.4f}", "--points", str(points)]) == 0


def _targets(profile) -> list[tuple[float, float]]:
    """A 5 x 5 grid over the box (10 mm apart) and one point beyond each edge: 29 points clear of the markers."""
    cx, cy = profile.box.center_mm
    h = profile.box.size_mm / 2
    grid = [(cx + dx, cy + dy) for dx in (-20, -10, 0, 10, 20) for dy in (-20, -10, 0, 10, 20)]
    return grid + [(cx, cy + h + 10), (cx, cy - h - 10), (cx - h - 10, cy), (cx + h + 10, cy)]


@pytest.mark.slow
@pytest.mark.timeout(900)  # ~50 s on a quiet machine (29 points x 5 cal-proto calls + 12 camera frames)
def test_planted_offsets_and_link_errors_are_recovered(hil_factory, tmp_path: Path, capsys) -> None:
    """Goal (issue 18): zero offsets to <= 0.3 deg and link lengths to <= 0.2 mm.
    Measured on this test (seedless emulator, 29 points): 0.04 / 0.05 deg, 0.07 / 0.03 mm."""
    emu = tmp_path / "emulated_arm.toml"
    emu.write_text(set_keys(DEFAULT_PROFILE.read_text(), PLANTED))
    host = tmp_path / "arm.toml"
    host.write_text(DEFAULT_PROFILE.read_text())
    prof = load_profile(host)
    h = hil_factory("--fast", "--serial", "pty", "--profile", str(emu))
    points = tmp_path / "points.json"
    camera_operator(["--port", h.serial, "--profile", str(host)], h.camera, prof, _lens(prof), _targets(prof), points)
    assert len(json.loads(points.read_text())["points"]) == 29
    capsys.readouterr()
    assert main(["calibrate-arm", "--profile", str(host), "--points", str(points), "--json"]) == 0
    out = capsys.readouterr().out
    fit = json.loads(next(line for line in out.splitlines() if line.startswith("{")))
    print(out)
    assert abs(fit["zero_offset_deg"][0] - 3.0) <= 0.3 and abs(fit["zero_offset_deg"][1] + 3.0) <= 0.3, fit
    assert abs(fit["upper_mm"] - 102.0) <= 0.2 and abs(fit["fore_mm"] - 98.0) <= 0.2, fit
    cal = load_profile(host)  # saved into the profile, the old one kept
    assert (cal.upper_mm, cal.fore_mm) == pytest.approx((fit["upper_mm"], fit["fore_mm"]), abs=1e-4)
    assert cal.shoulder.zero_offset_deg == pytest.approx(fit["zero_offset_deg"][0], abs=1e-4)
    assert [f.name for f in tmp_path.glob("arm.toml.*.bak")] and "saved into" in out
    # the calibrated profile now puts the pen where it is told: a dot at the box centre lands within 0.5 mm
    bv = BoardVision(cal.box, lens=_lens(cal))
    target = cal.box.center_mm
    base = ["--port", h.serial, "--profile", str(host)]
    assert main(["jog", *base, f"--to={target[0] - 12},{target[1] + 6}"]) == 0  # a fresh spot
    with open_camera(h.camera) as cam:
        dot = _touch_and_find(base, cam, bv)
    assert np.hypot(*(dot - (target[0] - 12, target[1] + 6))) < 0.5, dot


def test_jog_moves_by_mm_and_refuses_unreachable_and_out_of_limit_targets(hil, capsys) -> None:
    base = ["--port", hil.serial]
    assert main(["jog", *base, "--to", "tl", "--json"]) == 0
    first = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert np.hypot(first["x_mm"] + 28.0, first["y_mm"] - 158.0) < 1.5  # within the servos' deadband
    assert main(["jog", *base, "--by=0.1,-1", "--json"]) == 0
    assert main(["jog", *base, "--by=0.1,-1", "--json"]) == 0
    last = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    # relative jogs add to the aim, not to where the deadband left the pen: two steps make 2 mm of travel
    assert np.hypot(last["x_mm"] - (-27.8), last["y_mm"] - 156.0) < 1.5
    with SerialLink(hil.serial) as link:
        goals = [int(link.read_field(i, "goal_position")) for i in (1, 2, 3)]
    assert main(["jog", *base, "--to=0,300"]) == 1
    assert "refused, nothing was sent" in capsys.readouterr().err
    prof = load_profile()
    # a reachable point (150 x 130 mm behind-left: 198 mm out) that needs the shoulder at 214 deg (limit 179)
    assert main(["jog", *base, "--to=-150,-130"]) == 1
    err = capsys.readouterr().err
    assert "refused, nothing was sent" in err and "would need" in err and "limits" in err
    with SerialLink(hil.serial) as link:
        assert [int(link.read_field(i, "goal_position")) for i in (1, 2, 3)] == goals
        for j in prof.joints:  # every goal ever sent stayed within the limits
            assert deg_to_ticks(j.min_deg) <= int(link.read_field(j.id, "goal_position")) <= deg_to_ticks(j.max_deg)
    assert main(["jog", *base, "--record", "tl"]) == 1
    assert "--points" in capsys.readouterr().err
    assert main(["jog", *base, "--to", "1,2", "--by", "1,1"]) == 1


def test_keyboard_jog_on_a_terminal_moves_and_records(hil, tmp_path: Path) -> None:
    """`cal-proto jog` with no step option reads keys from its terminal (a real pty here): up, up, shift+right,
    Enter (records tl where the pen is), q. Steps add to the aim: 2 mm up and 0.1 mm right of the start."""
    import os
    import pty
    import subprocess
    import sys

    assert main(["jog", "--port", hil.serial, "--to", "tl"]) == 0
    points = tmp_path / "keys.json"
    master, slave = pty.openpty()
    proc = subprocess.Popen([sys.executable, "-m", "tools.cal_proto", "jog", "--port", hil.serial, "--points",
                             str(points)], stdin=slave, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            cwd=Path(__file__).resolve().parents[1])
    os.close(slave)
    try:
        first = proc.stdout.readline()  # the key help: the terminal is in cbreak mode from here on
        assert "arrows" in first, first + proc.stderr.read()
        lines = []
        for key in (b"\x1b[A", b"\x1b[A", b"\x1b[1;2C", b"\r"):
            os.write(master, key)
            lines.append(proc.stdout.readline())
            if key == b"\r":
                lines.append(proc.stdout.readline())
        os.write(master, b"q")
        assert proc.wait(timeout=60) == 0, proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()
        os.close(master)
    xy = [tuple(float(v) for v in ln.split("(")[1].split(")")[0].split(",")) for ln in lines if "pen at" in ln]
    assert len(xy) == 4
    assert np.hypot(xy[-1][0] - (-28.0 + 0.1), xy[-1][1] - (158.0 + 2.0)) < 1.5, xy
    assert any("recorded tl" in ln for ln in lines), lines
    rec = json.loads(points.read_text())["points"]
    assert [r["name"] for r in rec] == ["tl"] and rec[0]["board_mm"] == [-28.0, 158.0]


def test_the_writer_applies_the_profiles_zero_offsets(hil_factory, tmp_path: Path) -> None:
    """cal-runtime --profile on an arm whose servos are 3 / -3 deg off (planted in the emulator's profile):
    with the offsets in the host's profile the digit lands where it was planned (the camera path meets the
    bridge thresholds, corr >= 0.9, IoU >= 0.65); with the nominal profile it lands millimetres away."""
    from test_runtime_hil import check_outputs

    from runtime import cli
    from runtime.policy import load_policy
    from runtime.render import render_trajectory

    offsets = {k: v for k, v in PLANTED.items() if k[1] == "zero_offset_deg"}
    emu = tmp_path / "emulated_arm.toml"
    emu.write_text(set_keys(DEFAULT_PROFILE.read_text(), offsets))
    calibrated = tmp_path / "calibrated.toml"
    calibrated.write_text(set_keys(DEFAULT_PROFILE.read_text(), offsets))
    nominal = tmp_path / "nominal.toml"
    nominal.write_text(DEFAULT_PROFILE.read_text())
    models = Path(__file__).resolve().parents[1] / "runtime" / "models"
    scores = {}
    for name, prof in (("calibrated", calibrated), ("nominal", nominal)):
        h = hil_factory("--fast", "--serial", "pty", "--profile", str(emu))
        out = tmp_path / name
        assert cli.main(["--port", h.serial, "--profile", str(prof), "--digit", "3", "--models", str(models),
                         "--save", str(out), "--no-home"]) == 0
        doc = check_outputs(out, 3)
        cam = cv2.imread(str(out / "digit3_000.png"), cv2.IMREAD_GRAYSCALE).astype(np.float32) / 255.0
        ref = render_trajectory(np.array(doc["points"]), load_profile().pen, curve=load_policy(models, 3).info.curve)
        scores[name] = (float(np.corrcoef(cam.ravel(), ref.ravel())[0, 1]),
                        float(np.minimum(cam, ref).sum() / np.maximum(cam, ref).sum()))
    print("corr, IoU:", scores)
    assert scores["calibrated"][0] >= 0.9 and scores["calibrated"][1] >= 0.65, scores
    assert scores["nominal"][1] < scores["calibrated"][1] - 0.2, scores


@pytest.mark.firmware("python")  # the servos alone on the bus: no bridge firmware to choose
def test_jog_drives_a_direct_dynamixel_arm(hil_factory, capsys) -> None:
    """The same jog on the direct topology (servo ids only, no bridge): the profile names the ids."""
    from firmware_proto.profile import PROFILES_DIR

    prof = str(PROFILES_DIR / "xl430_direct_v1.toml")
    h = hil_factory("--fast", "--serial", "pty", "--topology", "dxl-direct", "--profile", prof)
    corner = load_profile(prof).box.corners_mm()[0]
    assert main(["jog", "--port", h.serial, "--profile", prof, "--to", "tl", "--json"]) == 0
    got = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert np.hypot(got["x_mm"] - corner[0], got["y_mm"] - corner[1]) < 1.5, got


def test_tenth_of_a_millimetre_key_steps_add_up_below_a_tick(hil) -> None:
    """A 0.1 mm step is less than one tick at the shoulder (~0.2 mm at the box): within one keyboard session
    the aim is kept in mm, so five shift+right presses aim 0.5 mm right and the goals follow that aim."""
    from firmware_proto.link_serial import SerialLink
    from runtime import servo_frame as SF
    from tools.cal_proto.jog import Jogger, KeyJog

    prof = load_profile()
    with SerialLink(hil.serial) as link:
        j = Jogger(link, prof)
        keys = KeyJog(j, None)
        j.move_to(prof.box.corners_mm()[0])
        for _ in range(5):
            assert keys.press("shift-right").startswith("pen at")
        assert j.target == pytest.approx((-28.0 + 0.5, 158.0))
        want = [deg_to_ticks(float(d)) for d in SF.board_to_servo(prof, *j.target, 90.0)[:2]]
        assert [int(link.read_field(i, "goal_position")) for i in (1, 2)] == want
        assert "nothing to record" in keys.press("enter") and keys.press("q") is None
