"""The official dynamixel-sdk drives `cal-hil` over its pty, like a real U2D2 + servos.

Step response (measured through dynamixel-sdk reads, simulated time from the servo's realtime
tick): 10-90 % rise time within 15 % and overshoot within 4 percentage points of the independent
servo model in test_hil_physics (same tolerances).
"""

from __future__ import annotations

import numpy as np
import pytest
from dynamixel_sdk import COMM_SUCCESS, GroupSyncRead, GroupSyncWrite, PacketHandler, PortHandler
from dynamixel_sdk import port_handler as sdk_port_handler

from firmware_proto.control_table import SERVO_TABLE, XL430_MODEL_NUMBER, deg_to_ticks, ticks_to_deg
from firmware_proto.profile import load_profile
from hil_sim.arm import ArmPhysics, MechParams
from hil_sim.servo_model import rise_and_overshoot, step_response

pytestmark = pytest.mark.hil
PROFILE = load_profile()
ADDR_TORQUE, ADDR_GOAL, ADDR_TICK, ADDR_MOVING, ADDR_PRESENT = (
    SERVO_TABLE[n].address for n in ("torque_enable", "goal_position", "realtime_tick", "moving", "present_position"))


@pytest.fixture(autouse=True)
def _patient_sdk(monkeypatch):
    # The SDK waits 2 x its USB latency timer (16 ms) + 2 ms for a reply; on a CI machine shared with
    # other jobs the emulator process may not be scheduled that soon. 100 ms is a slow adapter, not a bug.
    monkeypatch.setattr(sdk_port_handler, "LATENCY_TIMER", 100)


@pytest.fixture
def sdk(hil_module):
    port = PortHandler(hil_module.serial)
    assert port.openPort() and port.setBaudRate(1_000_000)
    yield port, PacketHandler(2.0)
    port.closePort()


def _ok(result: int, error: int) -> None:
    assert result == COMM_SUCCESS and error == 0, (result, error)


def test_sdk_pings_every_id_and_moves_a_servo(sdk, hil_module) -> None:
    port, ph = sdk
    for sid in (1, 2, 3):
        model, r, e = ph.ping(port, sid)
        _ok(r, e)
        assert model == XL430_MODEL_NUMBER
    model, r, e = ph.ping(port, PROFILE.bridge_id)
    _ok(r, e)
    assert model == PROFILE.model_number
    for sid in (1, 2, 3):
        _ok(*ph.write1ByteTxRx(port, sid, ADDR_TORQUE, 1))
    # a sync write of three goals, then wait on `moving` like any DYNAMIXEL program
    goals = {1: deg_to_ticks(70.0), 2: deg_to_ticks(100.0), 3: deg_to_ticks(80.0)}
    gsw = GroupSyncWrite(port, ph, ADDR_GOAL, 4)
    for sid, t in goals.items():
        assert gsw.addParam(sid, list(int(t).to_bytes(4, "little")))
    assert gsw.txPacket() == COMM_SUCCESS
    for _ in range(50):
        moving = [ph.read1ByteTxRx(port, sid, ADDR_MOVING)[0] for sid in (1, 2, 3)]
        if not any(moving):
            break
    assert not any(moving)
    gsr = GroupSyncRead(port, ph, ADDR_PRESENT, 4)
    for sid in (1, 2, 3):
        assert gsr.addParam(sid)
    assert gsr.txRxPacket() == COMM_SUCCESS
    for sid, t in goals.items():
        present = gsr.getData(sid, ADDR_PRESENT, 4)
        tol = PROFILE.joints[sid - 1].servo.deadband_deg + PROFILE.joints[sid - 1].servo.backlash_deg + 0.3
        assert abs(ticks_to_deg(present) - ticks_to_deg(t)) <= tol, (sid, present, t)
    # the bridge table names the camera endpoint
    raw, r, e = ph.readTxRx(port, PROFILE.bridge_id, 64, 64)
    _ok(r, e)
    assert bytes(raw).split(b"\0")[0].decode() == hil_module.camera


def test_sdk_step_response_matches_the_servo_model(hil) -> None:
    port, ph = PortHandler(hil.serial), PacketHandler(2.0)
    assert port.openPort() and port.setBaudRate(1_000_000)
    sid, step = 1, 30.0
    _ok(*ph.write1ByteTxRx(port, sid, ADDR_TORQUE, 1))
    for _ in range(50):  # settle first
        if not ph.read1ByteTxRx(port, sid, ADDR_MOVING)[0]:
            break
    start_ticks, r, e = ph.read4ByteTxRx(port, sid, ADDR_PRESENT)
    _ok(r, e)
    start = ticks_to_deg(start_ticks)
    t0, r, e = ph.read2ByteTxRx(port, sid, ADDR_TICK)
    _ok(*ph.write4ByteTxRx(port, sid, ADDR_GOAL, deg_to_ticks(start + step)))
    trace = []
    for _ in range(300):
        pos, r, e = ph.read4ByteTxRx(port, sid, ADDR_PRESENT)
        _ok(r, e)
        trace.append(ticks_to_deg(pos) - start)
    t1, r, e = ph.read2ByteTxRx(port, sid, ADDR_TICK)
    assert (t1 - t0) % 32768 == 10 + 300 + 1  # the fast-mode clock of docs/hil.md
    port.closePort()
    arm = ArmPhysics(PROFILE)  # a fresh emulator starts at home: the inertia the shoulder drives there
    ref = step_response(PROFILE.shoulder, arm.joint_inertia(0), MechParams().gear_friction_nm[0], step)
    rise, over = rise_and_overshoot(np.array(trace), step)
    rise_ref, over_ref = rise_and_overshoot(ref[10:], step)
    assert trace[0] < 0.1 * step
    assert abs(rise - rise_ref) <= 0.15 * rise_ref, (rise, rise_ref)
    assert abs(over - over_ref) <= 4.0, (over, over_ref)
