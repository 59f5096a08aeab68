"""Interop with a peer nobody here wrote: ROBOTIS dynamixel-sdk, both directions, over real ptys.

(a) dynamixel-sdk's PortHandler + PacketHandler (+ Group* helpers) drive our ControlTableDevice
    served on /dev/pts/N by PtyServer.
(b) our SerialLink drives a device built from dynamixel-sdk's packet layer: its CRC (updateCRC),
    byte (un)stuffing and txPacket framing produce every reply byte.
"""

from __future__ import annotations

import os
import select
import threading
import tty

import dynamixel_sdk.port_handler
import pytest
from dynamixel_sdk import (
    COMM_SUCCESS,
    GroupBulkRead,
    GroupSyncRead,
    GroupSyncWrite,
    PacketHandler,
    PortHandler,
)
from dynamixel_sdk.robotis_def import INST_PING, INST_READ, INST_SYNC_READ, INST_SYNC_WRITE, INST_WRITE

from firmware_proto.control_table import deg_to_ticks
from firmware_proto.device import ControlTableDevice
from firmware_proto.link import DeviceStatusError, LinkTimeout, open_link
from firmware_proto.profile import load_profile
from firmware_proto.pty_serve import PtyServer

PROFILE = load_profile()


@pytest.fixture
def served(monkeypatch):
    # The sdk busy-polls the port holding the GIL while our server thread shares the process; on a loaded
    # machine its default 34 ms reply timeout (2 x a 16 ms USB latency timer) can expire. Give it the
    # margin a slow USB adapter would need; the protocol exchange is unchanged.
    monkeypatch.setattr(dynamixel_sdk.port_handler, "LATENCY_TIMER", 250)
    dev = ControlTableDevice(PROFILE)
    with PtyServer(dev.feed) as srv:
        port = PortHandler(srv.port)
        assert port.openPort() and port.setBaudRate(1_000_000)
        try:
            yield dev, port, PacketHandler(2.0), srv
        finally:
            port.closePort()
        assert srv.error is None


# ------------------------------------------------------------------------- (a) sdk -> our device


def test_sdk_pings_reads_and_writes_our_device(served) -> None:
    dev, port, ph, _ = served
    model, res, err = ph.ping(port, 1)
    assert (model, res, err) == (1060, COMM_SUCCESS, 0)
    model, res, err = ph.ping(port, 200)
    assert (model, res, err) == (PROFILE.model_number, COMM_SUCCESS, 0)
    pos, res, err = ph.read4ByteTxRx(port, 2, 132)
    assert res == COMM_SUCCESS and err == 0 and pos == deg_to_ticks(PROFILE.elbow.home_deg)
    assert ph.write1ByteTxRx(port, 2, 64, 1) == (COMM_SUCCESS, 0)
    assert dev.get(2, "torque_enable") == 1
    assert ph.write4ByteTxRx(port, 2, 116, 2500) == (COMM_SUCCESS, 0)
    assert dev.get(2, "goal_position") == 2500
    val, res, err = ph.read2ByteTxRx(port, 200, 16)  # bridge upper_link, 0.1 mm
    assert (val, res, err) == (round(PROFILE.upper_mm * 10), COMM_SUCCESS, 0)
    data, res, err = ph.readTxRx(port, 200, 144, 32)
    assert res == COMM_SUCCESS and bytes(data).rstrip(b"\x00").decode() == PROFILE.name


def test_sdk_sees_our_error_codes(served) -> None:
    _, port, ph, _ = served
    res, err = ph.write4ByteTxRx(port, 1, 116, 100)  # below the shoulder's min position limit
    assert res == COMM_SUCCESS and err == 6
    assert "limit" in ph.getRxPacketError(err).lower()
    res, err = ph.write4ByteTxRx(port, 1, 132, 0)  # read-only
    assert (res, err) == (COMM_SUCCESS, 7)
    ph.write1ByteTxRx(port, 1, 64, 1)
    res, err = ph.write1ByteTxRx(port, 1, 9, 0)  # EEPROM while torque on
    assert err == 7


def test_sdk_unstuffed_payload_is_refused_not_misapplied(served) -> None:
    # dynamixel-sdk 4.x's txPacket ignores addStuffing's result when stuffing grows the packet, so a payload
    # holding FF FF FD goes out unstuffed: a header inside the frame. Our device must not apply it.
    dev, port, ph, srv = served
    before = dev.get(1, "goal_velocity")
    res, _ = ph.write4ByteTxRx(port, 1, 104, 0x00FDFFFF)
    assert res != COMM_SUCCESS
    assert dev.get(1, "goal_velocity") == before
    assert ph.read4ByteTxRx(port, 1, 104) == (before, COMM_SUCCESS, 0)  # and the link still works


def test_sdk_group_sync_and_bulk(served) -> None:
    dev, port, ph, _ = served
    sw = GroupSyncWrite(port, ph, 116, 4)
    goals = {1: 2100, 2: 2200, 3: 2300}
    for i, g in goals.items():
        assert sw.addParam(i, list(g.to_bytes(4, "little")))
    assert sw.txPacket() == COMM_SUCCESS
    sr = GroupSyncRead(port, ph, 116, 4)
    for i in goals:
        sr.addParam(i)
    assert sr.txRxPacket() == COMM_SUCCESS
    assert {i: sr.getData(i, 116, 4) for i in goals} == goals
    assert sr.fastSyncRead() == COMM_SUCCESS  # one combined status packet from id 0xFE
    assert {i: sr.getData(i, 116, 4) for i in goals} == goals
    br = GroupBulkRead(port, ph)
    assert br.addParam(1, 116, 4) and br.addParam(200, 8, 1)
    assert br.txRxPacket() == COMM_SUCCESS
    assert br.getData(1, 116, 4) == 2100 and br.getData(200, 8, 1) == PROFILE.protocol_version


def test_sdk_broadcast_ping_reboot_regwrite_action(served) -> None:
    dev, port, ph, _ = served
    found, res = ph.broadcastPing(port)
    assert res == COMM_SUCCESS
    assert found == {1: [1060, 46], 2: [1060, 46], 3: [1060, 46], 200: [PROFILE.model_number,
                                                                         PROFILE.firmware_version]}
    assert ph.regWriteTxRx(port, 3, 116, 4, list((2900).to_bytes(4, "little"))) == (COMM_SUCCESS, 0)
    assert dev.get(3, "goal_position") != 2900
    assert ph.action(port, 254) == COMM_SUCCESS  # broadcast: no reply, so read back to see it applied
    assert ph.read4ByteTxRx(port, 3, 116) == (2900, COMM_SUCCESS, 0)
    ph.write1ByteTxRx(port, 3, 65, 1)
    assert ph.reboot(port, 3) == (COMM_SUCCESS, 0)
    assert dev.get(3, "led") == 0
    assert ph.factoryReset(port, 3, 0x01) == (COMM_SUCCESS, 0)


# ------------------------------------------------------------------------- (b) our link -> sdk device


class SdkDevice:
    """A 3-servo device whose framing, CRC check, unstuffing and replies all come from dynamixel-sdk."""

    def __init__(self, drop_first: int = 0) -> None:
        self.ph = PacketHandler(2.0)
        self.mem = {i: bytearray(148) for i in (1, 2, 3)}
        for m in self.mem.values():
            m[0:2] = (1060).to_bytes(2, "little")
            m[6] = 46
        self.drop_first = drop_first  # ignore this many requests (to exercise the link's retries)
        self.seen: list[int] = []

    def start(self) -> str:
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        self.stop_r, self.stop_w = os.pipe()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()
        return os.ttyname(self.slave)

    def stop(self) -> None:
        os.write(self.stop_w, b"x")
        self.thread.join(2)
        for fd in (self.master, self.slave, self.stop_r, self.stop_w):
            os.close(fd)

    def _status(self, dev_id: int, error: int, data: bytes = b"") -> None:
        # The sdk's own txPacket drops addStuffing's result when stuffing grows the packet (it rebinds a
        # local list), so frame it here from the same sdk functions: addStuffing, then updateCRC.
        n = 4 + len(data)
        tx = [0xFF, 0xFF, 0xFD, 0x00, dev_id, n & 0xFF, n >> 8, 0x55, error, *data, 0, 0]
        tx = self.ph.addStuffing(tx)
        total = 7 + (tx[5] | tx[6] << 8)
        crc = self.ph.updateCRC(0, tx, total - 2)
        tx[total - 2], tx[total - 1] = crc & 0xFF, crc >> 8
        os.write(self.master, bytes(tx[:total]))

    def _run(self) -> None:
        buf = bytearray()
        while True:
            r, _, _ = select.select([self.master, self.stop_r], [], [])
            if self.stop_r in r:
                return
            buf += os.read(self.master, 4096)
            while True:
                i = buf.find(b"\xff\xff\xfd\x00")
                if i < 0 or len(buf) - i < 7:
                    break
                del buf[:i]
                total = 7 + (buf[5] | buf[6] << 8)
                if len(buf) < total:
                    break
                pkt = list(buf[:total])
                del buf[:total]
                if self.ph.updateCRC(0, pkt, total - 2) != pkt[-2] | pkt[-1] << 8:
                    continue
                self._handle(self.ph.removeStuffing(pkt))

    def _handle(self, p: list[int]) -> None:
        dev_id, instr = p[4], p[7]
        n = (p[5] | p[6] << 8) - 3
        params = bytes(p[8:8 + n])
        self.seen.append(instr)
        if self.drop_first > 0:
            self.drop_first -= 1
            return
        if instr == INST_PING and dev_id in self.mem:
            self._status(dev_id, 0, bytes(self.mem[dev_id][0:2]) + bytes((self.mem[dev_id][6],)))
        elif instr == INST_READ and dev_id in self.mem:
            a, ln = int.from_bytes(params[0:2], "little"), int.from_bytes(params[2:4], "little")
            self._status(dev_id, 0, bytes(self.mem[dev_id][a:a + ln]))
        elif instr == INST_WRITE and dev_id in self.mem:
            a = int.from_bytes(params[0:2], "little")
            if a == 132:  # present position is read-only here too
                self._status(dev_id, 7)
                return
            self.mem[dev_id][a:a + len(params) - 2] = params[2:]
            self._status(dev_id, 0)
        elif instr == INST_SYNC_WRITE:
            a, ln = int.from_bytes(params[0:2], "little"), int.from_bytes(params[2:4], "little")
            for k in range(4, len(params), ln + 1):
                self.mem[params[k]][a:a + ln] = params[k + 1:k + 1 + ln]
        elif instr == INST_SYNC_READ:
            a, ln = int.from_bytes(params[0:2], "little"), int.from_bytes(params[2:4], "little")
            for i in params[4:]:
                self._status(i, 0, bytes(self.mem[i][a:a + ln]))


@pytest.fixture
def sdk_device():
    dev = SdkDevice()
    port = dev.start()
    try:
        yield dev, port
    finally:
        dev.stop()


def test_our_link_talks_to_sdk_built_device(sdk_device) -> None:
    dev, port = sdk_device
    with open_link("serial", port, timeout_s=0.3) as link:
        assert link.ping(2) == 1060
        link.write_field(1, "goal_position", 0x00FDFFFF)  # data with FF FF FD: stuffed on the wire
        assert dev.mem[1][116:120] == bytes.fromhex("FF FF FD 00")
        assert link.read_field(1, "goal_position") == 0x00FDFFFF  # the sdk stuffed its reply, we un-stuffed
        link.send_setpoint(2000, 2100, 3000)
        got = link.sync_read(116, 4, [1, 2, 3])
        assert {i: int.from_bytes(b, "little") for i, b in got.items()} == {1: 2000, 2: 2100, 3: 3000}
        with pytest.raises(DeviceStatusError) as ei:
            link.write(1, 132, b"\x00\x00\x00\x00")
        assert ei.value.code == 7 and ei.value.id == 1
        with pytest.raises(LinkTimeout):
            link.ping(5)


def test_link_retries_a_silent_first_attempt(sdk_device) -> None:
    dev, port = sdk_device
    dev.drop_first = 2
    with open_link("serial", port, timeout_s=0.1, retries=2, backoff_s=0.001) as link:
        assert link.ping(3) == 1060
        assert link.retries_used == 2
    assert dev.seen.count(INST_PING) == 3
