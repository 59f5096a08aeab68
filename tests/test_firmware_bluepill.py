"""The STM32F103 "Blue Pill" image (mcu/board_bluepill.c): cross-built, turned into the files the flashing
tools take, and run in QEMU's stm32vldiscovery (an STM32F100: the same USART1, SysTick and memory map;
no RCC, GPIO, timer or flash controller models, which read 0). Its host UART answers as the bridge, a
goal moves the servo's pulse on the telemetry UART (USART3) and one beyond the limit does not, SYNC
READ runs as a job on the real core, and host silence trips the watchdog, which stops the pulses."""

from __future__ import annotations

import os
import shutil
import struct
import time

import pytest

from firmware_proto import packet as P
from firmware_proto.control_table import SERVO_TABLE, XL430_MODEL_NUMBER, StatusWord, joint_tick_limits
from firmware_proto.firmware import build
from firmware_proto.firmware.qemu import QemuBoard, read_all
from firmware_proto.profile import load_profile
from firmware_proto.stream import StreamDecoder

needs_arm = pytest.mark.skipif(not shutil.which(build.ARM_GCC),
                               reason="arm-none-eabi-gcc not installed (make firmware-tools installs it)")
needs_qemu = pytest.mark.skipif(not (shutil.which("qemu-system-arm") and shutil.which(build.ARM_GCC)),
                                reason="qemu-system-arm or arm-none-eabi-gcc not installed (make firmware-tools)")
PROFILE = load_profile()
BRIDGE = PROFILE.bridge_id


@needs_arm
def test_flash_files_hold_the_image_at_the_flash_origin(tmp_path):
    elf = build.mcu_image("cortex-m3", board="bluepill")
    files = build.flash_files(elf, tmp_path)
    image = files[".bin"].read_bytes()
    sizes = build.section_sizes(elf)
    assert len(image) == sizes[".text"] + sizes[".data"]
    sp, reset = struct.unpack_from("<II", image)
    assert sp == 0x20000000 + build.RAM_BUDGET  # the stack starts at the top of the 8 KB RAM budget
    assert reset & 1 and 0x08000000 <= reset < 0x08000000 + len(image)  # a Thumb address inside the image
    assert files[".hex"].read_text().startswith(":020000040800")  # Intel hex, extended address 0x0800


class Host:
    """The host side of the image's USART1: one request, its status packets."""

    def __init__(self, fd: int) -> None:
        self.fd = fd
        self.dec = StreamDecoder()
        read_all(fd)

    def ask(self, pkt, replies: int = 1, timeout_s: float = 3.0) -> list[P.Status]:
        os.write(self.fd, P.encode(pkt))
        got: list[P.Status] = []
        deadline = time.monotonic() + timeout_s
        while len(got) < replies and time.monotonic() < deadline:
            time.sleep(0.01)
            got += [p for p in self.dec.feed(read_all(self.fd)) if isinstance(p, P.Status)]
        assert len(got) == replies, f"{pkt}: {len(got)} of {replies} replies"
        return got


class Telemetry:
    """The 'S' frames of USART3 (mcu/main.c: A5 'S' u16 x 3 sum), every 20 ms of the image's time and on
    each change. Waits poll the frames up to a deadline: QEMU shares the machine, so its time runs late."""

    def __init__(self, fd: int) -> None:
        self.fd = fd
        self.rx = b""

    def frames(self, at_least: int = 0, timeout_s: float = 10.0) -> list[tuple[int, int, int]]:
        """The frames that arrived since the last call (waiting for `at_least` of them)."""
        out: list[tuple[int, int, int]] = []
        deadline = time.monotonic() + timeout_s
        while True:
            self.rx += read_all(self.fd)
            while (k := self.rx.find(b"\xa5S")) >= 0 and len(self.rx) - k >= 9:
                f, self.rx = self.rx[k:k + 9], self.rx[k + 9:]
                if sum(f[2:8]) & 0xFF == f[8]:
                    out.append(struct.unpack_from("<HHH", f, 2))
            if len(out) >= at_least or time.monotonic() > deadline:
                return out
            time.sleep(0.02)

    def wait(self, pred, timeout_s: float = 10.0) -> tuple[int, int, int]:
        """The first frame from now on for which pred holds."""
        self.frames()
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for f in self.frames():
                if pred(f):
                    return f
            time.sleep(0.02)
        raise AssertionError(f"no telemetry frame matched within {timeout_s} s")


@needs_qemu
def test_the_bluepill_image_in_qemu_answers_moves_refuses_and_trips_its_watchdog():
    with QemuBoard("bluepill", serials=3) as q:
        q.wait_for_reply(0, P.encode(P.Ping(BRIDGE)), bytes((0xFF, 0xFF, 0xFD, 0x00, BRIDGE)))  # and drained
        tel = Telemetry(q.hold(2))
        h = Host(q.hold(0))
        (st,) = h.ask(P.Ping(1))
        assert struct.unpack_from("<H", st.data)[0] == XL430_MODEL_NUMBER
        assert tel.wait(lambda f: True) == (0, 0, 0)  # torque off: no pulses
        lo, hi = joint_tick_limits(PROFILE.shoulder)
        goal = (lo + hi) // 2
        assert h.ask(P.Write(1, SERVO_TABLE["torque_enable"].address, b"\x01"))[0].code == 0
        assert h.ask(P.Write(1, SERVO_TABLE["goal_position"].address, goal.to_bytes(4, "little")))[0].code == 0
        want = 500 + (goal - lo) * 2000 // (hi - lo)
        tel.wait(lambda f: f[0] == want)
        beyond = h.ask(P.Write(1, SERVO_TABLE["goal_position"].address, (hi + 1).to_bytes(4, "little")))
        assert beyond[0].code == P.StatusError.DATA_LIMIT
        # SYNC READ: three replies, stepped out one per loop pass; no feedback: present = the accepted goal
        got = h.ask(P.SyncRead(SERVO_TABLE["present_position"].address, 4, (1, 2, 3)), replies=3)
        assert [s.id for s in got] == [1, 2, 3] and int.from_bytes(got[0].data, "little") == goal
        seen = tel.frames(at_least=3)
        assert len(seen) >= 3 and all(f[0] == want for f in seen)  # the refused goal never reached the pin
        # silence beyond the 500 ms watchdog (nothing on the host link, which would feed it): pulses stop
        tel.wait(lambda f: f[0] == 0)
        (sw,) = h.ask(P.Read(BRIDGE, 180, 2))
        assert int.from_bytes(sw.data, "little") & StatusWord.WATCHDOG


@needs_arm
def test_the_image_tool_writes_the_files_and_says_how_to_flash_them(tmp_path, capsys):
    from tools import firmware_image

    assert firmware_image.main(["--board", "bluepill", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert f"st-flash --reset write {tmp_path}/cal-robot-fw.bin 0x08000000" in out and "stm32flash -w" in out
    assert {p.name for p in tmp_path.iterdir()} == {"cal-robot-fw.elf", "cal-robot-fw.bin", "cal-robot-fw.hex"}
    assert firmware_image.main(["--board", "uno"]) == 2
    assert "unknown board 'uno'" in capsys.readouterr().err
