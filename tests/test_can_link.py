"""CanLink <-> CanDeviceAdapter <-> ControlTableDevice over python-can virtual, a real slcan pty and socket://."""

from __future__ import annotations

import time
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import can
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from firmware_proto import can_codec as cc
from firmware_proto.can_device import CanDeviceAdapter
from firmware_proto.control_table import BRIDGE_TABLE, SERVO_TABLE
from firmware_proto.device import ControlTableDevice
from firmware_proto.link import DeviceStatusError, LinkTimeout, PortError, open_link
from firmware_proto.link_can import CanLink, _field_chunks, split_channel
from firmware_proto.packet import StatusError
from firmware_proto.profile import load_profile
from hil_sim.slcan_adapter import BusServer, SlcanPtyServer, SlcanTcpServer

SERVOS = (1, 2, 3)


@dataclass
class Arm:
    device: ControlTableDevice
    adapter: CanDeviceAdapter
    channel: str  # CanLink channel string


@contextmanager
def serve_arm(kind: str, node: int = 1) -> Iterator[Arm]:
    device = ControlTableDevice(load_profile())
    adapter = CanDeviceAdapter(device, node=node)
    if kind == "virtual":
        name = f"cal-{uuid.uuid4().hex[:8]}"
        bus = can.Bus(interface="virtual", channel=name)
        try:
            with BusServer(bus, adapter.handle, adapter.poll):
                yield Arm(device, adapter, f"virtual:{name}")
        finally:
            bus.shutdown()
        return
    server = SlcanPtyServer(adapter.handle, adapter.poll) if kind == "pty" else SlcanTcpServer(adapter.handle,
                                                                                               adapter.poll)
    with server:
        yield Arm(device, adapter, f"slcan:{server.channel}")


@pytest.fixture
def arm() -> Iterator[Arm]:
    with serve_arm("virtual") as a:
        yield a


@pytest.fixture
def link(arm: Arm) -> Iterator[CanLink]:
    with open_link("can", arm.channel, timeout_s=0.5) as lk:
        assert isinstance(lk, CanLink)
        yield lk


def _torque_on(link: CanLink) -> None:
    for i in SERVOS:
        link.write_field(i, "torque_enable", 1)


def _goals(device: ControlTableDevice) -> tuple[int, ...]:
    return tuple(int(device.get(i, "goal_position")) for i in SERVOS)


# ---- the whole control table, both ways --------------------------------------------------------------------

def test_read_every_field_of_every_id_matches_the_device(arm: Arm, link: CanLink):
    assert link.ping(1) == 1060 and link.ping(200) == 0x0CA1
    assert link.check_version() == (2, 3)
    n = 0
    for dev_id, table in ((1, SERVO_TABLE), (2, SERVO_TABLE), (3, SERVO_TABLE), (200, BRIDGE_TABLE)):
        for f in table.fields:
            if f.name == "realtime_tick":  # the device stamps it on every request
                continue
            assert link.read_field(dev_id, f.name) == arm.device.get(dev_id, f.name), (dev_id, f.name)
            n += 1
    assert n > 150
    assert link.read_field(200, "profile_name") == "scara-hobby-v1"  # 32-byte ASCII, read 4 bytes at a time


def test_write_errors_are_typed_with_the_status_byte(link: CanLink):
    with pytest.raises(DeviceStatusError) as e:
        link.write_field(200, "model_number", 1)
    assert (e.value.id, e.value.code) == (200, StatusError.ACCESS)
    with pytest.raises(DeviceStatusError) as e:
        link.write_field(1, "led", 2)
    assert e.value.code == StatusError.DATA_RANGE
    link.write_field(1, "torque_enable", 1)
    with pytest.raises(DeviceStatusError) as e:
        link.write_field(1, "max_position_limit", 3000)  # EEPROM while torque is on
    assert e.value.code == StatusError.ACCESS


def test_multi_field_write_is_split_on_field_boundaries(arm: Arm, link: CanLink):
    lo, hi = int(arm.device.get(1, "min_position_limit")), int(arm.device.get(1, "max_position_limit"))
    # max_position_limit (48, 4 bytes) + min_position_limit (52, 4 bytes): two frames, no field cut.
    link.write(1, 48, (hi - 10).to_bytes(4, "little") + (lo + 10).to_bytes(4, "little"))
    assert (arm.device.get(1, "max_position_limit"), arm.device.get(1, "min_position_limit")) == (hi - 10, lo + 10)
    link.write(1, 64, b"\x00\x01")  # torque_enable + led in one frame
    assert arm.device.get(1, "led") == 1


def test_field_chunks_never_cut_a_field():
    # goal_pwm (100, 2) + gap 102..103 + goal_velocity (104, 4) + profile_acceleration (108, 4)
    chunks = _field_chunks(SERVO_TABLE, 100, bytes(range(12)))
    assert [(a, len(d)) for a, d in chunks] == [(100, 4), (104, 4), (108, 4)]
    chunks = _field_chunks(SERVO_TABLE, 122, bytes(6))  # moving 1, moving_status 1, present_pwm 2, present_load 2
    assert [(a, len(d)) for a, d in chunks] == [(122, 4), (126, 2)]
    chunks = _field_chunks(BRIDGE_TABLE, 144, bytes(32))  # one 32-byte ASCII field
    assert [len(d) for _, d in chunks] == [4] * 8 and b"".join(d for _, d in chunks) == bytes(32)


# ---- setpoints -----------------------------------------------------------------------------------------------

def test_setpoint_sets_three_goals_and_status_echoes_seq(arm: Arm, link: CanLink):
    _torque_on(link)
    seq = link.send_setpoint(2500, 2100, 2600, confirm=True)
    assert _goals(arm.device) == (2500, 2100, 2600)
    st = link.status
    assert st is not None and st.seq == seq and st.torque_on and not st.estop
    assert st.positions == tuple(int(arm.device.get(i, "present_position")) for i in SERVOS)


def test_out_of_limit_setpoint_is_refused_and_nothing_moves(arm: Arm, link: CanLink):
    _torque_on(link)
    link.send_setpoint(2500, 2100, 2600, confirm=True)
    rejected = int(arm.device.get(200, "setpoints_rejected"))
    elbow_hi = int(arm.device.get(2, "max_position_limit"))
    with pytest.raises(DeviceStatusError) as e:
        link.send_setpoint(2400, elbow_hi + 1, 2700, confirm=True)
    assert (e.value.id, e.value.code) == (2, StatusError.DATA_LIMIT)
    assert "SETPOINT_REFUSED" in str(e.value)
    assert _goals(arm.device) == (2500, 2100, 2600)  # all-or-nothing: shoulder and pen unchanged too
    assert int(arm.device.get(200, "setpoints_rejected")) == rejected + 1  # the device's own bookkeeping
    assert [f.signals["Kind"] for f in link.errors()] == [cc.ErrorKind.SETPOINT_REFUSED]


def test_refusal_raised_by_the_next_setpoint_when_not_confirmed(arm: Arm, link: CanLink):
    bad = link.send_setpoint(0, 2048, 2048)  # tick 0 is outside the shoulder's limits
    deadline = time.monotonic() + 2.0
    while not link.errors() and time.monotonic() < deadline:
        time.sleep(0.005)
    with pytest.raises(DeviceStatusError, match=f"seq {bad} "):
        link.send_setpoint(2500, 2048, 2600)
    link.send_setpoint(2500, 2048, 2600, confirm=True)  # reported once, then the link is clean


def test_setpoint_beyond_the_dbc_range_is_refused_on_both_ends(arm: Arm, link: CanLink):
    with pytest.raises(ValueError, match="ElbowGoal"):
        link.send_setpoint(2048, 70000, 2048)
    # A frame that bypassed the host's codec (raw 0xFFFF) is refused by the device as well.
    raw = cc.database().get_message_by_name("SETPOINT").encode(
        {"ShoulderGoal": 2048, "ElbowGoal": 0xFFFF, "PenGoal": 2048, "Seq": 9}, strict=False)
    replies = [cc.decode(m) for m in arm.adapter.handle(can.Message(arbitration_id=0x101, data=raw,
                                                                    is_extended_id=False))]
    assert [(r.name, r.signals["Kind"], r.signals["ServoId"]) for r in replies] == [
        ("ERROR", cc.ErrorKind.SETPOINT_REFUSED, 2)]


def test_stream_setpoints_with_seq_wrap(arm: Arm, link: CanLink):
    _torque_on(link)
    path = [(2048 + i, 2048, 2600) for i in range(300)]
    assert link.stream_setpoints(path, period_s=0.0) == 300
    assert _goals(arm.device) == path[-1]
    assert arm.adapter.seq_gaps == 0  # 255 -> 0 is not a gap
    assert link.status is not None and link.status.seq == 299 % 256


def test_pen_frame_moves_only_the_pen(arm: Arm, link: CanLink):
    before = _goals(arm.device)
    link.send_pen(2900, confirm=True)
    assert _goals(arm.device) == (*before[:2], 2900)


# ---- e-stop, heartbeat, watchdog, reboot ---------------------------------------------------------------------

def test_estop_latches_drops_torque_and_refuses_setpoints(arm: Arm, link: CanLink):
    _torque_on(link)
    link.estop()
    assert arm.device.estop_latched
    assert [arm.device.get(i, "torque_enable") for i in SERVOS] == [0, 0, 0]
    assert link.status is not None and link.status.estop and not link.status.torque_on
    with pytest.raises(DeviceStatusError, match="ESTOP_ACTIVE"):
        link.send_setpoint(2500, 2048, 2600, confirm=True)
    with pytest.raises(DeviceStatusError) as e:
        link.write_field(1, "torque_enable", 1)
    assert e.value.code == StatusError.RESULT_FAIL
    assert link.wait_heartbeat().state is cc.ArmState.ESTOP
    link.release_estop()
    assert not arm.device.estop_latched
    _torque_on(link)
    link.send_setpoint(2500, 2048, 2600, confirm=True)


def test_broadcast_estop_reaches_every_node_and_nodes_ignore_each_other():
    arms = [CanDeviceAdapter(ControlTableDevice(load_profile()), node=n) for n in (1, 2)]
    to_node2 = cc.encode("REG_READ_REQ", {"ServoId": 1, "Address": 0, "Size": 2}, node=2)
    assert arms[0].handle(to_node2) == [] and len(arms[1].handle(to_node2)) == 1
    stop_all = cc.encode("ESTOP", {"Engage": 1}, node=cc.BROADCAST_NODE)
    for a in arms:
        (reply,) = a.handle(stop_all)
        assert cc.decode(reply).node == a.node and cc.decode(reply).signals["EstopActive"] == 1
        assert a.device.estop_latched


def test_heartbeat_reports_state_and_watchdog(arm: Arm, link: CanLink):
    hb = link.wait_heartbeat()
    assert hb.state is cc.ArmState.IDLE and hb.watchdog_timeout_ms == 500
    _torque_on(link)
    assert link.wait_heartbeat().state is cc.ArmState.ARMED


def test_host_heartbeat_thread_feeds_the_device(arm: Arm):
    with open_link("can", arm.channel, heartbeat_s=0.01):
        deadline = time.monotonic() + 3.0
        while arm.device.packets_handled < 5 and time.monotonic() < deadline:
            time.sleep(0.01)
    assert arm.device.packets_handled >= 5  # only heartbeats were sent: each is a ping to the bridge


@pytest.mark.parametrize("clock_owner", ["device", "adapter"])
def test_watchdog_trips_when_host_heartbeats_stop(clock_owner: str):
    now = [100.0]
    if clock_owner == "device":  # the device's own clock
        device = ControlTableDevice(load_profile(), clock=lambda: now[0])
        adapter = CanDeviceAdapter(device)
    else:  # the emulator's simulated time, handed to the adapter and to tick()
        device = ControlTableDevice(load_profile())
        adapter = CanDeviceAdapter(device, clock=lambda: now[0])
    for i in SERVOS:
        adapter.handle(cc.encode("REG_WRITE_REQ", {"ServoId": i, "Address": 64, "Size": 1, "Value": 1}))
    for _ in range(10):  # 1 s of heartbeats every 100 ms: the 500 ms watchdog never trips
        now[0] += cc.HOST_HEARTBEAT_PERIOD_S
        adapter.handle(cc.encode("HOST_HEARTBEAT", {"Counter": 0}))
        device.tick(now[0])
    assert all(device.get(i, "torque_enable") for i in SERVOS)
    assert [f.name for f in map(cc.decode, adapter.poll(now[0]))] == ["DEVICE_HEARTBEAT"]
    now[0] += 0.6  # host silent longer than watchdog_timeout
    device.tick(now[0])
    frames = [cc.decode(m) for m in adapter.poll(now[0])]
    assert [f.name for f in frames] == ["ERROR", "DEVICE_HEARTBEAT"]
    assert frames[0].signals["Kind"] == cc.ErrorKind.WATCHDOG
    assert frames[1].signals["State"] == cc.ArmState.WATCHDOG
    assert not any(device.get(i, "torque_enable") for i in SERVOS)
    assert [f.name for f in map(cc.decode, adapter.poll(now[0] + 0.1))] == ["DEVICE_HEARTBEAT"]  # onset only


def test_reboot_restores_ram_defaults(arm: Arm, link: CanLink):
    link.write_field(1, "led", 1)
    link.reboot(1)
    assert arm.device.get(1, "led") == 0


def test_request_frames_with_bad_size_or_length_get_typed_answers(arm: Arm):
    raw = cc.database().get_message_by_name("REG_READ_REQ").encode({"ServoId": 1, "Address": 0, "Size": 5},
                                                                   strict=False)
    (resp,) = arm.adapter.handle(can.Message(arbitration_id=0x601, data=raw, is_extended_id=False))
    assert cc.decode(resp).signals["Error"] == StatusError.DATA_LENGTH
    (err,) = arm.adapter.handle(can.Message(arbitration_id=0x601, data=b"\x01\x00", is_extended_id=False))
    assert cc.decode(err).signals["Kind"] == cc.ErrorKind.BAD_FRAME


# ---- failures of the wire ------------------------------------------------------------------------------------

def test_absent_id_and_wrong_node_time_out_after_retries(arm: Arm):
    with open_link("can", arm.channel, timeout_s=0.02, retries=2) as lk:
        with pytest.raises(LinkTimeout, match="after 3 attempts"):
            lk.ping(7)
        assert lk.retries_used == 2
    with open_link("can", arm.channel, timeout_s=0.02, retries=1, node=5) as lk, pytest.raises(LinkTimeout):
        lk.ping(1)


def test_missing_slcan_port_is_a_port_error():
    with pytest.raises(PortError, match="/dev/does-not-exist"):
        open_link("can", "slcan:/dev/does-not-exist")


def test_closed_link_refuses_requests(arm: Arm):
    lk = CanLink(arm.channel)
    with pytest.raises(PortError, match="not open"):
        lk.ping(1)


@pytest.mark.parametrize("channel, interface, want", [
    ("virtual:cal0", None, ("virtual", "cal0")),
    ("slcan:/dev/pts/3@1000000", None, ("slcan", "/dev/pts/3@1000000")),
    ("slcan:socket://127.0.0.1:5000", None, ("slcan", "socket://127.0.0.1:5000")),
    ("/dev/ttyACM0", None, ("slcan", "/dev/ttyACM0")),
    ("cal0", None, ("virtual", "cal0")),
    ("/dev/ttyACM0", "slcan", ("slcan", "/dev/ttyACM0")),
])
def test_split_channel(channel, interface, want):
    assert split_channel(channel, interface) == want


def test_split_channel_refuses_conflicts_and_unknown_interfaces():
    with pytest.raises(ValueError, match="says virtual"):
        split_channel("virtual:x", "slcan")
    with pytest.raises(ValueError, match="not supported"):
        split_channel("can0", "socketcan")


# ---- the same session over a real slcan pty and socket:// ----------------------------------------------------

@pytest.mark.parametrize("kind", ["pty", "tcp"])
def test_session_over_real_slcan(kind: str):
    with serve_arm(kind) as arm, open_link("can", arm.channel, timeout_s=0.5) as link:
        assert link.ping(1) == 1060
        assert link.check_version() == (2, 3)
        assert link.read_field(200, "marker_dict") == "DICT_4X4_50"
        _torque_on(link)
        link.stream_setpoints([(2400 + 10 * i, 2048, 2600) for i in range(20)], period_s=0.0)
        assert _goals(arm.device) == (2590, 2048, 2600)
        hi = int(arm.device.get(1, "max_position_limit"))
        with pytest.raises(DeviceStatusError):
            link.send_setpoint(hi + 1, 2048, 2600, confirm=True)
        link.estop()
        assert arm.device.estop_latched
        assert link.wait_heartbeat().state is cc.ArmState.ESTOP


# ---- fuzz: no frame can make the arm side raise -------------------------------------------------------------

_FUZZ_DEVICE = ControlTableDevice(load_profile())
_FUZZ_ADAPTER = CanDeviceAdapter(_FUZZ_DEVICE)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(code=st.sampled_from(sorted({cc.function_code(m.frame_id) for m in cc.database().messages}) + [0x7F]),
       node=st.integers(0, 15), data=st.binary(max_size=8), extended=st.booleans())
def test_any_frame_gets_well_formed_replies_or_none(code, node, data, extended):
    msg = can.Message(arbitration_id=code << 4 | node, data=data, is_extended_id=extended)
    for reply in _FUZZ_ADAPTER.handle(msg):
        f = cc.decode(reply)  # every reply is in the message set and for our node
        assert f.name in cc.ARM_MESSAGES and f.node == _FUZZ_ADAPTER.node
    for reply in _FUZZ_ADAPTER.poll(time.monotonic()):
        assert cc.decode(reply).name in cc.ARM_MESSAGES
