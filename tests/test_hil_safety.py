"""Safety behaviour the host relies on: e-stop drops torque within one control tick; the watchdog
(host silent for the profile's timeout) lifts the pen and holds the arm."""

from __future__ import annotations

import time

import pytest

from firmware_proto.control_table import deg_to_ticks, ticks_to_deg
from firmware_proto.link import open_link
from firmware_proto.profile import load_profile
from hil_sim.arm import DT
from hil_sim.emulator import Emulator
from hil_sim.host import PacketHost

PROFILE = load_profile()
PEN_DOWN = deg_to_ticks(PROFILE.pen_z_to_deg(2.0))


def test_estop_drops_torque_within_one_tick_and_the_pen_springs_up() -> None:
    emu = Emulator()
    host = PacketHost(emu)
    host.torque(True)
    for _ in range(40):
        host.setpoint((deg_to_ticks(60.0), deg_to_ticks(100.0), PEN_DOWN))
    assert host.wait_idle() and emu.z() < PROFILE.pen.contact_z
    # a fast move is under way when the e-stop lands
    host.setpoint((deg_to_ticks(90.0), deg_to_ticks(70.0), PEN_DOWN))
    t_cmd = emu.time_s + DT  # the e-stop request's own 1 ms tick
    assert host.write_field(PROFILE.bridge_id, "estop", 1) is not None
    assert emu.arm.torque_on == [False, False, False]  # already off when the reply left
    assert all(t <= t_cmd + 1e-9 for t in emu.events.torque_off_at)
    assert all(host.read_field(s, "torque_enable") == 0 for s in (1, 2, 3))
    assert host.read_field(PROFILE.bridge_id, "status_word") & 0x0008  # ESTOP
    emu.advance(1.0)
    assert emu.z() >= PROFILE.pen.contact_z  # the return spring lifted the brush: a limp arm never draws
    still = emu.joint_deg()
    for _ in range(20):
        host.setpoint((deg_to_ticks(120.0), deg_to_ticks(40.0), PEN_DOWN))  # ignored: torque is off
    emu.advance(0.5)
    assert all(abs(a - b) < 0.1 for a, b in zip(still[:2], emu.joint_deg()[:2], strict=True))
    assert host.write_field(1, "torque_enable", 1) != 0  # refused while latched


@pytest.mark.hil
@pytest.mark.slow
def test_watchdog_host_silence_lifts_the_pen_and_holds(hil) -> None:
    with open_link("serial", hil.serial, timeout_s=0.5) as link:
        for s in (1, 2, 3):
            link.write_field(s, "torque_enable", 1)
        goal = (deg_to_ticks(70.0), deg_to_ticks(95.0), PEN_DOWN)
        link.stream_setpoints([goal] * 40, 0.0)
        for _ in range(100):
            if not any(int(link.read_field(s, "moving")) for s in (1, 2, 3)):
                break
        arm_before = [ticks_to_deg(int(link.read_field(s, "present_position"))) for s in (1, 2)]
        timeout_ms = int(link.read_field(PROFILE.bridge_id, "watchdog_timeout"))
        assert timeout_ms == PROFILE.watchdog_timeout_ms
        time.sleep(3 * timeout_ms / 1000)  # the host goes quiet; fast mode's clock runs at wall speed
        word = int(link.read_field(PROFILE.bridge_id, "status_word"))
        assert word & 0x0010  # WATCHDOG
        assert [link.read_field(s, "torque_enable") for s in (1, 2, 3)] == [0, 0, 0]
        pen_z = PROFILE.pen_deg_to_z(ticks_to_deg(int(link.read_field(3, "present_position"))))
        assert pen_z >= PROFILE.pen.contact_z  # pen up
        arm_after = [ticks_to_deg(int(link.read_field(s, "present_position"))) for s in (1, 2)]
        assert all(abs(a - b) < 0.5 for a, b in zip(arm_before, arm_after, strict=True))  # and hold
