"""The `qemu` firmware backend: the cross-built Cortex-M0+ image itself, in qemu-system-arm (mps2-an385).

The image is the one the size report measures (firmware_proto/firmware/mcu, board_mps2.c). QEMU puts
its UART0 on a pty that the host opens directly, like a USB serial port (`host_port`: cal-hil prints it
as `serial:`), and its UART1 on a second pty, the sensor link (mcu/main.c): the firmware sends its
three servo pulse widths there ('S' frames, 500..2500 us over each joint's tick limits; 0 = no
pulses = torque off), and this backend sends back,
every firmware tick, the servos' measured state ('M' frames) and the camera URL ('U'). So the bytes
the host exchanges are answered by the very machine code an MCU would run; the price is real time:
QEMU's SysTick follows the wall clock, so `cal-hil --firmware qemu` needs --realtime.

Not carried by the pulse link (documented in docs/firmware.md): the moving_threshold and
temperature_limit a host writes (the servo models keep their defaults), reboot counts, CAN (the
MPS2 has no CAN controller), and the brownout fault (a power cycle would be a new QEMU on new ptys).
"""

from __future__ import annotations

import atexit
import os
import time
from collections.abc import Sequence
from typing import TYPE_CHECKING

from firmware_proto.control_table import deg_to_ticks, joint_tick_limits
from firmware_proto.firmware.gen_tables import render
from firmware_proto.firmware.qemu import QemuBoard, QemuError
from firmware_proto.profile import DeviceProfile, load_profile

from .backend import BackendError, BridgeCounters, DeviceBackend, ServoCommand, ServoFeedback

if TYPE_CHECKING:
    import can

START_TIMEOUT_S = 10.0


def pulse_to_ticks(us: int, lo: int, hi: int) -> int:
    """mcu/main.c's pulse_us inverted: 500 us = the joint's lower tick limit, 2500 us its upper one."""
    return lo + round((us - 500) * (hi - lo) / 2000)


class QemuBackend(DeviceBackend):
    name = "qemu"
    external_host = True  # the host talks to QEMU's UART0 pty, not through the emulator

    def __init__(self, profile: DeviceProfile) -> None:
        super().__init__(profile)
        if render(profile) != render(load_profile()):
            raise BackendError("the qemu image carries the shipped profile's tables; use the default --profile")
        try:
            self._q = QemuBoard("mps2", serials=2, target="cortex-m0plus")
        except QemuError as e:
            raise BackendError(str(e)) from None
        self._proc = self._q.proc
        atexit.register(self.close)
        self.host_port = self._q.ptys[0]
        # QEMU drops what the image sends while no reader holds a pty: keep the host side open (raw, never
        # read) so a host that opens the port and asks at once is answered
        self._hold = self._q.hold(0)
        self._io = self._q.hold(1)
        self._lims = [joint_tick_limits(j) for j in profile.joints]
        self._commands = [ServoCommand(deg_to_ticks(min(max(j.home_deg, j.min_deg), j.max_deg)))
                          for j in profile.joints]
        self._counters = BridgeCounters()
        self._rx = b""
        self._feedback: Sequence[ServoFeedback] | None = None
        self._url = b""
        self._url_sent = b""
        self._handshake()

    def _handshake(self) -> None:
        """Until QEMU has seen both ptys connected, what the firmware sends is lost: ping the bridge on the
        host port (the reply is read here, so no host sees it) and wait for a pulse frame on the link."""
        from firmware_proto.packet import Ping, encode

        ping, want = encode(Ping(self.bridge_id)), bytes((0xFF, 0xFF, 0xFD, 0x00, self.bridge_id))
        deadline = time.monotonic() + START_TIMEOUT_S
        got, pulses = b"", b""
        while want not in got or b"\xa5S" not in pulses:
            if time.monotonic() > deadline or self._proc.poll() is not None:
                self.close()
                raise BackendError("the firmware in QEMU did not answer a ping on its host UART within "
                                   f"{START_TIMEOUT_S:.0f} s")
            if want not in got:
                os.write(self._hold, ping)
            time.sleep(0.05)
            for fd, name in ((self._hold, "got"), (self._io, "pulses")):
                try:
                    chunk = os.read(fd, 4096)
                except (BlockingIOError, OSError):
                    continue
                if name == "got":
                    got += chunk
                else:
                    pulses += chunk

    def close(self) -> None:
        self._q.close()

    # ---- the sensor link
    def _send(self, kind: bytes, payload: bytes) -> bool:
        """One sensor-link frame, whole or not at all (a torn frame would desynchronise the firmware's parser)."""
        frame = b"\xa5" + kind + payload + bytes((sum(payload) & 0xFF,))
        try:  # QEMU is behind: the next tick sends fresh values anyway
            return os.write(self._io, frame) == len(frame)
        except BlockingIOError:
            return False

    def _read_pulses(self) -> None:
        try:
            self._rx += os.read(self._io, 4096)
        except (BlockingIOError, OSError):
            return
        rx = self._rx
        last = None
        while True:
            k = rx.find(b"\xa5S")
            if k < 0 or len(rx) - k < 9:
                break
            f = rx[k:k + 9]
            rx = rx[k + 9:]
            if sum(f[2:8]) & 0xFF == f[8]:
                last = f
            # a bad checksum: resynchronised on the next A5 'S'
        self._rx = rx[-8:]
        if last is None:
            return
        for i in range(3):
            us = last[2 + 2 * i] | (last[3 + 2 * i] << 8)
            c = self._commands[i]
            if us:
                c.goal_ticks = pulse_to_ticks(us, *self._lims[i])
            if bool(us) != c.torque:
                c.torque = bool(us)
                self.changes += 1

    # ---- the seam
    @property
    def commands(self) -> Sequence[ServoCommand]:
        return self._commands

    @property
    def counters(self) -> BridgeCounters:
        return self._counters

    def feed(self, data: bytes, now_ms: int) -> bytes:
        raise BackendError("the qemu backend serves its own UART pty (host_port); nothing is fed through hil_sim")

    def can_handle(self, msg: can.Message, now_ms: int) -> list[can.Message]:
        return []  # no CAN controller on the MPS2 board

    def can_poll(self, now_ms: int) -> list[can.Message]:
        return []

    def tick(self, now_ms: int) -> None:
        self._read_pulses()
        if self._feedback is not None:
            for role, fb in enumerate(self._feedback):
                self._send(b"M", bytes((role,)) + int(fb.position).to_bytes(4, "little", signed=True)
                           + bytes((fb.moving & 1, fb.hw_error & 0xFF)))
        if self._url != self._url_sent and self._send(b"U", self._url):
            self._url_sent = self._url

    def sense(self, feedback: Sequence[ServoFeedback], camera_ok: bool) -> None:
        self._feedback = feedback

    def shutdown(self, joint: int, hw_error: int) -> None:
        self._commands[joint].torque = False  # the firmware reads hw_error on the next 'M' frame
        self.changes += 1

    def set_camera_url(self, url: str) -> None:
        """Hand the URL to the firmware and return only once its bridge table holds it: cal-hil prints `ready`
        after this, and a host that reads camera_url at once must not find it empty."""
        self._url = url.encode("ascii")[:64].ljust(64, b"\x00")
        deadline = time.monotonic() + START_TIMEOUT_S
        while self._read_camera_url() != self._url:
            if time.monotonic() > deadline or self._proc.poll() is not None:
                raise BackendError(f"the firmware in QEMU did not take the camera URL within {START_TIMEOUT_S:.0f} s")
            self._send(b"U", self._url)
            time.sleep(0.05)
        self._url_sent = self._url
        self._drain_hold()

    def _drain_hold(self, quiet_s: float = 0.2) -> None:
        """Read away late copies of the READs above so the host's first read finds nothing stale."""
        last = time.monotonic()
        while time.monotonic() - last < quiet_s:
            time.sleep(0.02)
            try:
                if os.read(self._hold, 4096):
                    last = time.monotonic()
            except (BlockingIOError, OSError):
                pass

    def _read_camera_url(self) -> bytes | None:
        """camera_url as the firmware answers a READ on the held host port (before any host has opened it)."""
        from firmware_proto.control_table import BRIDGE_TABLE
        from firmware_proto.packet import Read, Status, encode
        from firmware_proto.stream import StreamDecoder

        f = BRIDGE_TABLE["camera_url"]
        os.write(self._hold, encode(Read(self.bridge_id, f.address, f.size)))
        decoder, end = StreamDecoder(), time.monotonic() + 0.5
        while time.monotonic() < end:
            time.sleep(0.01)
            try:
                chunk = os.read(self._hold, 4096)
            except (BlockingIOError, OSError):
                continue
            for pkt in decoder.feed(chunk):
                if isinstance(pkt, Status) and pkt.id == self.bridge_id and len(pkt.data) == f.size:
                    return pkt.data
        return None
