"""cal-proto against the emulator (`cal-hil` as a subprocess): every subcommand over serial and over CAN (slcan),
sniff with dynamixel-sdk and CanLink as the host programs, python-can logs, replay."""

from __future__ import annotations

import json
import re
import select
import signal
import subprocess
import sys

import can
import cantools
import pytest

from firmware_proto.can_codec import DBC_NAME
from firmware_proto.link import open_link
from hil_sim.harness import HilProcess
from tools.cal_proto.cli import main

pytestmark = pytest.mark.hil


@pytest.fixture(scope="module")
def emu(hil_firmware: str):
    with HilProcess.start("--can", "slcan", "--no-camera", "--firmware", hil_firmware) as h:
        yield h


@pytest.fixture(params=["serial", "can"])
def link_args(request, emu) -> list[str]:
    return ["--port", emu.serial] if request.param == "serial" else ["--can-channel", emu.slcan_channel]


def run(capsys, *argv: str) -> tuple[int, str, str]:
    rc = main(list(argv))
    out = capsys.readouterr()
    return rc, out.out, out.err


def test_ping_scan_table(link_args, capsys):
    rc, out, _ = run(capsys, "ping", *link_args)
    assert rc == 0 and out.count("model 1060 (XL430-W250)") == 3 and "cal-robot bridge" in out
    rc, out, _ = run(capsys, "scan", "--ids", "1-5,200", *link_args)
    assert rc == 0 and "-- 4 found" in out
    rc, out, _ = run(capsys, "table", "--id", "200", *link_args)
    assert rc == 0 and "camera_url" in out and "elbow_max                1500 x 0.1 deg = 150 deg" in out


def test_ping_and_scan_json_are_one_parseable_object(link_args, capsys):
    rc, out, _ = run(capsys, "ping", "--json", *link_args)
    doc = json.loads(out)
    assert rc == 0 and doc["failed"] == 0 and [r["id"] for r in doc["ping"]] == [1, 2, 3, 200]
    assert [r["model"] for r in doc["ping"]] == [1060, 1060, 1060, 0x0CA1] and all(r["round_trip_ms"] > 0
                                                                                  for r in doc["ping"])
    rc, out, _ = run(capsys, "ping", "--json", "--id", "7", *link_args)
    doc = json.loads(out)
    assert rc == 1 and doc["failed"] == 1 and doc["ping"][0]["ok"] is False and "no reply" in doc["ping"][0]["error"]
    rc, out, _ = run(capsys, "monitor", "--once", "--json", *link_args)
    doc = json.loads(out)
    assert rc == 0 and [r["id"] for r in doc["servos"]] == [1, 2, 3] and all(r["ok"] for r in doc["servos"])
    assert doc["bridge"]["id"] == 200 and "status_word" in doc["bridge"] and "present_deg" in doc["servos"][0]
    rc, out, _ = run(capsys, "scan", "--json", "--ids", "1-5,200", *link_args)
    doc = json.loads(out)
    assert rc == 0 and doc["found"] == 4 and sorted(r["id"] for r in doc["scan"]) == [1, 2, 3, 200]


def test_move_reaches_the_goal_and_limits_are_refused(link_args, capsys):
    rc, out, _ = run(capsys, "move", "--joint", "elbow", "--deg", "30", *link_args)
    assert rc == 0 and "elbow: settled at" in out
    rc, out, _ = run(capsys, "read", "2", "present_position", *link_args)
    deg = float(out.split("ticks = ")[1].split(" deg")[0])
    assert abs(deg - 30) < 2.0  # the emulated servo really went there (deadband + backlash allow ~1 deg)
    rc, _, err = run(capsys, "move", "--joint", "elbow", "--deg", "-170", *link_args)
    assert rc == 1 and "outside the device's limits" in err
    rc, _, err = run(capsys, "write", "2", "goal_position", "4000", *link_args)
    assert rc == 1 and "DATA_LIMIT" in err


def test_monitor_once_shows_every_servo_and_the_bridge(link_args, capsys):
    rc, out, _ = run(capsys, "monitor", "--once", *link_args)
    assert rc == 0
    rows = out.splitlines()
    assert rows[1].split()[:3] == ["id", "joint", "torque"]
    assert [r.split()[1] for r in rows[2:5]] == ["shoulder", "elbow", "pen"]
    assert rows[5].startswith("bridge 200: status_word") and "READY" in rows[5]


def test_pen_estop_reboot(link_args, capsys):
    assert run(capsys, "pen", "up", *link_args)[0] == 0
    rc, out, _ = run(capsys, "estop", *link_args)
    assert rc == 0 and "ESTOP" in out
    rc, out, _ = run(capsys, "monitor", "--once", *link_args)
    assert "estop LATCHED" in out and out.count(" off ") >= 3
    rc, out, _ = run(capsys, "reboot", *link_args)
    assert rc == 0 and "rebooted" in out
    rc, out, _ = run(capsys, "monitor", "--once", *link_args)
    assert "estop off" in out


class SniffProcess:
    """`cal-proto sniff` as a subprocess; returns its output when stopped with SIGTERM (like Ctrl-C)."""

    def __init__(self, *args: str) -> None:
        self.proc = subprocess.Popen([sys.executable, "-m", "tools.cal_proto", "sniff", *args],
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        r, _, _ = select.select([self.proc.stdout], [], [], 30)
        first = self.proc.stdout.readline() if r else ""
        if not first.startswith("host side: "):
            self.proc.kill()
            raise AssertionError(f"sniff did not start: {first!r} {self.proc.stderr.read()}")
        self.host_path = first.split()[2]

    def stop(self) -> tuple[int, str, str]:
        self.proc.send_signal(signal.SIGTERM)
        out, err = self.proc.communicate(timeout=10)
        return self.proc.returncode, out, err


def test_sniff_serial_with_dynamixel_sdk_as_the_host_then_replay(emu, tmp_path, capsys, monkeypatch):
    import dynamixel_sdk.port_handler
    from dynamixel_sdk import COMM_SUCCESS, PacketHandler, PortHandler

    # The SDK's reply timeout (~34 ms at 1 Mbaud) is shorter than two hops through a sniffer on a loaded
    # 2-core machine; a longer latency timer keeps the test about the sniffer, not about CPU contention.
    monkeypatch.setattr(dynamixel_sdk.port_handler, "LATENCY_TIMER", 250)

    log = tmp_path / "sdk.jsonl"
    sn = SniffProcess("--host-side", str(tmp_path / "arm"), "--device", emu.serial, "--log", str(log))
    try:
        port = PortHandler(str(tmp_path / "arm"))  # through the symlink, as a user would
        assert port.openPort() and port.setBaudRate(1_000_000)
        ph = PacketHandler(2.0)
        model, res, err = ph.ping(port, 2)
        assert res == COMM_SUCCESS and model == 1060
        res, err = ph.write1ByteTxRx(port, 2, 64, 1)
        res, err = ph.write4ByteTxRx(port, 2, 116, 4000)  # beyond max_position_limit: the device refuses
        assert res == COMM_SUCCESS and err == 6
        pos, res, err = ph.read4ByteTxRx(port, 2, 132)
        assert res == COMM_SUCCESS
        port.closePort()
    finally:
        rc, out, err = sn.stop()
    assert rc == 0, err
    assert "PING id 2 (elbow)" in out and "ping reply: model_number 1060" in out
    assert "WRITE id 2 (elbow): 4 B at 116" in out and "goal_position [116, 4 B] = 4000 ticks" in out
    assert "STATUS id 2 (elbow): error 0x06 DATA_LIMIT" in out
    assert f"present_position [132, 4 B] = {pos} ticks" in out
    assert "-- 4 frames host->dev, 4 dev->host; 4 replies paired" in out
    assert not (tmp_path / "arm").exists()  # the symlink goes with the sniffer
    recs = [json.loads(ln) for ln in log.read_text().splitlines()]
    assert recs[-1]["type"] == "summary" and recs[-1]["replies_paired"] == 4

    rc, out, _ = run(capsys, "replay", str(log), "--port", emu.serial, "--speed", "4")
    assert rc == 0
    assert "the device sent 4 replies (recorded: 4)" in out and "match the recording: {0: 3, 6: 1}" in out


@pytest.mark.parametrize("suffix", [".log", ".blf", ".jsonl"])
def test_sniff_can_writes_python_can_logs_that_decode_and_replay(emu, tmp_path, capsys, suffix):
    log = tmp_path / f"bus{suffix}"
    sn = SniffProcess("--can", "--host-side", str(tmp_path / "canarm"), "--device", emu.can_slcan,
                      "--log", str(log))
    try:
        with open_link("can", f"{sn.host_path}@1000000", interface="slcan", timeout_s=0.5) as link:
            assert link.read_field(1, "model_number") == 1060
            link.write_field(3, "torque_enable", 0)
    finally:
        rc, out, err = sn.stop()
    assert rc == 0, err
    assert "REG_READ_REQ (node 1)" in out and "model_number [0, 2 B]" in out
    assert "REG_WRITE_RESP" in out and "error: ok" in out
    assert "0 CRC errors, 0 other corrupt, 0 garbage bytes" in out  # slcan commands and acks are not corruption
    if suffix == ".jsonl":  # raw slcan bytes: replayed into the adapter's port as they were
        rc, out, _ = run(capsys, "decode", "--file", str(log))
        assert rc == 0 and "REG_READ_RESP" in out and "model_number [0, 2 B] = 1060" in out
        rc, out, _ = run(capsys, "replay", str(log), "--port", emu.can_slcan, "--speed", "4")
        assert rc == 0 and "match the recording" in out and "the device sent 2 replies (recorded: 2)" in out
        return
    msgs = list(can.LogReader(str(log)))
    db = _db()
    names = [db.get_message_by_frame_id(m.arbitration_id).name for m in msgs]
    assert "REG_READ_REQ" in names and "REG_READ_RESP" in names and "REG_WRITE_REQ" in names
    assert {m.is_rx for m in msgs} == {True, False}  # both directions, marked

    rc, out, _ = run(capsys, "decode", "--file", str(log))
    assert rc == 0 and "present_position" not in out and "model_number" in out
    rc, out, _ = run(capsys, "replay", str(log), "--can-channel", emu.slcan_channel, "--speed", "4")
    assert rc == 0 and "match the recording" in out


def _db():
    from importlib import resources

    return cantools.database.load_string(resources.files("firmware_proto").joinpath(DBC_NAME).read_text())


def test_unplugged_can_and_serial_ports_are_one_line_errors(capsys, tmp_path):
    for name, args in (("ttyUSB9", ["--port", str(tmp_path / "ttyUSB9")]),
                       ("ttyACM9", ["--can-channel", f"{tmp_path / 'ttyACM9'}@1000000"])):
        rc, _, err = run(capsys, "ping", *args)
        assert rc == 1 and err.count("\n") == 1 and err.startswith("error: ") and name in err


def _canvas(url: str):
    """The camera's view of the writing box as the runtime sees it: 28x28 ink coverage (runtime/vision.py)."""
    import urllib.request

    import cv2
    import numpy as np

    from firmware_proto.profile import load_profile
    from runtime.vision import BoardVision

    with urllib.request.urlopen(url, timeout=10) as r:
        frame = cv2.imdecode(np.frombuffer(r.read(), np.uint8), cv2.IMREAD_COLOR)
    return BoardVision(load_profile().box).process(frame).image


@pytest.mark.slow
def test_sniff_between_cal_runtime_and_cal_hil_then_replay_reproduces_the_drawing(hil_factory, tmp_path, capsys):
    import numpy as np

    first = hil_factory()
    log = tmp_path / "digit1.jsonl"
    sn = SniffProcess("--host-side", str(tmp_path / "arm"), "--device", first.serial, "--log", str(log), "--quiet")
    try:
        # a roomier reply timeout than the default: the machine is shared, and the test is about the sniffer
        rt = subprocess.run([sys.executable, "-m", "runtime.cli", "--port", str(tmp_path / "arm"), "--digit", "1",
                             "--timeout", "0.3"], capture_output=True, text=True, timeout=120)
    finally:
        rc, out, err = sn.stop()
    assert rt.returncode == 0, rt.stderr  # the digit completes through the sniffer
    assert "sample 0" in rt.stdout
    assert rc == 0, err
    summary = json.loads(log.read_text().splitlines()[-1])
    assert summary["type"] == "summary" and summary["unanswered"] == 0 and summary["crc_errors"] == 0
    assert summary["replies_paired"] > 10 and summary["frames_host_to_device"] > summary["replies_paired"]
    frames = [json.loads(ln) for ln in log.read_text().splitlines() if '"type":"frame"' in ln]
    assert any(f["text"].startswith("SYNC_WRITE ids [1, 2, 3]: 4 B at 116") for f in frames)  # the setpoints
    drawn = _canvas(first.camera)

    second = hil_factory()  # a fresh arm in the same start state: the recorded host side alone redraws the digit
    rc, out, _ = run(capsys, "replay", str(log), "--port", second.serial, "--quiet")
    assert rc == 0 and "match the recording" in out
    m = re.search(r"the device sent (\d+) replies \(recorded: (\d+)\)", out)
    assert m and m.group(1) == m.group(2)
    redrawn = _canvas(second.camera)
    assert drawn.sum() > 5  # the first run left a digit's worth of ink (in 28x28 pixels)
    cos = float((drawn * redrawn).sum() / np.sqrt((drawn**2).sum() * (redrawn**2).sum()))
    print(f"ink {drawn.sum():.1f} px, replay cosine {cos:.3f}")
    assert cos > 0.8, f"replay drew something else: cosine {cos:.3f}"  # the recorded host side redraws the digit


def test_torque_and_check(link_args, capsys):
    assert run(capsys, "reboot", *link_args)[0] == 0  # zero the bridge's counters and latched bits
    rc, out, _ = run(capsys, "check", *link_args)
    assert rc == 0 and "-- 0 problem(s)" in out and out.count("servo limits cover the bridge's") == 3
    # the bridge watchdog would drop torque between two commands on a slow machine: off while probing
    assert run(capsys, "write", "200", "watchdog_timeout", "0", *link_args)[0] == 0
    try:
        rc, out, _ = run(capsys, "torque", "on", *link_args)
        assert rc == 0 and out.count("torque on") == 3
        rc, out, _ = run(capsys, "monitor", "--once", *link_args)
        assert [r.split()[2] for r in out.splitlines()[2:5]] == ["on", "on", "on"]
        rc, out, _ = run(capsys, "torque", "off", *link_args)
        assert rc == 0 and out.count("torque off") == 3
    finally:
        run(capsys, "write", "200", "watchdog_timeout", "500", *link_args)


def test_scan_asks_again_for_ids_the_fast_pass_missed(capsys, hil_firmware: str):
    """Replies 30 ms late miss the scan's 20 ms fast pass every time; the confirmation pass at the link's own
    timeout must still find every id (a busy device used to lose ids from the scan now and then)."""
    with HilProcess.start("--no-camera", "--faults", "latency=30ms", "--firmware", hil_firmware) as h:
        rc, out, _ = run(capsys, "scan", "--json", "--ids", "1-5,200", "--port", h.serial)
    doc = json.loads(out)
    assert rc == 0 and doc["found"] == 4 and sorted(r["id"] for r in doc["scan"]) == [1, 2, 3, 200]
