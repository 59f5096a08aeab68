"""CAN to the emulator: python-can's slcan backend on cal-hil's emulated USB-CAN pty, and the in-process
python-can `virtual` bus, both through the project's CanLink (cal_robot.dbc frames)."""

from __future__ import annotations

import time

import can
import pytest

from firmware_proto import can_codec as cc
from firmware_proto.control_table import deg_to_ticks, ticks_to_deg
from firmware_proto.link import open_link
from firmware_proto.profile import load_profile
from hil_sim.emulator import Emulator

PROFILE = load_profile()


def _session(link) -> None:
    """What a host does: identify, arm, move, confirm the move from the device's own report."""
    assert link.ping(1) == 1060
    assert link.read_field(PROFILE.bridge_id, "model_number") == PROFILE.model_number
    for sid in (1, 2, 3):
        link.write_field(sid, "torque_enable", 1)
    goal = (deg_to_ticks(75.0), deg_to_ticks(95.0), deg_to_ticks(85.0))
    for _ in range(30):
        link.send_setpoint(*goal)
    for _ in range(100):
        if not any(int(link.read_field(s, "moving")) for s in (1, 2, 3)):
            break
    for sid, g in zip((1, 2, 3), goal, strict=True):
        present = ticks_to_deg(int(link.read_field(sid, "present_position")))
        assert abs(present - ticks_to_deg(g)) < 1.5, (sid, present)


@pytest.mark.hil
def test_python_can_slcan_drives_cal_hil(hil_factory) -> None:
    h = hil_factory("--can", "slcan", "--serial", "none", "--no-camera")
    assert h.serial is None and h.can_slcan.startswith("/dev/pts/")
    with open_link("can", f"slcan:{h.can_slcan}", timeout_s=0.5) as link:
        _session(link)


def test_virtual_bus_in_process_with_heartbeats() -> None:
    channel = f"hil-test-{time.monotonic_ns()}"
    with Emulator() as emu:
        emu.start()  # fast mode's idle clock: heartbeats keep coming while the host is quiet
        emu.attach_virtual_bus(channel)
        with open_link("can", f"virtual:{channel}", timeout_s=0.5) as link:
            _session(link)
        # the arm's own heartbeat is on the bus too
        bus = can.Bus(interface="virtual", channel=channel)
        try:
            seen = set()
            deadline = time.monotonic() + 3.0
            while time.monotonic() < deadline and "DEVICE_HEARTBEAT" not in seen:
                msg = bus.recv(timeout=0.2)
                if msg is not None:
                    seen.add(cc.decode(msg).name)
            assert "DEVICE_HEARTBEAT" in seen
        finally:
            bus.shutdown()


@pytest.mark.hil
def test_lost_can_frames_host_sees_timeouts(hil_factory) -> None:
    """On CAN a corrupted frame never arrives (the bus CRC drops it): the host sees silence."""
    from firmware_proto.link import LinkError

    h = hil_factory("--can", "slcan", "--serial", "none", "--no-camera", "--faults", "corrupt=0.05", "--seed", "1")
    ok = failed = 0
    with open_link("can", f"slcan:{h.can_slcan}", timeout_s=0.05, retries=0, heartbeat_s=0) as link:
        for _ in range(40):
            try:
                assert link.read_field(1, "model_number") == 1060
                ok += 1
            except LinkError:
                failed += 1
    assert ok and failed  # (1 - 0.05)^8 per frame, request and reply: ~44 % of exchanges lose one
