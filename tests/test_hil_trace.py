"""The emulator's behaviour, bit for bit: fixed host scripts replayed against the golden trace.

Each run drives an in-process `Emulator` (fast mode, never started, so it is a pure function of its
input) with a fixed script: serial setpoints that ink a square plus reads, polls, chunked and
garbled bytes, a reboot, the e-stop and a watchdog trip; the same over CAN frames; and both with a
seeded fault set. What it records is every byte / frame on the wire both ways, the servo angles and
tip path, the ink raster, the event counters and the camera's JPEG bytes. The digests of those are
compared with `tests/data/hil_trace.json`, recorded before the emulator was split into modules; a
refactor of hil_sim that changes any of them changed behaviour.

Regenerate (only for an intended behaviour change, and say so in the commit):
    python tests/test_hil_trace.py --write
"""

from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path

import pytest

from firmware_proto import can_codec as cc
from firmware_proto.control_table import BRIDGE_TABLE, SERVO_TABLE
from firmware_proto.packet import BulkRead, Ping, Read, Reboot, SyncRead, SyncWrite, Write, encode
from firmware_proto.profile import load_profile
from hil_sim.emulator import Emulator
from runtime import kinematics as K

GOLDEN = Path(__file__).with_name("data") / "hil_trace.json"
PROFILE = load_profile()
GEOM = K.ArmGeometry.from_profile(PROFILE)
IDS = (1, 2, 3)
SQUARE = [(6.0, 6.0), (22.0, 6.0), (22.0, 22.0), (6.0, 22.0), (6.0, 6.0)]
FAULTS = ("drop_frames=0.03,stall=elbow@0.9s,overload=pen@1.4s,overheat=shoulder@0.4s,brownout=@1.9s,"
          "camera_freeze=@1.0s,camera_drop=0.3")
WIRE_FAULTS = "corrupt=0.002,drop_bytes=0.001"


def _ticks(x: float, y: float, z: float) -> tuple[int, ...]:
    return tuple(int(t) for t in K.deg_to_ticks(K.paper_to_joints(GEOM, PROFILE.box, x, y, z).reshape(3)))


def _square_path() -> list[tuple[int, ...]]:
    pts = [_ticks(*SQUARE[0], 5.0)] * 40 + [_ticks(*SQUARE[0], 2.0)] * 15
    for (xa, ya), (xb, yb) in zip(SQUARE, SQUARE[1:], strict=False):
        pts += [_ticks(xa + (xb - xa) * k / 25, ya + (yb - ya) * k / 25, 2.0) for k in range(1, 26)]
    return pts + [_ticks(*SQUARE[-1], 5.0)] * 15


def _field(name: str, table=SERVO_TABLE):
    return table[name]


class _Recorder:
    def __init__(self, emu: Emulator) -> None:
        self.emu = emu
        self.wire = hashlib.sha256()
        self.jpeg = hashlib.sha256()
        self.n_in = self.n_out = self.jpegs = 0

    def serial(self, data: bytes) -> bytes:
        out = self.emu.feed(data)
        self.wire.update(b"H%d:" % len(data) + data + b"D%d:" % len(out) + out)
        self.n_in += len(data)
        self.n_out += len(out)
        return out

    def can(self, msg) -> None:
        out = self.emu.can_handle(msg) + self.emu.can_poll()
        self.wire.update(b"h" + msg.arbitration_id.to_bytes(2, "little") + bytes(msg.data))
        for m in out:
            self.wire.update(b"d" + m.arbitration_id.to_bytes(2, "little") + bytes(m.data))
        self.n_in += 1
        self.n_out += len(out)

    def camera(self) -> None:
        jpg = self.emu.snapshot_jpeg()
        self.jpeg.update(b"-" if jpg is None else jpg)
        self.jpegs += 1

    def digest(self) -> dict:
        emu = self.emu
        path = hashlib.sha256(repr([tuple(s) for s in emu.path]).encode()).hexdigest()
        ink = hashlib.sha256(emu.board.snapshot().tobytes()).hexdigest()
        frames = hashlib.sha256(b"".join(f.tobytes() for _, f in emu.frames)).hexdigest()
        ev = emu.events
        return {"wire": self.wire.hexdigest(), "path": path, "ink": ink, "record_frames": frames,
                "jpeg": self.jpeg.hexdigest(), "time_ms": round(emu.time_s * 1000), "path_samples": len(emu.path),
                "bytes_in": self.n_in, "bytes_out": self.n_out, "joint_deg": [repr(a) for a in emu.joint_deg()],
                "events": [ev.watchdog_trips, ev.estops, ev.brownouts, ev.overloads, ev.overheats, ev.setpoints,
                           ev.packets, [repr(t) for t in ev.torque_off_at]]}


# C901: one scripted host session in wire order; split up, the order the golden trace records would be harder to read
def serial_run(faults: str | None, seed: int) -> dict:  # noqa: C901
    emu = Emulator(PROFILE, mode="fast", seed=seed, faults=faults, record_frames=True)
    rec = _Recorder(emu)
    goal, moving, pos = _field("goal_position"), _field("moving"), _field("present_position")
    torque = _field("torque_enable")
    rec.serial(encode(Ping(0xFE)))
    rec.serial(encode(Write(200, BRIDGE_TABLE["watchdog_timeout"].address, (250).to_bytes(2, "little"))))
    for i in IDS:
        rec.serial(encode(Write(i, torque.address, b"\x01")))
    poll = encode(SyncRead(moving.address, moving.size, IDS))
    for k, t in enumerate(_square_path()):
        frame = encode(SyncWrite(goal.address, goal.size, {s: goal.encode(v) for s, v in zip(IDS, t, strict=True)}))
        if k % 17 == 5:  # split across chunks: the decoding path, not the one-frame fast path
            rec.serial(frame[:5])
            rec.serial(frame[5:])
        elif k % 23 == 7:  # two frames in one chunk, with garbage in front
            rec.serial(b"\xff\x00\xff\xff\xfd" + frame + encode(Read(1, pos.address, pos.size)))
        else:
            rec.serial(frame)
        if k % 10 == 0:
            rec.serial(encode(SyncRead(pos.address, pos.size, IDS)))
        if k % 40 == 0:
            rec.camera()
    for _ in range(60):  # wait_done
        rec.serial(poll)
    rec.serial(encode(Read(200, BRIDGE_TABLE["status_word"].address, 2)))
    rec.serial(encode(BulkRead(((1, moving.address, 1), (200, 180, 2), (3, pos.address, 4)))))
    for i in IDS:
        rec.serial(encode(Read(i, _field("hardware_error_status").address, 1)))
        rec.serial(encode(Read(i, _field("present_temperature").address, 1)))
    rec.serial(encode(Reboot(2)))
    rec.serial(encode(Write(2, torque.address, b"\x01")))
    rec.serial(encode(Write(200, BRIDGE_TABLE["estop"].address, b"\x01")))
    rec.serial(encode(Write(1, torque.address, b"\x01")))  # refused: e-stop latched
    rec.serial(encode(Write(200, BRIDGE_TABLE["estop"].address, b"\x00")))
    for i in IDS:
        rec.serial(encode(Write(i, torque.address, b"\x01")))
    emu.advance(0.5)  # the host goes quiet: the watchdog trips
    for _ in range(5):
        rec.serial(encode(Read(200, BRIDGE_TABLE["status_word"].address, 2)))
        rec.serial(poll)
    rec.camera()
    return rec.digest()


def can_run(faults: str | None, seed: int) -> dict:
    emu = Emulator(PROFILE, mode="fast", seed=seed, faults=faults, record_frames=True)
    rec = _Recorder(emu)
    for i in IDS:
        rec.can(cc.encode("REG_WRITE_REQ", {"ServoId": i, "Address": 64, "Size": 1, "Value": 1}))
    for k, (a, b, c) in enumerate(_square_path()):
        rec.can(cc.encode("SETPOINT", {"ShoulderGoal": a, "ElbowGoal": b, "PenGoal": c, "Seq": k % 256}))
        if k % 10 == 0:
            rec.can(cc.encode("REG_READ_REQ", {"ServoId": 1 + k % 3, "Address": 132, "Size": 4}))
        if k % 40 == 0:
            rec.camera()
    for _ in range(40):
        rec.can(cc.encode("REG_READ_REQ", {"ServoId": 2, "Address": 122, "Size": 1}))
        rec.can(cc.encode("REG_READ_REQ", {"ServoId": 200, "Address": 180, "Size": 2}))
    rec.can(cc.encode("PEN", {"PenGoal": _ticks(10, 10, 5.0)[2], "Seq": 7}))
    rec.can(cc.encode("REBOOT_REQ", {"ServoId": 1}))
    rec.can(cc.encode("ESTOP", {"Engage": 1}))
    rec.can(cc.encode("SETPOINT", {"ShoulderGoal": 2048, "ElbowGoal": 2048, "PenGoal": 2048, "Seq": 9}))
    rec.can(cc.encode("ESTOP", {"Engage": 0}))
    rec.can(cc.encode("HOST_HEARTBEAT", {"Counter": 1}))
    for i in IDS:
        rec.can(cc.encode("REG_READ_REQ", {"ServoId": i, "Address": 70, "Size": 1}))
    rec.camera()
    return rec.digest()


RUNS = {
    "serial": lambda: serial_run(None, 0),
    "serial_faults": lambda: serial_run(FAULTS, 7),
    "serial_wire_faults": lambda: serial_run(WIRE_FAULTS, 5),
    "can": lambda: can_run(None, 0),
    "can_faults": lambda: can_run(FAULTS + "," + WIRE_FAULTS, 11),
}


@pytest.mark.parametrize("run", sorted(RUNS))
def test_trace_matches_golden(run: str) -> None:
    golden = json.loads(GOLDEN.read_text())[run]
    got = RUNS[run]()
    diff = {k: (golden[k], got[k]) for k in golden if golden[k] != got[k]}
    assert not diff, f"{run}: behaviour changed in {sorted(diff)}: {diff}"


def test_trace_is_not_trivial() -> None:
    """The golden runs exercised what they claim: ink, faults, the watchdog, the e-stop, brownout."""
    g = json.loads(GOLDEN.read_text())
    ev = {k: v["events"] for k, v in g.items()}
    assert ev["serial"][0] >= 1 and ev["serial"][1] >= 1  # watchdog trip, e-stop
    assert ev["serial_faults"][2] == 1 and ev["serial_faults"][3] >= 1 and ev["serial_faults"][4] >= 1
    assert ev["can_faults"][2] == 1
    assert len({v["ink"] for v in g.values()}) == len(g)  # every run inked something different


if __name__ == "__main__":
    if sys.argv[1:] != ["--write"]:
        sys.exit("usage: python tests/test_hil_trace.py --write")
    GOLDEN.parent.mkdir(exist_ok=True)
    data = {name: fn() for name, fn in sorted(RUNS.items())}
    tmp = GOLDEN.with_suffix(".tmp")
    tmp.write_text(json.dumps(data, indent=1, sort_keys=True) + "\n")
    tmp.replace(GOLDEN)
    print(f"wrote {GOLDEN}")
