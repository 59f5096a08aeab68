"""Differential fuzzer: the C firmware (host build) against the Python device, byte for byte.

    python -m tools.fuzz_firmware --frames 1000000 [--seed 1] [--sanitize] [--can] [--storage]

Both devices get the same byte stream in the same random chunks, the same ticks and the same
measured values (set_internal). Times are whole milliseconds plus 0.25 ms, so the Python model's
`int(now_s * 1000)` and the firmware's millisecond tick agree. The stream mixes the project's protocol fuzzer corpus
(tools/fuzz_proto.py: random packets of every instruction, garbage, fake headers, truncated frames,
bit flips) with requests aimed at the real tables (field writes at and beyond their ranges, torque,
e-stop, renumbering, REG_WRITE/ACTION, reboots, factory resets, status_return_level, the watchdog).
After every chunk, tick and set_internal the replies, the hook calls and the whole state (ids,
tables, pending writes, internal flags, status word) must be identical. Prints
`frames=N divergences=D` and exits 1 at the first divergence with the seed and step that reproduce it.
--sanitize loads the ASan + UBSan build (run it under the sanitizer runtime: tests do; see docs/firmware.md).
One boundary is a float question in the Python model, not behaviour: a tick at exactly the watchdog
timeout after the last request; the fuzzer moves such a tick 1 ms later.
"""

from __future__ import annotations

import argparse
import random
import sys
import time

from firmware_proto import packet as P
from firmware_proto.control_table import BRIDGE_TABLE, DEFAULT_BRIDGE_ID, SERVO_TABLE
from firmware_proto.device import ControlTableDevice
from firmware_proto.firmware.cdevice import CFirmwareDevice
from firmware_proto.profile import load_profile
from tools.fuzz_proto import rand_garbage, rand_packet

_MEASURED = ("present_position", "present_velocity", "present_load", "moving", "moving_status",
             "hardware_error_status", "present_temperature", "present_input_voltage")
IDS = (1, 2, 3, 200)


def _value(r: random.Random, f, edges: tuple[int, ...] = ()) -> int:
    if f.choices:
        return r.choice((*f.choices, r.randrange(256)))
    edge = r.choice((f.min, f.max, f.min - 1, f.max + 1, r.randint(f.min, f.max), f.default, *edges))
    lo, hi = (-(2 ** (8 * f.size - 1)), 2 ** (8 * f.size - 1) - 1) if f.signed else (0, 2 ** (8 * f.size) - 1)
    return min(max(int(edge), lo), hi)


# C901: one branch per packet kind; the order of the random draws is the corpus, so a seed replays its cases
def aimed_packet(r: random.Random, ids: tuple[int, ...], limits: tuple[int, ...]) -> P.Packet:  # noqa: C901
    """A request at a real field of a real id (or a neighbour of one), most of them plausible; `limits`:
    the live position limits (goals and limits are also drawn at and beside them)."""
    i = r.choice((*ids, *ids, P.BROADCAST_ID, r.randrange(253)))
    t = SERVO_TABLE if i != 200 else None
    k = r.randrange(16)
    if t is None or k == 0:
        f = r.choice(BRIDGE_TABLE.fields if r.random() < 0.7 else SERVO_TABLE.fields)
    else:
        f = r.choice(t.fields)
    name = r.choice(("torque_enable", "goal_position", "id", "status_return_level", "min_position_limit",
                     "max_position_limit", "goal_velocity", "goal_pwm", "velocity_limit", "led", f.name))
    if name in SERVO_TABLE and i != 200:
        f = SERVO_TABLE[name]
    edges = tuple(v + e for v in limits for e in (-1, 0, 1)) if f.name.endswith("position_limit") or \
        f.name == "goal_position" else ()
    data = f.encode(_value(r, f, edges)) if not f.ascii else bytes(f.size)
    if k <= 6:
        return P.Write(i, f.address, data)
    if k == 7:
        return P.RegWrite(i, f.address, data)
    if k == 8:
        return P.Action(i)
    if k == 9:
        return P.Read(i, f.address, r.choice((f.size, r.randrange(8), 200 - f.address)))
    if k == 10:
        goal = SERVO_TABLE["goal_position"]
        edges = tuple(v + e for v in limits for e in (-1, 0, 1))
        return P.SyncWrite(goal.address, goal.size, {j: goal.encode(_value(r, goal, edges))
                                    for j in r.sample((1, 2, 3, 4), r.randrange(1, 4))})
    if k == 11:
        return P.Write(DEFAULT_BRIDGE_ID, BRIDGE_TABLE["estop"].address, bytes((r.choice((0, 1, 1, 2)),)))
    if k == 12:
        return r.choice((P.Reboot(i), P.FactoryReset(i, r.choice((1, 2, 0xFF, 3)))))
    if k == 13:
        return P.SyncRead(f.address, f.size, tuple(r.choice(ids) for _ in range(r.randrange(1, 5))))
    if k == 14:
        return P.BulkRead(tuple((r.choice(ids), f.address, f.size) for _ in range(r.randrange(1, 4))))
    return P.FastSyncRead(f.address, f.size, tuple(r.choice(ids) for _ in range(r.randrange(1, 5))))


def wire(r: random.Random, ids: tuple[int, ...], limits: tuple[int, ...]) -> tuple[bytes, int]:
    """A stretch of host bytes and the number of frames in it."""
    out = bytearray()
    n = r.randrange(1, 5)
    for _ in range(n):
        if r.random() < 0.15:
            out += rand_garbage(r)
        p = aimed_packet(r, ids, limits) if r.random() < 0.6 else rand_packet(r)
        if isinstance(p, P.FastSyncRead) and p.length > 4096:
            p = P.FastSyncRead(p.address, 4096, p.ids)  # device.py cannot frame a longer reply (raises)
        try:
            f = bytearray(P.encode(p))
        except P.PacketError:
            continue
        if r.random() < 0.05:
            for _ in range(r.randrange(1, 3)):
                bit = r.randrange(len(f) * 8)
                f[bit // 8] ^= 1 << (bit % 8)
        out += f
    return bytes(out), n


class Divergence(AssertionError):
    pass


def py_state(d: ControlTableDevice) -> dict:
    b = d.units[d.bridge_id]
    return {"units": {i: (u.role, bytes(u.mem), u.pending is not None) for i, u in d.units.items()},
            "watchdog": bool(b.internal.get("watchdog")), "limit_reject": bool(b.internal.get("limit_reject")),
            "status_word": int(d.get(d.bridge_id, "status_word")), "packets": d.packets_handled}


def c_state(c: CFirmwareDevice) -> dict:
    s = c.state()
    s.pop("last_rx_ms")
    return s


def _recorder(log: list):
    return {"on_goal": lambda i, t: log.append(("goal", i, t)), "on_torque": lambda i, e: log.append(("torque", i, e)),
            "on_estop": lambda e: log.append(("estop", e)), "on_reboot": lambda i: log.append(("reboot", i)),
            "on_write": lambda i, n, v: log.append(("write", i, n, v))}


class Pair:
    """The Python device and the C firmware side by side, fed the same input at the same times; every call
    raises Divergence when the replies, the hook calls or the state differ. The entry point for any corpus:

        pair = Pair()
        for chunk in corpus:
            pair.feed(chunk, t_ms)

    `storage=True` gives the firmware a storage image (its EEPROM record must change no reply)."""

    def __init__(self, profile=None, sanitize: bool = False, storage: bool = False) -> None:
        from firmware_proto.firmware.cdevice import new_storage

        profile = profile or load_profile()
        self.plog: list = []
        self.clog: list = []
        self.py = ControlTableDevice(profile, clock=lambda: 0.00025, **_recorder(self.plog))
        self.py.on_watchdog = lambda: self.plog.append(("watchdog",))
        self.c = CFirmwareDevice(profile, clock=lambda: 0.0, sanitize=sanitize, **_recorder(self.clog),
                                 storage=new_storage(profile) if storage else None)
        self.c.on_watchdog = lambda: self.clog.append(("watchdog",))
        self.where = ""

    def feed(self, chunk: bytes, t_ms: int, check: bool = True) -> bytes:
        """Host bytes at t_ms (both get t_ms + 0.25 ms: the firmware's whole ms is the Python model's floor);
        the replies are always compared, hooks and state too unless check=False (then call check())."""
        now = (t_ms + 0.25) / 1000
        a, b = self.py.feed(chunk, now_s=now), self.c.feed(chunk, now_s=now)
        if a != b:
            raise Divergence(f"{self.where}: reply to {chunk.hex(' ')}\n python {a.hex(' ')}\n c      {b.hex(' ')}")
        if check:
            self.check()
        return a

    def tick(self, t_ms: int, check: bool = True) -> None:
        self.py.tick((t_ms + 0.25) / 1000)
        self.c.tick((t_ms + 0.25) / 1000)
        if check:
            self.check()

    def set_internal(self, dev_id: int, name: str, value: int, check: bool = True) -> None:
        self.py.set_internal(dev_id, name, value)
        self.c.set_internal(dev_id, name, value)
        if check:
            self.check()

    def check(self) -> None:
        if self.plog != self.clog:
            raise Divergence(f"{self.where}: hook calls\n python {self.plog}\n c      {self.clog}")
        ps, cs = py_state(self.py), c_state(self.c)
        if ps != cs:
            raise Divergence(f"{self.where}: state\n python {ps}\n c      {cs}")
        self.plog.clear()
        self.clog.clear()


def run(seed: int, frames: int, sanitize: bool = False, profile=None, storage: bool = False) -> int:
    """Fuzz until `frames` frames were sent; return the number sent. Raises Divergence."""
    profile = profile or load_profile()
    r = random.Random(seed)
    sent = 0
    while sent < frames:
        pair = Pair(profile, sanitize=sanitize, storage=storage)
        py, c = pair.py, pair.c
        t = 0
        for step in range(r.randrange(20, 200)):
            t += r.choice((0, 1, 3, 10, 50, 200, 600))
            k = r.random()
            pair.where = f"seed={seed} step={step}"
            if k < 0.8:
                limits = tuple(int(py.get(i, n)) for i in py.servo_ids()
                               for n in ("min_position_limit", "max_position_limit"))
                data, n = wire(r, tuple(py.ids), limits)
                sent += n
                pos = 0
                while pos < len(data):
                    m = r.choice((1, 2, 7, 64, 1 << 12, r.randrange(1, 40)))
                    pair.feed(data[pos:pos + m], t, check=False)
                    pos += m
            elif k < 0.9:
                timeout = int(py.get(py.bridge_id, "watchdog_timeout"))
                if t - c.state()["last_rx_ms"] == timeout:
                    t += 1  # the float boundary (see the module docstring)
                pair.tick(t, check=False)
            else:
                i = r.choice(py.servo_ids())
                name = r.choice(_MEASURED)
                f = py.unit(i).table[name]
                v = r.choice((0, 1, min(2048, f.max), r.randint(max(f.min, -40000), min(f.max, 40000))))
                pair.set_internal(i, name, v, check=False)
            pair.check()  # hooks and state once per step, as the replies after every chunk
            if sent >= frames:
                break
    return sent


def can_frame(r: random.Random, py: ControlTableDevice):
    """A CAN frame a host (or a confused one) might send: our requests, other nodes, wrong lengths."""
    import can

    from firmware_proto import can_codec as cc

    name = r.choice(sorted(cc.HOST_MESSAGES) + ["STATUS", "SETPOINT", "SETPOINT", "REG_READ_REQ", "REG_WRITE_REQ"])
    node = r.choice((1, 1, 1, 1, 0, 2, 15))
    limits = [int(py.get(i, n)) for i in py.servo_ids() for n in ("min_position_limit", "max_position_limit")]

    def goal() -> int:
        g = r.choice(limits) + r.choice((-1, 0, 1)) if r.random() < 0.7 else r.randrange(4096)
        return min(max(g, 0), 4095)

    field = r.choice(SERVO_TABLE.fields)
    sid = r.choice((*py.ids, 0, 254, r.randrange(253)))
    sig = {"ESTOP": {"Engage": r.randrange(2)},
           "SETPOINT": {"ShoulderGoal": goal(), "ElbowGoal": goal(), "PenGoal": goal(), "Seq": r.randrange(256)},
           "PEN": {"PenGoal": goal(), "Seq": r.randrange(256)},
           "REG_READ_REQ": {"ServoId": sid, "Address": r.choice((field.address, r.randrange(4096))),
                            "Size": r.choice((field.size, 1, 4))},
           "REG_WRITE_REQ": {"ServoId": sid, "Address": r.choice((field.address, 64, 176, 178)),
                             "Size": r.choice((field.size, 1, 2, 4)),
                             "Value": r.choice((0, 1, 2, 500, r.randrange(2**32)))},
           "REBOOT_REQ": {"ServoId": sid}, "HOST_HEARTBEAT": {"Counter": r.randrange(256)},
           "STATUS": {k: 0 for k in ("ShoulderPos", "ElbowPos", "PenPos", "SeqEcho", "ShoulderMoving", "ElbowMoving",
                                     "PenMoving", "TorqueOn", "EstopActive")}}[name]
    msg = cc.encode(name, sig, node=node)
    data = bytes(msg.data)
    if r.random() < 0.1:
        data = data[:r.randrange(len(data))] if r.random() < 0.5 else data + b"\x00"
    if r.random() < 0.05:
        data = bytes(r.randrange(256) for _ in range(len(data)))
    if name in ("REG_READ_REQ", "REG_WRITE_REQ", "REBOOT_REQ") and data and data[0] in (253, 255):
        data = b"\x01" + data[1:]  # can_device.py raises on these ids (its encoder refuses them); C stays silent
    return can.Message(arbitration_id=msg.arbitration_id, is_extended_id=False, data=data, dlc=len(data))


def _frames(msgs) -> list[tuple[int, bytes]]:
    return [(m.arbitration_id, bytes(m.data)) for m in msgs]


# C901: one branch per kind of step (frame, poll, tick, measured value), drawn in corpus order (see above)
def run_can(seed: int, frames: int, sanitize: bool = False, profile=None) -> int:  # noqa: C901
    """The CAN side: same frames, polls, ticks and measured values into both; replies must match."""
    from firmware_proto.can_device import CanDeviceAdapter
    from firmware_proto.firmware.cdevice import CCanAdapter

    profile = profile or load_profile()
    r = random.Random(seed)
    sent = 0
    while sent < frames:
        now = [0]

        def py_clock(now=now) -> float:
            return (now[0] + 0.25) / 1000

        py = ControlTableDevice(profile, clock=py_clock)
        c = CFirmwareDevice(profile, clock=py_clock, sanitize=sanitize)
        pa, ca = CanDeviceAdapter(py, clock=py_clock), CCanAdapter(c)
        for step in range(r.randrange(20, 200)):
            now[0] += r.choice((0, 1, 7, 30, 99, 100, 101, 250, 700))
            where = f"can seed={seed} step={step}"
            k = r.random()
            if k < 0.7:
                m = can_frame(r, py)
                sent += 1
                a, b = _frames(pa.handle(m)), _frames(ca.handle(m))
                what = f"{m.arbitration_id:03X}#{bytes(m.data).hex()}"
            elif k < 0.85:
                nxt = ca.next_heartbeat_ms()
                if nxt is not None and now[0] - nxt in (0, 100):
                    now[0] += 1  # float boundaries of the Python adapter's heartbeat clock
                a, b = _frames(pa.poll(py_clock())), _frames(ca.poll(py_clock()))
                what = "poll"
            elif k < 0.92:
                if now[0] - c.state()["last_rx_ms"] == int(py.get(py.bridge_id, "watchdog_timeout")):
                    now[0] += 1
                py.tick()
                c.tick()
                a = b = []
                what = "tick"
            else:
                i = r.choice(py.servo_ids())
                name = r.choice(("hardware_error_status", "moving", "present_position"))
                v = r.choice((0, 0, 1, 4, 2048, 40000)) if name == "present_position" else r.choice((0, 0, 1, 4))
                py.set_internal(i, name, v)
                c.set_internal(i, name, v)
                a = b = []
                what = f"set {name}"
            if a != b:
                raise Divergence(f"{where}: {what}\n python {a}\n c      {b}")
            ps, cs = py_state(py), c_state(c)
            if ps != cs:
                raise Divergence(f"{where}: state after {what}\n python {ps}\n c      {cs}")
            if sent >= frames:
                break
    return sent


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=100_000, help="frames to send (default 100000)")
    ap.add_argument("--seed", type=int, default=None, help="seed (default: from the clock)")
    ap.add_argument("--sanitize", action="store_true", help="use the ASan + UBSan build")
    ap.add_argument("--can", action="store_true", help="fuzz the CAN side (DBC frames) instead of the serial side")
    ap.add_argument("--storage", action="store_true",
                    help="give the firmware a storage image (its EEPROM record must change no reply)")
    args = ap.parse_args(argv)
    if args.frames <= 0:
        print("error: --frames must be > 0", file=sys.stderr)
        return 2
    seed = args.seed if args.seed is not None else int(time.time())
    t0 = time.monotonic()
    print(f"fuzz_firmware: seed={seed} frames={args.frames}", flush=True)
    sent = 0
    try:
        while sent < args.frames:
            n = min(10_000, args.frames - sent)
            sent += (run_can(seed, n, sanitize=args.sanitize) if args.can
                     else run(seed, n, sanitize=args.sanitize, storage=args.storage))
            seed += 1
            print(f"  {sent} frames, {time.monotonic() - t0:.0f} s", flush=True)
    except Divergence as e:
        print(f"DIVERGENCE {e}", flush=True)
        print(f"frames={sent} divergences=1")
        return 1
    print(f"frames={sent} divergences=0 ({time.monotonic() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
