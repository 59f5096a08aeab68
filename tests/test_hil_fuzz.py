"""Random bytes thrown at the emulator never crash it and never move a joint.

In-process: 1 MiB of seeded random bytes (a quarter of it salted with Protocol 2.0 headers so the
decoder's framing paths run, not only its garbage skipper) in random chunk sizes through
`Emulator.feed`, with simulated time passing between chunks and a valid ping every so often (a host
that keeps the watchdog fed). Over the pty: 256 KiB into a running `cal-hil`, then a normal session.
Afterwards: the joints are where they were (within deadband + backlash), goals and torque unchanged,
and the device still answers correctly.
"""

from __future__ import annotations

import os

import numpy as np
import pytest
import serial

from firmware_proto.control_table import deg_to_ticks
from firmware_proto.link import open_link
from firmware_proto.packet import HEADER, Ping, encode
from hil_sim.emulator import Emulator
from hil_sim.host import PacketHost


def _random_stream(rng: np.random.Generator, n: int) -> bytes:
    data = bytearray(rng.integers(0, 256, n, dtype=np.uint8).tobytes())
    for pos in rng.integers(0, n - 8, n // 256):  # headers with random ids / lengths after them
        data[pos:pos + 4] = HEADER
    return bytes(data)


def test_a_mebibyte_of_random_bytes_moves_nothing() -> None:
    emu = Emulator()
    host = PacketHost(emu)
    host.torque(True)
    goal = (deg_to_ticks(70.0), deg_to_ticks(100.0), deg_to_ticks(80.0))
    host.setpoint(goal)
    assert host.wait_idle()
    before = np.array(emu.joint_deg())
    goals_before = list(emu.arm.goal_deg)
    rng = np.random.default_rng(1234)
    ping = encode(Ping(1))
    sent = answered = 0
    chunks = 0
    while sent < 1 << 20:
        n = int(rng.integers(1, 512))
        blob = _random_stream(rng, n) if rng.random() < 0.25 else rng.integers(0, 256, n, dtype=np.uint8).tobytes()
        emu.feed(blob)
        sent += n
        chunks += 1
        if chunks % 50 == 0:
            emu.advance(0.005)
            reply = emu.feed(b"\x00" * 8 + ping)  # resynchronises after whatever garbage came before
            answered += bool(reply)
    assert answered >= chunks // 50 - 2  # a frame split by garbage may be lost, not more
    after = np.array(emu.joint_deg())
    tol = np.array([j.servo.deadband_deg + j.servo.backlash_deg for j in emu.profile.joints])
    assert np.all(np.abs(after - before) <= tol), (before, after)
    assert emu.arm.goal_deg == goals_before and all(emu.arm.torque_on)
    assert emu.board.inked_samples == 0
    assert host.ping(1) is not None and host.read_field(1, "goal_position") == goal[0]


@pytest.mark.hil
def test_random_bytes_over_the_pty_then_a_normal_session(hil) -> None:
    with open_link("serial", hil.serial, timeout_s=0.5) as link:
        # garbage is not host traffic: without this the watchdog would (rightly) drop torque meanwhile
        link.write_field(200, "watchdog_timeout", 0)
        for sid in (1, 2, 3):
            link.write_field(sid, "torque_enable", 1)
        start = [int(link.read_field(s, "present_position")) for s in (1, 2, 3)]
    rng = np.random.default_rng(99)
    with serial.Serial(hil.serial, 1_000_000, timeout=0.01) as port:
        for _ in range(64):
            port.write(_random_stream(rng, 4096))
            port.read(4096)  # whatever a random frame might have provoked
    with open_link("serial", hil.serial, timeout_s=0.5, retries=3) as link:
        assert link.ping(1) == 1060
        now = [int(link.read_field(s, "present_position")) for s in (1, 2, 3)]
        assert all(abs(a - b) <= 12 for a, b in zip(start, now, strict=True)), (start, now)  # 12 ticks ~ 1 deg
        assert [link.read_field(s, "torque_enable") for s in (1, 2, 3)] == [1, 1, 1]
    assert os.path.exists(hil.serial)  # still serving
