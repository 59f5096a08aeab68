"""A CAN session recorded as a candump log (python-can's .log writer) decodes against our DBC with cantools,
in-process and with `python -m cantools decode`; plus the slcan adapter as a subprocess of its own."""

from __future__ import annotations

import os
import re
import select
import subprocess
import sys
from collections import Counter
from pathlib import Path

import can
import pytest

from firmware_proto import can_codec as cc
from firmware_proto.can_device import CanDeviceAdapter
from firmware_proto.device import ControlTableDevice
from firmware_proto.link import DeviceStatusError, open_link
from firmware_proto.profile import load_profile
from hil_sim.slcan_adapter import SlcanPtyServer

REPO = Path(__file__).resolve().parents[1]
DBC = REPO / "firmware_proto" / "cal_robot.dbc"


def _record_session(log: Path) -> Counter:
    """A short real session over slcan on a pty, logged by the host's CanLink; returns frames sent by name."""
    device = ControlTableDevice(load_profile())
    adapter = CanDeviceAdapter(device)
    with SlcanPtyServer(adapter.handle, adapter.poll) as srv, \
            open_link("can", f"slcan:{srv.channel}", timeout_s=0.5, log_path=log) as link:
        link.ping(1)
        link.check_version()
        link.read_field(200, "profile_name")
        for i in (1, 2, 3):
            link.write_field(i, "torque_enable", 1)
        link.stream_setpoints([(2400 + i, 2048, 2600) for i in range(10)], period_s=0.0)
        with pytest.raises(DeviceStatusError):
            link.send_setpoint(0, 2048, 2600, confirm=True)
        link.send_pen(2900, confirm=True)
        link.estop()
        link.wait_heartbeat()
        link.release_estop()
        sent = link.frames_sent
    return Counter({"sent": sent})


@pytest.mark.hil
def test_candump_log_of_a_session_decodes_with_cantools(tmp_path: Path):
    log = tmp_path / "session.log"
    counts = _record_session(log)
    lines = [ln for ln in log.read_text().splitlines() if ln.strip()]
    assert re.fullmatch(r"\(\d+\.\d+\) \S+ [0-9A-F]{3}#[0-9A-F]* [TR]", lines[0]), lines[0]

    # 1) python-can reads the log back; cantools decodes every frame against the shipped DBC.
    db = cc.database()
    names: Counter = Counter()
    frames = list(can.LogReader(log))
    assert len(frames) == len(lines)
    for msg in frames:
        names[db.get_message_by_frame_id(msg.arbitration_id).name] += 1
        db.decode_message(msg.arbitration_id, msg.data)  # raises on a wrong length or unknown id
    assert sum(1 for m in frames if not m.is_rx) == counts["sent"]
    for expected in ("REG_READ_REQ", "REG_READ_RESP", "REG_WRITE_REQ", "REG_WRITE_RESP", "SETPOINT", "STATUS",
                     "ERROR", "PEN", "ESTOP", "DEVICE_HEARTBEAT"):
        assert names[expected] > 0, f"no {expected} in the log"

    # 2) the cantools command line, as a person would run it.
    out = subprocess.run([sys.executable, "-m", "cantools", "decode", "--single-line", str(DBC)],
                         input=log.read_text(), capture_output=True, text=True, timeout=60, check=True).stdout
    decoded = [ln for ln in out.splitlines() if " :: " in ln]
    assert len(decoded) == len(lines)
    bad = [ln for ln in decoded if "Unknown frame" in ln or "Wrong data size" in ln]
    assert not bad, bad[:3]
    assert any("SETPOINT(ShoulderGoal: 2400 tick" in ln for ln in decoded)
    assert any("ERROR(Kind: SETPOINT_REFUSED" in ln for ln in decoded)


@pytest.mark.hil
def test_slcan_adapter_subprocess_serves_the_profile(tmp_path: Path):
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "hil_sim.slcan_adapter"], cwd=REPO, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        ready, _, _ = select.select([proc.stdout], [], [], 30)
        assert ready, "the slcan adapter printed no channel within 30 s"
        line = proc.stdout.readline().strip()
        assert line.startswith("slcan channel: /dev/pts/"), line
        channel = line.split(": ", 1)[1]
        with open_link("can", f"slcan:{channel}", timeout_s=0.5) as link:
            assert link.ping(200) == load_profile().model_number
            assert link.check_version() == (2, 3)
            assert link.read_field(200, "watchdog_timeout") == 500
            assert link.wait_heartbeat().state is cc.ArmState.IDLE
    finally:
        proc.terminate()
        proc.wait(timeout=10)
    assert proc.returncode == 0, proc.stderr.read()


@pytest.mark.hil
def test_slcan_adapter_cli_bad_profile_is_a_one_line_error(tmp_path: Path):
    r = subprocess.run([sys.executable, "-m", "hil_sim.slcan_adapter", "--profile", str(tmp_path / "nope.toml")],
                       cwd=REPO, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert r.stderr.startswith("error: device profile not found") and r.stderr.count("\n") == 1
