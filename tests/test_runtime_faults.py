"""What a careless user, a slow camera and a vanishing device do to cal-runtime (reliability issue, items
2, 3, 4, 7, 12): one line on stderr, a non-zero exit, the pen up, and a partial record that names the error.
"""

from __future__ import annotations

import http.server
import json
import os
import signal
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

import pytest

from firmware_proto.control_table import StatusWord, ticks_to_deg
from firmware_proto.link import open_link
from firmware_proto.profile import load_profile
from hil_sim.harness import HilProcess
from runtime import cli

pytestmark = pytest.mark.hil

ROOT = Path(__file__).resolve().parents[1]
MODELS = ROOT / "runtime" / "models"
PROFILE = load_profile()
CONTACT_DEG = PROFILE.pen_z_to_deg(PROFILE.pen.contact_z)


def counters(port: str) -> dict:
    with open_link("serial", port, timeout_s=0.05, retries=8) as link:
        return {"accepted": int(link.read_field(200, "setpoints_accepted")),
                "status_word": int(link.read_field(200, "status_word")),
                "pen_deg": ticks_to_deg(int(link.read_field(3, "present_position")))}


def error_lines(err: str) -> list[str]:
    assert "Traceback" not in err, err
    return [ln for ln in err.splitlines() if ln.startswith("error:") or ": error:" in ln]


def wait_for_watchdog_trip(port: str) -> None:
    deadline = time.monotonic() + 30
    while not counters(port)["status_word"] & StatusWord.WATCHDOG:
        assert time.monotonic() < deadline, "the watchdog never tripped after the host went silent"
        time.sleep(1.5)  # each look is host traffic that feeds the watchdog


class _Proxy(http.server.BaseHTTPRequestHandler):
    target = ""
    delay_s = 0.3

    def log_message(self, *args):
        pass

    def do_GET(self):  # noqa: N802
        time.sleep(self.delay_s)
        data = urllib.request.urlopen(self.target, timeout=5).read()
        self.send_response(200)
        self.send_header("Content-Type", "image/jpeg")
        self.send_header("Content-Length", str(len(data)))
        self.end_headers()
        self.wfile.write(data)


def test_slow_first_frame_after_a_watchdog_trip_is_no_device_fault(hil_factory, tmp_path: Path, capsys) -> None:
    """Item 2: the previous host's watchdog trip is expected before torque goes on, also while a slow camera
    is waited for; and an unreachable camera says so."""
    h = hil_factory("--fast", "--serial", "pty")
    base = ["--port", h.serial, "--digit", "1", "--models", str(MODELS), "--no-home", "--overwrite"]
    assert cli.main([*base, "--save", str(tmp_path / "a")]) == 0
    wait_for_watchdog_trip(h.serial)
    proxy = type("P", (_Proxy,), {"target": h.camera})
    srv = http.server.ThreadingHTTPServer(("127.0.0.1", 0), proxy)
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    try:
        url = f"http://127.0.0.1:{srv.server_address[1]}/snapshot.jpg"
        assert cli.main([*base, "--camera", url, "--save", str(tmp_path / "b")]) == 0, capsys.readouterr().err
    finally:
        srv.shutdown()
        srv.server_close()
    wait_for_watchdog_trip(h.serial)
    capsys.readouterr()
    assert cli.main([*base, "--camera", "http://127.0.0.1:9/none.jpg"]) == 1
    lines = error_lines(capsys.readouterr().err)
    assert len(lines) == 1 and "camera unreachable" in lines[0], lines


@pytest.mark.parametrize("kind", ["read-only dir", "existing file"])
def test_unwritable_save_is_refused_before_any_motion(hil_factory, tmp_path: Path, capsys, kind: str) -> None:
    """Item 3: found before torque goes on, not after the digit is written."""
    h = hil_factory("--fast", "--serial", "pty")
    if kind == "read-only dir":
        target = tmp_path / "ro"
        target.mkdir()
        target.chmod(0o500)
        if os.access(target, os.W_OK):  # root writes anywhere on a normal file system; not into /proc
            target = Path("/proc/cal-robot-out")
    else:
        target = tmp_path / "file"
        target.write_text("keep me")
    rc = cli.main(["--port", h.serial, "--digit", "1", "--models", str(MODELS), "--save", str(target)])
    lines = error_lines(capsys.readouterr().err)
    assert rc == 1 and len(lines) == 1 and "--save" in lines[0], lines
    assert counters(h.serial)["accepted"] == 0  # nothing moved
    if kind == "existing file":
        assert target.read_text() == "keep me"  # nothing lost


def _runtime(args: list[str]) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "runtime.cli", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, cwd=ROOT)


def _wait_pen_down(watch, p: subprocess.Popen) -> None:
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and p.poll() is None:
        if ticks_to_deg(int(watch.read_field(3, "present_position"))) < CONTACT_DEG:
            return
        time.sleep(0.02)
    pytest.fail("the arm never put the pen down")


def test_device_vanishing_mid_digit_is_one_line_and_a_partial_record(tmp_path: Path) -> None:
    """Item 4: kill -9 of the emulator while writing: no traceback, the partial JSON names the error."""
    h = HilProcess.start("--fast", "--serial", "pty", "--can", "slcan")
    try:
        p = _runtime(["--port", h.serial, "--digit", "0", "--models", str(MODELS), "--count", "4", "--save",
                      str(tmp_path), "--pace", "realtime", "--speed", "8"])
        with open_link("can", h.slcan_channel, interface="slcan", timeout_s=0.1, retries=5) as watch:
            _wait_pen_down(watch, p)
            time.sleep(0.3)
            h.proc.kill()
        out, err = p.communicate(timeout=120)
    finally:
        h.stop()
    assert p.returncode == 1, err
    lines = error_lines(err)
    assert len(lines) == 1 and "is the device still connected" in lines[0], err
    doc = json.loads((tmp_path / "digit0_000.json").read_text())
    assert doc["complete"] is False and doc["error"] and "device still connected" in doc["error"]


def test_sigterm_mid_digit_is_ctrl_c(hil_factory, tmp_path: Path) -> None:
    """Item 7: what `timeout` and systemd send: message, partial record naming it, pen up, exit 143."""
    h = hil_factory("--fast", "--serial", "pty", "--can", "slcan")
    p = _runtime(["--port", h.serial, "--digit", "0", "--models", str(MODELS), "--save", str(tmp_path),
                  "--pace", "realtime", "--speed", "8"])
    with open_link("can", h.slcan_channel, interface="slcan", timeout_s=0.1, retries=5) as watch:
        _wait_pen_down(watch, p)
        time.sleep(0.3)
        p.send_signal(signal.SIGTERM)
        out, err = p.communicate(timeout=60)
        pen_after = ticks_to_deg(int(watch.read_field(3, "present_position")))
    assert p.returncode == 143, err
    assert "terminated: pen up, holding position" in err and "Traceback" not in err
    doc = json.loads((tmp_path / "digit0_000.json").read_text())
    assert doc["complete"] is False and "SIGTERM" in doc["error"]
    assert pen_after > CONTACT_DEG


def test_disabled_watchdog_is_warned_about(hil_factory, capsys) -> None:
    """Item 12: watchdog_timeout 0 leaves the pen down with torque on when the host dies: say so."""
    h = hil_factory("--fast", "--serial", "pty")
    with open_link("serial", h.serial, timeout_s=0.05, retries=8) as link:
        link.write_field(200, "watchdog_timeout", 0)
    assert cli.main(["--port", h.serial, "--digit", "1", "--models", str(MODELS), "--no-home"]) == 0
    err = capsys.readouterr().err
    assert "watchdog_timeout is 0" in err
    assert cli.main(["--port", h.serial, "--home"]) == 0
    assert "watchdog_timeout is 0" in capsys.readouterr().err


def test_a_reply_timeout_that_outlasts_the_watchdog_is_warned_about(hil_factory) -> None:
    """Retrying with --timeout 0.2 can leave the serial line quiet 0.6 s, past the 500 ms watchdog: say so
    (the defaults stay far inside it, tests/test_link_retries.py)."""
    from runtime.policy import load_policy
    from runtime.session import Session

    h = hil_factory("--fast", "--serial", "pty")
    pol = load_policy(MODELS, 1)
    for timeout_s, warned in ((0.2, True), (None, False)):
        said: list[str] = []
        with Session.open("serial", h.serial, timeout_s=timeout_s, warn=said.append) as s:
            s.prepare(pol)
        assert any("quiet 0.60 s" in m and "below 0.17 s" in m for m in said) is warned, said
