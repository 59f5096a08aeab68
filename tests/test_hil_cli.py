"""cal-hil as a program: its endpoint lines, clean exits on SIGINT/SIGTERM with no leaked ptys,
one-line errors, --record outputs, and real-time mode."""

from __future__ import annotations

import csv
import io
import os
import re
import signal
import subprocess
import sys
import time

import cv2
import numpy as np
import pytest
from dynamixel_sdk import COMM_SUCCESS, PacketHandler, PortHandler

from firmware_proto.control_table import StatusWord
from firmware_proto.link import open_link
from firmware_proto.profile import load_profile
from hil_sim.harness import HilProcess
from runtime import kinematics as K

# cal-hil's own process life (signals, ports, clock): no firmware takes part: on the Python device only
pytestmark = [pytest.mark.hil, pytest.mark.firmware("python")]
PROFILE = load_profile()


def test_prints_one_line_per_endpoint_and_exits_cleanly_on_sigint(hil_factory) -> None:
    h = hil_factory("--can", "slcan")
    assert re.fullmatch(r"/dev/pts/\d+", h.serial)
    assert re.fullmatch(r"/dev/pts/\d+", h.can_slcan) and h.can_slcan != h.serial
    assert re.fullmatch(r"http://127\.0\.0\.1:\d+/snapshot\.jpg", h.camera)
    assert h.stream == h.camera.replace("snapshot.jpg", "stream.mjpg")
    with open_link("serial", h.serial, timeout_s=0.5) as link:
        assert link.read_field(PROFILE.bridge_id, "camera_url") == h.camera
        assert link.read_field(PROFILE.bridge_id, "status_word") & StatusWord.CAMERA_OK
    h.proc.send_signal(signal.SIGINT)
    assert h.proc.wait(timeout=10) == 0
    assert not os.path.exists(h.serial) and not os.path.exists(h.can_slcan)  # the ptys went with it


def test_sigterm_while_a_host_holds_the_port_open(hil_factory, monkeypatch) -> None:
    import dynamixel_sdk.port_handler

    monkeypatch.setattr(dynamixel_sdk.port_handler, "LATENCY_TIMER", 250)  # SDK's ~34 ms wait flakes under load
    h = hil_factory()
    port = PortHandler(h.serial)
    assert port.openPort()
    try:
        assert PacketHandler(2.0).ping(port, 1)[1] == COMM_SUCCESS
        assert h.stop() == 0
    finally:
        port.closePort()


def test_host_can_close_and_reopen_the_serial_port(hil) -> None:
    for _ in range(3):
        with open_link("serial", hil.serial, timeout_s=0.5) as link:
            assert link.ping(1) == 1060


@pytest.mark.parametrize("args,message", [
    (["--profile", "/nonexistent/arm.toml"], "device profile not found"),
    (["--faults", "stall=wrist@1s"], "unknown joint 'wrist'"),
    (["--firmware", "nosuch"], "unknown firmware backend 'nosuch'; known: python"),
])
def test_bad_input_is_one_clear_line_and_exit_2(args: list[str], message: str) -> None:
    r = subprocess.run([sys.executable, "-m", "hil_sim.cli", *args], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and message in lines[0], r.stderr
    assert r.stdout == ""


@pytest.mark.slow
def test_record_writes_board_png_tip_path_csv_and_gif(tmp_path) -> None:
    out = tmp_path / "rec"
    geom = K.ArmGeometry.from_profile(PROFILE)

    def ticks(x: float, y: float, z: float) -> tuple[int, int, int]:
        return tuple(int(t) for t in K.deg_to_ticks(K.paper_to_joints(geom, PROFILE.box, x, y, z).reshape(3)))

    with HilProcess.start("--record", str(out)) as h:
        with open_link("serial", h.serial, timeout_s=0.5) as link:
            for sid in (1, 2, 3):
                link.write_field(sid, "torque_enable", 1)
            link.stream_setpoints([ticks(8, 8, 5)] * 40 + [ticks(8, 8, 2)] * 20
                                  + [ticks(8 + k * 0.2, 8 + k * 0.2, 2) for k in range(61)]
                                  + [ticks(20, 20, 5)] * 20, 0.0)
        assert h.stop() == 0
    board = cv2.imread(str(out / "board.png"), cv2.IMREAD_GRAYSCALE)
    assert board is not None and (board < 128).sum() > 5000  # a 24 mm diagonal stroke, ~4 mm wide, 10 px/mm
    rows = list(csv.DictReader(io.StringIO((out / "tip_path.csv").read_text())))
    assert rows and {"t_s", "x_mm", "y_mm", "z"} <= set(rows[0])
    t = np.array([float(r["t_s"]) for r in rows])
    assert np.all(np.diff(t) > 0)
    assert min(float(r["z"]) for r in rows) < PROFILE.pen.contact_z
    from PIL import Image

    with Image.open(out / "writing.gif") as gif:
        assert gif.n_frames >= 3
    assert not list(out.glob("*.tmp"))


@pytest.mark.slow
def test_realtime_mode_moves_with_the_wall_clock(hil_factory) -> None:
    h = hil_factory("--realtime", "--no-camera")
    with open_link("serial", h.serial, timeout_s=0.5) as link:
        t0 = int(link.read_field(1, "realtime_tick"))
        link.write_field(1, "torque_enable", 1)
        link.write_field(1, "goal_position", 2048 + 400)
        time.sleep(0.6)  # no host traffic at all: the physics runs by itself
        t1 = int(link.read_field(1, "realtime_tick"))
        pos = int(link.read_field(1, "present_position"))
    assert (t1 - t0) % 32768 >= 300  # the simulated clock followed the wall clock
    assert abs(pos - (2048 + 400)) <= 12  # and the servo got there on its own
