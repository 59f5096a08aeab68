"""End to end: cal-runtime writes digits on `cal-hil` (a real subprocess on real ptys) over serial and CAN.

Each test starts its own emulator (a fresh, empty whiteboard) through hil_sim's `hil_factory`
fixture (hil_sim/pytest_plugin.py, the package's pytest plugin). Most runs call `runtime.cli.main` in this
process (the emulator is still a separate process behind a pty); the CAN runs and the Ctrl-C run
start `cal-runtime` as a subprocess in which importing torch fails.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from firmware_proto.control_table import ticks_to_deg
from firmware_proto.link import open_link
from firmware_proto.profile import load_profile
from runtime import cli
from runtime.policy import load_policy
from runtime.render import render_trajectory

pytestmark = pytest.mark.hil

ROOT = Path(__file__).resolve().parents[1]
PROFILE = load_profile()
SHIPPED = ROOT / "runtime" / "models"
BLOCK_TORCH = """
import sys
class _Block:
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in ("torch", "trainer", "hil_sim"):
            raise ImportError(f"{name} is blocked: the runtime must not import it")
        return None
sys.meta_path.insert(0, _Block())
"""


@pytest.fixture(scope="module")
def models(tmp_path_factory) -> Path:
    """The shipped (or trainer --quick) models when all ten exist, else real ONNX test models."""
    if all((SHIPPED / f"digit_{d}.onnx").exists() for d in range(10)):
        return SHIPPED
    sys.path.insert(0, str(Path(__file__).parent))
    from test_runtime_policy import write_step_model

    d = tmp_path_factory.mktemp("models")
    for digit in range(10):
        write_step_model(d / f"digit_{digit}.onnx", digit, seed=digit)
    return d


def check_outputs(out: Path, digit: int, sample: int = 0, complete: bool = True) -> dict:
    stem = out / f"digit{digit}_{sample:03d}"
    doc = json.loads(stem.with_suffix(".json").read_text())
    assert doc["complete"] is complete, doc["error"]
    assert doc["mode"] == "arm" and doc["digit"] == digit
    if complete:
        k = load_policy(Path(doc["model"]["path"]).parent, digit).k  # the model's own k (an option may change it)
        assert len(doc["points"]) == k == doc["k"] == len(doc["pen_down"]) == len(doc["device_status"])
        img = cv2.imread(str(stem) + ".png", cv2.IMREAD_GRAYSCALE)
        board = cv2.imread(str(stem) + "_board.png", cv2.IMREAD_GRAYSCALE)
        assert img.shape == (28, 28) and board.shape == (280, 280)
        for st in doc["device_status"]:
            assert "TORQUE_ON" in st["flags"] and not st["faults"]
    assert_commands_within_limits(doc)
    return doc


def assert_commands_within_limits(doc: dict) -> None:
    """Every setpoint the host streamed, converted back to degrees, is inside the device's limits."""
    lim = doc["device"]["limits_deg"]
    ticks = np.array([t for jc in doc["joint_commands"] for m in jc["moves"] for t in m["ticks"]]).reshape(-1, 3)
    for j, name in enumerate(("shoulder", "elbow", "pen")):
        deg = np.array([ticks_to_deg(int(t)) for t in ticks[:, j]])
        tol = 360.0 / 4096  # one tick of rounding
        assert (deg >= lim[name][0] - tol).all() and (deg <= lim[name][1] + tol).all(), name


def device_counters(port: str, **opts) -> dict:
    with open_link("serial", port, timeout_s=0.05, retries=8, **opts) as link:
        return {"rejected": int(link.read_field(200, "setpoints_rejected")),
                "accepted": int(link.read_field(200, "setpoints_accepted")),
                "pen_deg": ticks_to_deg(int(link.read_field(3, "present_position"))),
                "status_word": int(link.read_field(200, "status_word"))}


def test_second_session_recovers_from_the_watchdog_trip_the_first_left(hil_factory, models: Path,
                                                                        tmp_path: Path, capsys) -> None:
    """A clean exit leaves the host silent, so the bridge's watchdog drops torque; the next run must carry on."""
    from firmware_proto.control_table import StatusWord

    h = hil_factory("--fast", "--serial", "pty")
    args = ["--port", h.serial, "--digit", "1", "--models", str(models), "--overwrite"]  # one board, two runs
    assert cli.main([*args, "--save", str(tmp_path / "a")]) == 0
    deadline = time.monotonic() + 10
    while not device_counters(h.serial)["status_word"] & StatusWord.WATCHDOG:
        assert time.monotonic() < deadline, "the watchdog never tripped after the host went silent"
        time.sleep(1.0)
    assert cli.main([*args, "--save", str(tmp_path / "b")]) == 0
    cap = capsys.readouterr()
    assert "re-enabling torque" in cap.out + cap.err
    check_outputs(tmp_path / "b", 1)


def test_servo_limits_narrower_than_the_bridge_are_respected(hil_factory, models: Path, tmp_path: Path,
                                                             capsys) -> None:
    """An elbow whose stored max_position_limit is narrower than the bridge's range refuses SYNC WRITE goals
    silently (no reply); the runtime must read the servo's own limits and refuse before sending any goal."""
    from firmware_proto.control_table import deg_to_ticks

    h = hil_factory("--fast", "--serial", "pty")
    with open_link("serial", h.serial, timeout_s=0.05, retries=8) as link:
        link.write_field(2, "torque_enable", 0)
        link.write_field(2, "max_position_limit", deg_to_ticks(100.0))  # the box needs up to ~110 deg
    rc = cli.main(["--port", h.serial, "--digit", "1", "--models", str(models), "--save", str(tmp_path)])
    cap = capsys.readouterr()
    assert rc == 1
    assert "servo 2 (elbow) accepts only" in cap.err and "does not fit the arm" in cap.err
    c = device_counters(h.serial)
    assert c["rejected"] == 0 and c["accepted"] == 0


@pytest.mark.parametrize("digit", range(10))
def test_every_digit_over_serial(hil_factory, models: Path, tmp_path: Path, digit: int) -> None:
    h = hil_factory("--fast", "--serial", "pty", "--seed", str(digit))
    rc = cli.main(["--port", h.serial, "--digit", str(digit), "--models", str(models), "--seed", str(digit),
                   "--save", str(tmp_path)])
    assert rc == 0
    doc = check_outputs(tmp_path, digit)
    assert doc["link"]["pace"] == "asap" and doc["camera"] == h.camera
    c = device_counters(h.serial)
    assert c["rejected"] == 0 and c["accepted"] >= doc["setpoints_sent"]


def test_hil_camera_path_agrees_with_renderer(hil_factory, models: Path, tmp_path: Path) -> None:
    """The same trajectory through arm dynamics + camera + vision vs the coverage renderer.

    Measure: Pearson correlation of the two 28x28 images (and soft IoU = sum min / sum max).
    Threshold: corr >= 0.9 and IoU >= 0.65 for each of three digits (measured over 20 runs, digits 0-9 x
    2 seeds with the quick models: corr mean 0.985, min 0.952; IoU mean 0.864, min 0.751).
    """
    scores = []
    for digit in (0, 3, 8):
        h = hil_factory("--fast", "--serial", "pty")  # a clean board for each
        out = tmp_path / str(digit)
        assert cli.main(["--port", h.serial, "--digit", str(digit), "--models", str(models), "--save", str(out),
                         "--no-home"]) == 0
        doc = check_outputs(out, digit)
        cam = cv2.imread(str(out / f"digit{digit}_000.png"), cv2.IMREAD_GRAYSCALE).astype(np.float32) / 255.0
        ref = render_trajectory(np.array(doc["points"]), PROFILE.pen, curve=_curve(models, digit))
        if ref.sum() < 5.0:
            continue  # (almost) no ink: nothing to compare
        corr = float(np.corrcoef(cam.ravel(), ref.ravel())[0, 1])
        iou = float(np.minimum(cam, ref).sum() / np.maximum(cam, ref).sum())
        scores.append((digit, corr, iou))
    assert scores, "no digit left ink"
    for _digit, corr, iou in scores:
        assert corr >= 0.9 and iou >= 0.65, scores


def test_mjpeg_stream_camera_through_videocapture(hil_factory, models: Path, tmp_path: Path) -> None:
    """--camera pointing at the emulator's MJPEG stream: the cv2.VideoCapture path, fresh frames only."""
    h = hil_factory("--fast", "--serial", "pty")
    stream = h.endpoints["stream"]
    assert cli.main(["--port", h.serial, "--digit", "3", "--models", str(models), "--camera", stream,
                     "--save", str(tmp_path)]) == 0
    doc = check_outputs(tmp_path, 3)
    assert doc["camera"] == stream
    cam = cv2.imread(str(tmp_path / "digit3_000.png"), cv2.IMREAD_GRAYSCALE).astype(np.float32) / 255.0
    ref = render_trajectory(np.array(doc["points"]), PROFILE.pen, curve=_curve(models, 3))
    if ref.sum() > 5.0:  # a stale frame would miss the last strokes and lose this agreement
        assert np.corrcoef(cam.ravel(), ref.ravel())[0, 1] >= 0.85


def _curve(models: Path, digit: int):
    """The model's path through its points (runtime/curve.py): what the arm drew."""
    from runtime.policy import load_policy

    return load_policy(models, digit).info.curve


def run_runtime_subprocess(args: list[str], tmp_path: Path, **kw) -> subprocess.Popen:
    (tmp_path / "sitecustomize.py").write_text(BLOCK_TORCH)
    env = {**os.environ, "PYTHONPATH": f"{tmp_path}:{ROOT}"}
    probe = ("import sys, runtime.cli as c\nrc = c.main(sys.argv[1:])\n"
             "assert 'torch' not in sys.modules\nsys.exit(rc)\n")
    return subprocess.Popen([sys.executable, "-c", probe, *args], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, **kw)


@pytest.mark.parametrize("digit", [1, 7])
def test_digits_over_can_slcan_without_torch(hil_factory, models: Path, tmp_path: Path, digit: int) -> None:
    h = hil_factory("--fast", "--serial", "none", "--can", "slcan")
    p = run_runtime_subprocess(["--can-interface", "slcan", "--can-channel", h.slcan_channel, "--digit", str(digit),
                                "--models", str(models), "--save", str(tmp_path)], tmp_path)
    out, err = p.communicate(timeout=120)
    assert p.returncode == 0, err
    doc = check_outputs(tmp_path, digit)
    assert doc["link"]["backend"] == "CanLink"


def test_noisy_link_completes_with_no_command_outside_limits(hil_factory, models: Path, tmp_path: Path) -> None:
    """Byte corruption and byte drops both ways: retries and the resent final setpoint carry the run."""
    h = hil_factory("--fast", "--serial", "pty", "--faults", "corrupt=0.002,drop_bytes=0.002", "--seed", "5")
    rc = cli.main(["--port", h.serial, "--digit", "8", "--models", str(models), "--save", str(tmp_path),
                   "--retries", "10"])
    assert rc == 0
    check_outputs(tmp_path, 8)
    c = device_counters(h.serial)
    assert c["rejected"] == 0  # the device never saw (and refused) a goal outside its limits


@pytest.mark.parametrize("fault, expect", [
    ("overload=elbow@1.2s", "servo 2: overload"),
    ("brownout=@1.2s", "brownout"),
    ("camera_freeze=@1.0s", "keeps returning the very same frame"),
])
def test_fault_mid_digit_leaves_arm_safe_and_saves_partial(hil_factory, models: Path, tmp_path: Path, capsys,
                                                           fault: str, expect: str) -> None:
    h = hil_factory("--fast", "--serial", "pty", "--faults", fault)
    rc = cli.main(["--port", h.serial, "--digit", "8", "--models", str(models), "--save", str(tmp_path)])
    err = capsys.readouterr().err
    assert rc == 1
    lines = [ln for ln in err.splitlines() if ln.startswith("error:")]
    assert len(lines) == 1 and expect in lines[0], err
    doc = check_outputs(tmp_path, 8, complete=False)
    assert doc["error"] and expect in "error: " + doc["error"]
    if fault.startswith("overload"):
        # the pen servo still has torque: make_safe lifted it
        assert device_counters(h.serial)["pen_deg"] > PROFILE.pen_z_to_deg(PROFILE.pen.contact_z)


def test_estop_from_a_second_host_mid_digit(hil_factory, models: Path, tmp_path: Path, capsys) -> None:
    """An e-stop latched over CAN while the runtime writes over serial: it stops with a clear error."""
    h = hil_factory("--fast", "--serial", "pty", "--can", "slcan")
    done = threading.Event()

    def press() -> None:  # watch the pen over CAN; latch the e-stop once it is on the board
        contact_deg = PROFILE.pen_z_to_deg(PROFILE.pen.contact_z)
        with open_link("can", h.slcan_channel, interface="slcan", timeout_s=0.1, retries=5) as link:
            deadline = time.monotonic() + 30
            while time.monotonic() < deadline:
                if ticks_to_deg(int(link.read_field(3, "present_position"))) < contact_deg:
                    time.sleep(0.2)
                    link.estop()
                    done.set()
                    return
                time.sleep(0.02)

    t = threading.Thread(target=press)
    t.start()
    rc = cli.main(["--port", h.serial, "--digit", "5", "--models", str(models), "--save", str(tmp_path),
                   "--speed", "20", "--pace", "realtime"])
    t.join(timeout=10)
    err = capsys.readouterr().err
    assert done.is_set()
    assert rc == 1 and "e-stop latched" in err, err
    check_outputs(tmp_path, 5, complete=False)


def test_ctrl_c_mid_digit_lifts_pen_and_exits_130(hil_factory, models: Path, tmp_path: Path) -> None:
    """SIGINT while the pen is on the board (watched over CAN from a second host): pen up, partial output, 130."""
    h = hil_factory("--fast", "--serial", "pty", "--can", "slcan")
    # Slow enough (8 mm/s) that a loaded machine still interrupts it mid-digit; started with SIGINT ignored, as
    # a background shell (`cmd &`) starts its children, which cal-runtime must override to stay stoppable.
    p = run_runtime_subprocess(["--port", h.serial, "--digit", "0", "--models", str(models), "--save",
                                str(tmp_path), "--pace", "realtime", "--speed", "8"], tmp_path,
                               preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
    contact_deg = PROFILE.pen_z_to_deg(PROFILE.pen.contact_z)
    pen_down_seen = False
    with open_link("can", h.slcan_channel, interface="slcan", timeout_s=0.1, retries=5) as watch:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and p.poll() is None:
            if ticks_to_deg(int(watch.read_field(3, "present_position"))) < contact_deg:
                pen_down_seen = True
                break
            time.sleep(0.02)
        assert pen_down_seen, "the arm never put the pen down"
        time.sleep(0.3)  # mid-stroke
        p.send_signal(signal.SIGINT)
        out, err = p.communicate(timeout=60)
        pen_after = ticks_to_deg(int(watch.read_field(3, "present_position")))
    assert p.returncode == 130, err
    assert "interrupted: pen up, holding position" in err
    doc = json.loads((tmp_path / "digit0_000.json").read_text())
    assert doc["complete"] is False and 0 < len(doc["points"]) < load_policy(models, 0).k
    assert_commands_within_limits(doc)
    assert pen_after > contact_deg


def test_arm_commands_and_device_dry_run(hil_factory, models: Path, capsys) -> None:
    h = hil_factory("--fast", "--serial", "pty")
    port = ["--port", h.serial]
    assert cli.main([*port, "--status"]) == 0
    out = capsys.readouterr().out
    assert "status: READY" in out and "id 3:" in out and "faults: none" in out
    assert cli.main([*port, "--pen", "down"]) == 0
    assert device_counters(h.serial)["pen_deg"] < PROFILE.pen_z_to_deg(PROFILE.pen.contact_z)
    assert cli.main([*port, "--home"]) == 0
    c = device_counters(h.serial)
    assert c["pen_deg"] == pytest.approx(PROFILE.pen_joint.home_deg, abs=3.0)
    # dry run against the device: plans with its geometry, moves nothing
    before = device_counters(h.serial)["accepted"]
    assert cli.main([*port, "--digit", "6", "--models", str(models), "--dry-run"]) == 0
    assert "dry-run: device on" in capsys.readouterr().out
    assert device_counters(h.serial)["accepted"] == before
    # e-stop latches; writing is then refused until it is cleared
    assert cli.main([*port, "--estop"]) == 0
    assert device_counters(h.serial)["status_word"] & 0x0008
    assert cli.main([*port, "--digit", "6", "--models", str(models)]) == 1
    assert "e-stop is latched" in capsys.readouterr().err
    assert cli.main([*port, "--clear-estop"]) == 0
    assert not device_counters(h.serial)["status_word"] & 0x0008


def test_fully_pressed_pen_counts_as_done(hil_factory) -> None:
    """z = 0 presses the brush into the board: the pen servo never reaches its goal angle, and the move
    must still end (the pen is resting on the board), not time out."""
    from runtime.arm import Arm
    from runtime.planner import Planner

    h = hil_factory("--fast", "--serial", "pty")
    with open_link("serial", h.serial, timeout_s=0.05, retries=3) as link:
        arm = Arm(link, pace="asap")
        info = arm.connect()
        arm.torque(True)
        pl = Planner(info.geom, info.box)
        for m in pl.step(None, (8.0, 8.0, 0.0), 0, arm.present_deg(), None):
            arm.execute(m)
        moves = pl.step((8.0, 8.0, 0.0), (20.0, 20.0, 0.0), 1, arm.joints(), (8.0, 8.0, 0.0))
        statuses = [arm.execute(m) for m in moves]
        assert any(st.get("pen_resting_on_board") for st in statuses)
        assert not arm.status()["faults"]


def test_slow_camera_does_not_starve_the_watchdog(hil_factory, models: Path, tmp_path: Path) -> None:
    """An IP camera slower than the bridge's 500 ms watchdog: the runtime keeps the link alive while it
    waits for the frame, so torque stays on and the digit completes."""
    import http.server
    import urllib.request

    h = hil_factory("--fast", "--serial", "pty")

    class SlowProxy(http.server.BaseHTTPRequestHandler):
        def log_message(self, *args):
            pass

        def do_GET(self):  # noqa: N802
            time.sleep(0.65)
            data = urllib.request.urlopen(h.camera, timeout=5).read()
            self.send_response(200)
            self.send_header("Content-Type", "image/jpeg")
            self.send_header("Content-Length", str(len(data)))
            self.end_headers()
            self.wfile.write(data)

    srv = http.server.ThreadingHTTPServer(("127.0.0.1", 0), SlowProxy)
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    try:
        url = f"http://127.0.0.1:{srv.server_address[1]}/snapshot.jpg"
        rc = cli.main(["--port", h.serial, "--digit", "1", "--models", str(models), "--camera", url,
                       "--save", str(tmp_path), "--no-home"])
    finally:
        srv.shutdown()
        srv.server_close()
    assert rc == 0
    doc = check_outputs(tmp_path, 1)
    assert min(s["grab_s"] for s in doc["timings"]["per_step"]) > 0.6
