"""The device-backend seam (hil_sim/backend.py): every registered firmware backend keeps the contract.

Each test runs for every name in BACKENDS, so a new backend (e.g. the C firmware) is checked by
adding its row: serial requests move its servo commands, sensor feedback reads back on the wire,
a latched servo error keeps torque off until a reboot, the watchdog trips on simulated silence,
CAN frames reach the same tables, and an emulator runs on it end to end.
"""

from __future__ import annotations

import pytest

from firmware_proto import can_codec as cc
from firmware_proto.control_table import BRIDGE_TABLE, SERVO_TABLE, HardwareError, deg_to_ticks
from firmware_proto.packet import (
    BulkRead,
    Ping,
    Read,
    Reboot,
    Status,
    SyncRead,
    SyncWrite,
    Write,
    body_of,
    build_frame,
    encode,
)
from firmware_proto.profile import load_profile
from firmware_proto.stream import StreamDecoder
from hil_sim.backend import BACKENDS, BackendError, DeviceBackend, ServoFeedback, backend_class
from hil_sim.emulator import Emulator
from hil_sim.host import PacketHost

PROFILE = load_profile()
IDS = tuple(j.id for j in PROFILE.joints)


# in-process backends; one that serves the host itself (qemu: its own UART pty) has tests of its own
IN_PROCESS = sorted(n for n in BACKENDS if not backend_class(n).external_host)
# the bridge's own duties (its watchdog and e-stop registers, CAN) have no place on a bus without a
# bridge (dxl-direct: tests/test_direct_device.py checks its Bus Watchdog instead)
WITH_BRIDGE = [n for n in IN_PROCESS if backend_class(n)(PROFILE).bridge_id == PROFILE.bridge_id]


@pytest.fixture(params=IN_PROCESS)
def backend(request) -> DeviceBackend:
    return backend_class(request.param)(PROFILE)


@pytest.fixture(params=WITH_BRIDGE)
def bridge_backend(request) -> DeviceBackend:
    return backend_class(request.param)(PROFILE)


def test_every_backend_but_the_direct_bus_has_a_bridge() -> None:
    assert set(IN_PROCESS) - set(WITH_BRIDGE) == {"dxl-direct"}


def _status(backend: DeviceBackend, pkt, now_ms: int) -> Status | None:
    st = [p for p in StreamDecoder().feed(backend.feed(encode(pkt), now_ms)) if isinstance(p, Status)]
    return st[0] if st else None


def _write(backend: DeviceBackend, dev_id: int, name: str, value: int, now_ms: int, table=SERVO_TABLE) -> int:
    f = table[name]
    st = _status(backend, Write(dev_id, f.address, f.encode(value)), now_ms)
    assert st is not None, f"no status for a write of {name}"
    return st.error


def _read(backend: DeviceBackend, dev_id: int, name: str, now_ms: int, table=SERVO_TABLE) -> int:
    f = table[name]
    st = _status(backend, Read(dev_id, f.address, f.size), now_ms)
    assert st is not None and len(st.data) == f.size
    return int(f.decode(st.data))


def _feedback(position: int, hw_error: int = 0) -> ServoFeedback:
    return ServoFeedback(position, 0, 0, 0, 0, 1, 31, 60, hw_error)


def test_power_on_commands_are_at_home_with_torque_off(backend: DeviceBackend) -> None:
    cmds = backend.commands
    assert len(cmds) == 3
    for c, j in zip(cmds, PROFILE.joints, strict=True):
        assert c.goal_ticks == deg_to_ticks(j.home_deg) and not c.torque and c.reboots == 0
    assert (backend.counters.estops, backend.counters.watchdog_trips) == (0, 0)


def test_serial_writes_move_the_commands_and_feedback_reads_back(backend: DeviceBackend) -> None:
    assert _write(backend, 2, "torque_enable", 1, 1) == 0
    goal = deg_to_ticks(PROFILE.joints[1].home_deg) + 40
    assert _write(backend, 2, "goal_position", goal, 2) == 0
    assert backend.commands[1].torque and backend.commands[1].goal_ticks == goal
    before = backend.changes
    assert _write(backend, 1, "moving_threshold", 20, 3) == 0  # EEPROM: servo 1's torque is off
    assert backend.commands[0].moving_threshold == 20
    assert backend.changes != before  # the emulator re-reads all but the goals only when this moves
    backend.sense([_feedback(2000), _feedback(2100), _feedback(2200)], camera_ok=False)
    assert [_read(backend, i, "present_position", 4) for i in IDS] == [2000, 2100, 2200]
    assert _read(backend, 3, "present_temperature", 5) == 31


def test_shutdown_keeps_torque_off_until_reboot(backend: DeviceBackend) -> None:
    _write(backend, 1, "torque_enable", 1, 1)
    backend.shutdown(0, HardwareError.OVERLOAD)
    assert not backend.commands[0].torque
    assert _read(backend, 1, "torque_enable", 2) == 0
    assert _read(backend, 1, "hardware_error_status", 3) == HardwareError.OVERLOAD
    reboots = backend.commands[0].reboots
    assert _status(backend, Reboot(1), 4) is not None
    assert backend.commands[0].reboots == reboots + 1


def test_watchdog_trips_on_simulated_silence(bridge_backend: DeviceBackend) -> None:
    backend = bridge_backend
    timeout = _read(backend, PROFILE.bridge_id, "watchdog_timeout", 0, BRIDGE_TABLE)
    for i in IDS:
        _write(backend, i, "torque_enable", 1, 10)
    backend.tick(10 + timeout - 5)
    assert all(c.torque for c in backend.commands) and backend.counters.watchdog_trips == 0
    backend.tick(10 + timeout + 5)
    assert not any(c.torque for c in backend.commands) and backend.counters.watchdog_trips == 1


def test_estop_is_counted_and_drops_torque(bridge_backend: DeviceBackend) -> None:
    backend = bridge_backend
    _write(backend, 3, "torque_enable", 1, 1)
    _write(backend, PROFILE.bridge_id, "estop", 1, 2, BRIDGE_TABLE)
    assert backend.counters.estops == 1 and not backend.commands[2].torque
    assert _write(backend, 3, "torque_enable", 1, 3) != 0  # refused while latched


def test_can_frames_reach_the_same_tables(bridge_backend: DeviceBackend) -> None:
    backend = bridge_backend
    goals = [deg_to_ticks((j.min_deg + j.max_deg) / 2) for j in PROFILE.joints]
    out = backend.can_handle(cc.encode("SETPOINT", {"ShoulderGoal": goals[0], "ElbowGoal": goals[1],
                                                    "PenGoal": goals[2], "Seq": 0}), 5)
    assert [cc.decode(m).name for m in out] == ["STATUS"]
    assert [c.goal_ticks for c in backend.commands] == goals
    assert any(cc.decode(m).name == "DEVICE_HEARTBEAT" for m in backend.can_poll(6))


def _checked_corpus() -> list[tuple[bytes, bytes]]:
    """(frame, unstuffed body) of requests of every kind a host sends, good and refused."""
    goal, torque, led = SERVO_TABLE["goal_position"], SERVO_TABLE["torque_enable"], SERVO_TABLE["led"]
    pkts = [Ping(1), Ping(0xFE), Read(2, goal.address, 4), Read(200, 0, 64), Read(3, 0, 999),
            Write(1, torque.address, b"\x01"), Write(2, torque.address, b"\x01"),
            SyncWrite(goal.address, 4, {i: goal.encode(2048 + 30 * i) for i in IDS}),
            SyncRead(SERVO_TABLE["present_position"].address, 4, IDS), BulkRead(((1, 0, 4), (200, 0, 8))),
            Write(1, led.address, b"\xff\xff\xfd"[:led.size]), Write(1, 0, b"\x01"), Reboot(2), Status(1, 0, b"\x00")]
    out = [(encode(p), body_of(p)) for p in pkts]
    out.append((build_frame(1, b"\x55"), b"\x55"))  # a status without its error byte: no packet
    stuffed = body_of(Write(1, goal.address, b"\xff\xff\xfd\x00"))
    out.append((build_frame(1, stuffed), stuffed))  # FF FF FD in the body: stuffed on the wire
    return out


def test_a_checked_frame_is_answered_as_its_bytes() -> None:
    """feed_frame (the emulator's path: its decoder checked the frame) answers and acts exactly as feed."""
    for name in IN_PROCESS:
        a, b = backend_class(name)(PROFILE), backend_class(name)(PROFILE)
        for t, (frame, body) in enumerate(_checked_corpus(), start=1):
            assert b.feed_frame(frame, body, t) == a.feed(frame, t), (name, frame.hex(" "))
            assert list(b.commands) == list(a.commands) and b.changes == a.changes, name


def test_the_c_backend_checks_a_checked_frame_itself() -> None:
    """The C firmware decodes the frame's bytes (a corrupt CRC is refused), never the body it is handed."""
    if "c" not in IN_PROCESS:
        pytest.skip("no c backend")
    frame, body = encode(Ping(1)), body_of(Ping(1))
    bad = frame[:-1] + bytes((frame[-1] ^ 1,))
    c = backend_class("c")(PROFILE)
    assert c.feed_frame(bad, body, 1) == b""
    assert c.feed_frame(frame, body, 2) != b""


def test_unknown_backend_is_a_clear_error() -> None:
    with pytest.raises(BackendError, match="unknown firmware backend 'nosuch'; known: python"):
        backend_class("nosuch")


@pytest.mark.parametrize("name", IN_PROCESS)
def test_emulator_writes_on_every_backend(name: str) -> None:
    emu = Emulator(PROFILE, firmware=name)
    host = PacketHost(emu)
    host.torque(True)
    home = [deg_to_ticks(j.home_deg) for j in PROFILE.joints]
    target = (home[0] + 200, home[1] - 150, home[2])
    for _ in range(30):
        host.setpoint(target)
    assert host.wait_idle()
    got = host.present_ticks()
    assert all(abs(got[i] - t) <= 12 for i, t in zip(IDS, target, strict=True)), got
