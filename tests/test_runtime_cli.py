"""cal-runtime without the emulator: --preview/--dry-run outputs, and every refusal as one clear line.

The device-side refusals run against the real protocol state machine (ControlTableDevice) served on a
real pty, so the link, the control-table decoding and the version gating are the production code paths.
"""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from firmware_proto.device import ControlTableDevice
from firmware_proto.profile import load_profile
from firmware_proto.pty_serve import PtyServer
from runtime import cli
from runtime.digits import K_PER_DIGIT

ROOT = Path(__file__).resolve().parents[1]
PROFILE = load_profile()
sys.path.insert(0, str(Path(__file__).parent))
from test_runtime_policy import write_step_model  # noqa: E402


@pytest.fixture(scope="module")
def models(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("models")
    for digit in range(10):
        write_step_model(d / f"digit_{digit}.onnx", digit, seed=digit)
    return d


def run(argv: list[str], capsys) -> tuple[int, str, str]:
    rc = cli.main(argv)
    out = capsys.readouterr()
    return rc, out.out, out.err


def test_preview_writes_all_outputs_with_schema(models: Path, tmp_path: Path, capsys) -> None:
    rc, out, err = run(["--digit", "4", "--models", str(models), "--preview", "--count", "2", "--seed", "7",
                        "--save", str(tmp_path)], capsys)
    assert rc == 0, err
    for i in range(2):
        doc = json.loads((tmp_path / f"digit4_{i:03d}.json").read_text())
        assert doc["schema"] == "cal-runtime/sample/1" and doc["digit"] == 4 and doc["seed"] == 7 + i
        assert doc["complete"] and doc["error"] is None and doc["mode"] == "preview"
        assert len(doc["points"]) == K_PER_DIGIT[4] == len(doc["pen_down"]) == len(doc["joint_commands"])
        assert doc["pen_down"][0] is False
        pts = np.array(doc["points"])
        assert (pts[:, :2] >= 0).all() and (pts[:, :2] <= 28).all() and (pts[:, 2] <= 5).all()
        assert set(doc["timings"]["total"]) >= {"inference_s", "ik_s", "motion_s", "capture_s", "wall_s"}
        img = cv2.imread(str(tmp_path / f"digit4_{i:03d}.png"), cv2.IMREAD_GRAYSCALE)
        board = cv2.imread(str(tmp_path / f"digit4_{i:03d}_board.png"), cv2.IMREAD_GRAYSCALE)
        assert img.shape == (28, 28) and board.shape == (280, 280)
        inked = any(doc["pen_down"][1:])
        assert (img.max() > 0) == inked
    # same seed -> same trajectory; a different seed -> a different one
    a = json.loads((tmp_path / "digit4_000.json").read_text())["points"]
    rc, _, _ = run(["--digit", "4", "--models", str(models), "--preview", "--seed", "7", "--save",
                    str(tmp_path / "again")], capsys)
    assert json.loads((tmp_path / "again" / "digit4_000.json").read_text())["points"] == a
    assert json.loads((tmp_path / "digit4_001.json").read_text())["points"] != a


def test_dry_run_reports_plan_and_limits_without_device(models: Path, capsys) -> None:
    rc, out, err = run(["--digit", "8", "--models", str(models), "--dry-run"], capsys)
    assert rc == 0, err
    assert "all within limits" in out and "motion estimate" in out
    assert out.count("  Q") == K_PER_DIGIT[8]


@pytest.mark.parametrize("argv, msg", [
    (["--digit", "3", "--models", "/nonexistent"], "no model for digit 3"),
    (["--digit", "3"], "no link"),
    (["--status"], "need a link"),
    (["--digit", "3", "--port", "/dev/does-not-exist", "--retries", "0"], "cannot open serial port"),
    (["--digit", "3", "--preview", "--profile", "/nonexistent.toml"], "device profile not found"),
])
def test_usage_and_environment_errors_are_one_line(models: Path, capsys, argv, msg) -> None:
    if "--models" not in argv:
        argv = [*argv, "--models", str(models)]
    rc, out, err = run(argv, capsys)
    assert rc != 0
    lines = [ln for ln in err.splitlines() if ln.startswith("error:")]
    assert len(lines) == 1 and msg in lines[0], err


def serve(profile=PROFILE, handler=None) -> PtyServer:
    dev = ControlTableDevice(profile)
    return PtyServer(handler or dev.feed).start()


def test_wrong_firmware_version_is_refused(models: Path, capsys) -> None:
    srv = serve(dataclasses.replace(PROFILE, firmware_version=2))
    try:
        rc, _, err = run(["--digit", "3", "--models", str(models), "--port", srv.port], capsys)
    finally:
        srv.stop()
    assert rc == 1 and "bridge firmware 2 is older" in err


def test_wrong_protocol_version_is_refused(models: Path, capsys) -> None:
    srv = serve(dataclasses.replace(PROFILE, protocol_version=3))
    try:
        rc, _, err = run(["--digit", "3", "--models", str(models), "--port", srv.port], capsys)
    finally:
        srv.stop()
    assert rc == 1 and "protocol version 3" in err


def test_box_outside_reach_is_refused(models: Path, capsys) -> None:
    far = dataclasses.replace(PROFILE, box=dataclasses.replace(PROFILE.box, center_mm=(0.0, 185.0)))
    srv = serve(far)
    try:
        rc, _, err = run(["--digit", "3", "--models", str(models), "--port", srv.port], capsys)
    finally:
        srv.stop()
    assert rc == 1 and "does not fit the arm" in err


def test_silent_device_after_retries(models: Path, capsys) -> None:
    srv = serve(handler=lambda data: b"")
    try:
        rc, _, err = run(["--digit", "3", "--models", str(models), "--port", srv.port, "--timeout", "0.05",
                          "--retries", "2"], capsys)
    finally:
        srv.stop()
    assert rc == 1 and "no reply" in err and "3 attempts" in err


def test_unreachable_camera_is_refused_before_moving(models: Path, capsys) -> None:
    dev = ControlTableDevice(PROFILE)
    srv = PtyServer(dev.feed).start()
    try:
        rc, _, err = run(["--digit", "3", "--models", str(models), "--port", srv.port,
                          "--camera", "http://127.0.0.1:9/snapshot.jpg"], capsys)
        torque = [dev.get(i, "torque_enable") for i in (1, 2, 3)]
        no_camera_rc, _, err2 = run(["--digit", "3", "--models", str(models), "--port", srv.port], capsys)
    finally:
        srv.stop()
    assert rc == 1 and "camera unreachable" in err
    assert torque == [0, 0, 0] and dev.get(200, "setpoints_accepted") == 0
    assert no_camera_rc == 1 and "reports no camera endpoint" in err2


BLOCK = """
import sys
class _Block:
    def find_spec(self, name, path=None, target=None):
        top = name.split(".")[0]
        if top in ("torch", "onnx", "trainer", "hil_sim"):
            raise ImportError(f"{top} is blocked: the runtime must not import it")
        return None
sys.meta_path.insert(0, _Block())
"""


@pytest.mark.slow
def test_installed_runtime_path_runs_with_torch_onnx_trainer_blocked(tmp_path: Path) -> None:
    """`pip install .` (no [train] extra, non-editable) then the whole runtime path — the shipped models
    from the installed package, policy, IK, planning, renderer, outputs — in a subprocess that cannot
    import torch, onnx, trainer or hil_sim."""
    if not (ROOT / "runtime" / "models" / "digit_5.onnx").exists():
        pytest.skip("no shipped models yet")
    site = tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--no-build-isolation",
                    "--target", str(site), str(ROOT)], check=True, cwd=tmp_path, capture_output=True, text=True)
    (tmp_path / "sitecustomize.py").write_text(BLOCK)
    env = {"PYTHONPATH": f"{tmp_path}:{site}", "PATH": "/usr/bin:/bin", "PYTHONNOUSERSITE": "1"}
    probe = ("import sys, runtime, runtime.cli as c\n"
             "assert runtime.__file__.startswith(sys.argv[1]), runtime.__file__\n"
             "rc = c.main(sys.argv[2:])\n"
             "bad = [m for m in sys.modules if m.split('.')[0] in ('torch', 'onnx', 'trainer', 'hil_sim')]\n"
             "assert not bad, bad\n"
             "sys.exit(rc)\n")
    out = subprocess.run([sys.executable, "-c", probe, str(site), "--digit", "5", "--preview", "--save",
                          str(tmp_path / "out")], env=env, cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    doc = json.loads((tmp_path / "out" / "digit5_000.json").read_text())
    assert doc["model"]["path"].startswith(str(site)) and doc["complete"]
    chk = subprocess.run([sys.executable, "-c", "import torch"], env=env, capture_output=True, text=True)
    assert chk.returncode != 0 and "blocked" in chk.stderr


def test_busy_port_is_refused(models: Path, capsys) -> None:
    import serial

    srv = serve()
    try:
        holder = serial.Serial(srv.port, exclusive=True)
        try:
            rc, _, err = run(["--digit", "3", "--models", str(models), "--port", srv.port], capsys)
        finally:
            holder.close()
    finally:
        srv.stop()
    assert rc == 1 and "cannot open serial port" in err and "busy" in err


def test_unreachable_point_mid_digit_stops_safely_with_partial_record(models: Path) -> None:
    """A box that does not fit (the fit check bypassed): the first waypoint out of reach raises before it
    is sent, the executor is made safe, and the record keeps the steps done and the error."""
    from runtime import kinematics as K
    from runtime.loop import SampleRecord, SimulatedExecutor, write_sample
    from runtime.planner import Planner
    from runtime.policy import load_policy

    geom = K.ArmGeometry.from_profile(PROFILE)
    box = dataclasses.replace(PROFILE.box, center_mm=(0.0, 180.0), size_mm=56.0)  # top rows beyond 200 mm
    pol = load_policy(models, 8)
    home = np.array([PROFILE.shoulder.home_deg, PROFILE.elbow.home_deg, PROFILE.pen_joint.home_deg])
    hit = None
    for seed in range(40):
        ex = SimulatedExecutor(geom, PROFILE.pen, home)
        rec = SampleRecord(8, 0, seed, pol.k)
        try:
            write_sample(pol, Planner(geom, box), ex, PROFILE.pen, np.random.default_rng(seed), rec)
        except K.KinematicsError as e:
            hit = (rec, ex, e)
            break
    assert hit is not None, "no sampled trajectory reached the unreachable rows"
    rec, ex, e = hit
    assert rec.error == str(e) and len(rec.steps) < pol.k
    assert ex.joints()[2] == pytest.approx(PROFILE.pen_joint.max_deg)  # pen up after the refusal
