"""SerialLink over real transports (pty, socket://, loop://, spy://): API, errors, retries, versions."""

from __future__ import annotations

import socket
import threading
import time

import pytest

from firmware_proto import packet as P
from firmware_proto.control_table import StatusWord
from firmware_proto.device import ControlTableDevice
from firmware_proto.link import (
    BACKENDS,
    CorruptFrame,
    DeviceStatusError,
    Link,
    LinkError,
    LinkTimeout,
    PortError,
    VersionMismatch,
    open_link,
)
from firmware_proto.link_serial import SerialLink
from firmware_proto.profile import load_profile
from firmware_proto.pty_serve import PtyServer

PROFILE = load_profile()


@pytest.fixture
def arm():
    dev = ControlTableDevice(PROFILE)
    goals: list[tuple[int, int]] = []
    dev.on_goal = lambda i, t: goals.append((i, t))
    with PtyServer(dev.feed) as srv:
        with open_link("serial", srv.port, timeout_s=0.3) as link:
            yield dev, link, goals
        assert srv.error is None


def test_backend_table_and_unknown_backend() -> None:
    assert set(BACKENDS) >= {"serial", "can"}
    assert issubclass(SerialLink, Link)
    with pytest.raises(LinkError, match="unknown link backend 'usb'"):
        open_link("usb", "x")


def test_missing_port_is_a_port_error() -> None:
    with pytest.raises(PortError, match="/dev/ttyUSB_nope.*check the path"):
        open_link("serial", "/dev/ttyUSB_nope")


def test_busy_port_is_a_port_error() -> None:
    with PtyServer(lambda b: b"") as srv, open_link("serial", srv.port), pytest.raises(PortError, match="busy"):
        open_link("serial", srv.port)


def test_closed_link_refuses_requests(arm) -> None:
    _, link, _ = arm
    link.close()
    with pytest.raises(PortError, match="not open"):
        link.ping(1)


def test_requests_and_fields(arm) -> None:
    dev, link, _ = arm
    assert link.ping(1) == 1060 and link.ping(200) == PROFILE.model_number
    assert link.check_version() == (2, PROFILE.firmware_version)
    assert link.read_field(200, "profile_name") == PROFILE.name
    assert link.read_field(200, "box_center_x") == round(PROFILE.box.center_mm[0] * 10)
    link.write_field(2, "led", 1)
    assert link.read(2, 65, 1) == b"\x01"
    link.write(3, 116, (2500).to_bytes(4, "little"))
    assert link.read_field(3, "goal_position") == 2500
    dev.set_internal(1, "present_velocity", -17)
    assert link.read_field(1, "present_velocity") == -17  # signed fields decode signed
    assert link.bulk_read([(1, 65, 1), (200, 8, 1)]) == {1: b"\x00", 200: b"\x02"}
    assert link.broadcast_ping(0.05) == {1: (1060, 46), 2: (1060, 46), 3: (1060, 46),
                                         200: (PROFILE.model_number, PROFILE.firmware_version)}
    with pytest.raises(ValueError, match="does not fit"):
        link.write_field(1, "led", 300)
    with pytest.raises(KeyError, match="no field 'nope'"):
        link.read_field(1, "nope")


def test_device_errors_are_typed(arm) -> None:
    _, link, _ = arm
    with pytest.raises(DeviceStatusError, match="DATA_LIMIT") as ei:
        link.write_field(1, "goal_position", 10)
    assert (ei.value.id, ei.value.code) == (1, P.StatusError.DATA_LIMIT)
    with pytest.raises(DeviceStatusError, match="ACCESS"):
        link.write_field(1, "present_position", 0)
    with pytest.raises(LinkTimeout, match="no reply from id.*7"):
        link.ping(7)


def test_setpoints_stream_in_order(arm) -> None:
    dev, link, goals = arm
    for i in (1, 2, 3):
        link.write_field(i, "torque_enable", 1)
    traj = [(2100 + k, 2200 + k, 2500 + k) for k in range(20)]
    assert link.stream_setpoints(traj, period_s=0.001) == 20
    last = dict(zip((1, 2, 3), traj[-1], strict=True))
    assert link.sync_read(116, 4, [1, 2, 3]) == {i: v.to_bytes(4, "little") for i, v in last.items()}
    assert [g for i, g in goals if i == 1] == [t[0] for t in traj]
    assert [g for i, g in goals if i == 3] == [t[2] for t in traj]


def test_estop_and_reboot(arm) -> None:
    dev, link, _ = arm
    link.write_field(1, "torque_enable", 1)
    link.estop()
    assert link.read_field(200, "status_word") & StatusWord.ESTOP
    assert link.read_field(1, "torque_enable") == 0
    assert link.alerts[200] is True  # the bridge flags the latched e-stop in every status
    with pytest.raises(DeviceStatusError, match="RESULT_FAIL"):
        link.write_field(1, "torque_enable", 1)
    link.reboot(200)
    assert not link.read_field(200, "status_word") & StatusWord.ESTOP


def test_version_gate(arm) -> None:
    dev, link, _ = arm
    dev.set_internal(200, "protocol_version", 3)
    with pytest.raises(VersionMismatch, match="protocol version 3"):
        link.check_version()
    dev.set_internal(200, "protocol_version", 2)
    dev.set_internal(200, "firmware_version", 2)
    with pytest.raises(VersionMismatch, match="firmware 2 is older"):
        link.check_version()


def test_retries_then_corrupt_frame() -> None:
    dev = ControlTableDevice(PROFILE)
    state = {"drop": 1, "corrupt": False}

    def flaky(data: bytes) -> bytes:
        out = dev.feed(data)
        if out and state["drop"]:
            state["drop"] -= 1
            return b""
        if out and state["corrupt"]:
            return out[:-1] + bytes((out[-1] ^ 0x01,))
        return out

    with PtyServer(flaky) as srv, open_link("serial", srv.port, timeout_s=0.1, retries=2, backoff_s=0.001) as link:
        assert link.ping(1) == 1060 and link.retries_used == 1
        state["corrupt"] = True
        with pytest.raises(CorruptFrame, match="ping id 1.*corrupt replies"):
            link.ping(1)


def test_socket_url() -> None:
    dev = ControlTableDevice(PROFILE)
    srv = socket.create_server(("127.0.0.1", 0))
    port = srv.getsockname()[1]

    def serve() -> None:
        conn, _ = srv.accept()
        with conn:
            while data := conn.recv(4096):
                conn.sendall(dev.feed(data))

    t = threading.Thread(target=serve, daemon=True)
    t.start()
    with open_link("serial", f"socket://127.0.0.1:{port}", timeout_s=0.5) as link:
        assert link.ping(2) == 1060
        assert link.read_field(200, "protocol_version") == 2
    t.join(2)
    srv.close()


def test_loop_url_hears_only_its_own_instructions() -> None:
    with open_link("serial", "loop://", timeout_s=0.05, retries=1) as link, pytest.raises(LinkTimeout):
        link.ping(1)  # the echo is an instruction packet, never a status


def test_spy_url_logs_the_exchange(tmp_path) -> None:
    dev = ControlTableDevice(PROFILE)
    log = tmp_path / "spy.txt"
    with PtyServer(dev.feed) as srv, open_link("serial", f"spy://{srv.port}?file={log}", timeout_s=0.3) as link:
        assert link.ping(1) == 1060
    lines = [" ".join(ln.split()[3:]).upper() for ln in log.read_text().splitlines()]  # hexdump: drop time, dir
    assert any(ln.startswith("FF FF FD 00 01 03 00 01 19 4E") for ln in lines)  # our ping on the wire
    assert any(" RX " in ln.upper() for ln in log.read_text().splitlines())  # and the reply (in read chunks)


def test_bad_options() -> None:
    with pytest.raises(ValueError, match="timeout_s"):
        SerialLink("loop://", timeout_s=0)


def test_late_duplicate_reply_is_not_taken_for_the_next_request() -> None:
    """A slow device answers the first copy of a request after the host already retried it, then answers the
    retry too; that second (stale) answer must not become the reply to the host's next request."""
    dev = ControlTableDevice(PROFILE)
    delays = [0.12, 0.05]  # seconds before the replies to the first two requests (timeout is 0.1 s)

    def slow(data: bytes) -> bytes:
        out = dev.feed(data)
        if out and delays:
            time.sleep(delays.pop(0))
        return out

    with PtyServer(slow) as srv, open_link("serial", srv.port, timeout_s=0.1, retries=2, backoff_s=0.001) as link:
        model = link.read(1, 0, 2)  # model number, answered late and twice
        assert int.from_bytes(model, "little") == 1060 and link.retries_used == 1
        # same id, same size, different field: a stale model-number reply would read as 1060 here
        assert int.from_bytes(link.read(1, 132, 2), "little") != 1060
        assert link.read_field(1, "model_number") == 1060


def test_a_pty_is_read_and_written_through_its_fd_a_url_through_pyserial(arm) -> None:
    _, link, _ = arm
    assert link._fd is not None  # the direct path: one select + one read per reply
    with open_link("serial", "loop://", timeout_s=0.05, retries=0) as url:
        assert url._fd is None


def test_a_port_nobody_reads_is_a_write_timeout_not_a_hang() -> None:
    """The direct write waits for room at most the write timeout (max(timeout_s, 1 s)), then PortError."""
    import os
    import tty

    master, slave = os.openpty()
    tty.setraw(master)
    try:
        with open_link("serial", os.ttyname(slave), timeout_s=0.05) as link:
            t0 = time.monotonic()
            with pytest.raises(PortError, match="write to .*failed: write timeout"):
                for _ in range(100_000):  # the pty buffer fills: nobody reads the master
                    link.send_setpoint(2048, 2048, 2048)
            assert time.monotonic() - t0 < 30
    finally:
        os.close(master)
        os.close(slave)


def test_a_vanished_device_is_a_port_error_on_read() -> None:
    import os

    master, slave = os.openpty()
    try:
        with open_link("serial", os.ttyname(slave), timeout_s=0.5, retries=0) as link:
            os.close(master)
            master = -1
            with pytest.raises(PortError):
                link.ping(1)
    finally:
        for fd in (master, slave):
            if fd >= 0:
                os.close(fd)
