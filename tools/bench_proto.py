"""Benchmark firmware_proto against dynamixel-sdk's own packet handler, in the same run.

    python tools/bench_proto.py [--seconds 2] [--rounds 3]

1. codec: encode a setpoint (SYNC WRITE of goal position to ids 1, 2, 3) + decode a status packet
   (4-byte read reply). dynamixel-sdk does the same with syncWriteTxOnly / rxPacket on an in-memory
   port, so no I/O is timed on either side. Timed in CPU time of this thread (`time.thread_time`),
   in blocks of 50 calls that alternate ours/theirs, so other processes on a shared machine and load
   drift between phases hit both sides alike.
2. round trips over a pty opened at 1 Mbaud: one setpoint SYNC WRITE + one SYNC READ of the three
   present positions, answered by ControlTableDevice in a separate process (so neither client shares
   a GIL with the device). Ours: SerialLink; theirs: GroupSyncWrite + GroupSyncRead. Wall clock (what
   a host gets), in 4 x --rounds short phases alternating ours/theirs; the client's own CPU time per
   round trip is printed beside it (the sdk polls the port, ours waits in select).
Medians are compared. A pty does not pace bytes, so the 1 Mbaud wire bound of the same exchange is
printed beside the measured rate.
Last line: ratio_vs_sdk=X, the geometric mean of the codec and round-trip ratios (higher is better).
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time
from collections.abc import Callable

from firmware_proto import packet as P
from firmware_proto.control_table import SERVO_TABLE
from firmware_proto.stream import StreamDecoder
from tools.machine import print_machine

SETPOINT = (2100, 2200, 2500)
GOAL, PRESENT = SERVO_TABLE["goal_position"].address, SERVO_TABLE["present_position"].address
BAUD = 1_000_000
FAILED = {"ours": 0, "sdk": 0}  # round trips that timed out (counted in the rate as done; printed)


class MemPort:
    """Enough of dynamixel-sdk's PortHandler for its packet handler to encode into / decode from memory."""

    def __init__(self) -> None:
        self.is_using = False
        self.rx = b""
        self.pos = 0
        self.baudrate = BAUD

    def clearPort(self) -> None:  # noqa: N802 - dynamixel-sdk's names
        pass

    def writePort(self, packet: list[int]) -> int:  # noqa: N802
        return len(packet)

    def readPort(self, n: int) -> list[int] | bytes:  # noqa: N802
        out = self.rx[self.pos:self.pos + n]
        self.pos += len(out)
        return out

    def isPacketTimeout(self) -> bool:  # noqa: N802
        return False

    def setPacketTimeout(self, n: int) -> None:  # noqa: N802
        pass


def rate(fn: Callable[[], None], seconds: float) -> tuple[float, float]:
    """(calls per wall second, CPU seconds of this thread per call) over `seconds` of wall clock."""
    n = 0
    t0, c0 = time.perf_counter(), time.thread_time()
    end = t0 + seconds
    while True:
        for _ in range(50):
            fn()
        n += 50
        t = time.perf_counter()
        if t >= end:
            return n / (t - t0), (time.thread_time() - c0) / n


def cpu_per_call(fns: tuple[Callable[[], None], ...], seconds: float) -> list[float]:
    """CPU seconds per call of each function, timed in alternating blocks of 50 calls for `seconds` in all."""
    total = [0.0] * len(fns)
    n = 0
    end = time.perf_counter() + seconds
    while time.perf_counter() < end:
        for k, fn in enumerate(fns):
            c = time.thread_time()
            for _ in range(50):
                fn()
            total[k] += time.thread_time() - c
        n += 50
    return [t / n for t in total]


def codec_ours() -> Callable[[], None]:
    status = P.encode(P.Status(1, 0, (2048).to_bytes(4, "little")))
    dec = StreamDecoder()
    goal = SETPOINT

    def step() -> None:
        P.encode(P.SyncWrite(GOAL, 4, {1: goal[0].to_bytes(4, "little"), 2: goal[1].to_bytes(4, "little"),
                                      3: goal[2].to_bytes(4, "little")}))
        (pkt,) = dec.feed(status)
        assert pkt.data

    return step


def codec_sdk() -> Callable[[], None]:
    from dynamixel_sdk import COMM_SUCCESS, PacketHandler

    ph = PacketHandler(2.0)
    port = MemPort()
    status = P.encode(P.Status(1, 0, (2048).to_bytes(4, "little")))
    port.rx = status

    def step() -> None:
        param = []
        for i, g in zip((1, 2, 3), SETPOINT, strict=True):
            param += [i, *g.to_bytes(4, "little")]
        ph.syncWriteTxOnly(port, GOAL, 4, param, len(param))
        port.pos = 0
        pkt, res = ph.rxPacket(port, False)
        assert res == COMM_SUCCESS and pkt

    return step


def rt_ours(port_path: str) -> tuple[Callable[[], None], Callable[[], None]]:
    from firmware_proto.link import LinkError, open_link

    link = open_link("serial", port_path, baudrate=BAUD, timeout_s=0.5)

    def step() -> None:
        link.send_setpoint(*SETPOINT)
        try:
            link.sync_read(PRESENT, 4, (1, 2, 3))
        except LinkError:
            FAILED["ours"] += 1

    return step, link.close


def rt_sdk(port_path: str) -> tuple[Callable[[], None], Callable[[], None]]:
    import dynamixel_sdk.port_handler as sdk_port
    from dynamixel_sdk import COMM_SUCCESS, GroupSyncRead, GroupSyncWrite, PacketHandler, PortHandler

    # The sdk's reply timeout is 2 x a 16 ms USB latency timer; on a loaded shared machine the device
    # process can miss it, so give it the same 0.5 s our link gets (a timed-out exchange is still counted).
    sdk_port.LATENCY_TIMER = 250
    port = PortHandler(port_path)
    if not (port.openPort() and port.setBaudRate(BAUD)):
        raise RuntimeError(f"dynamixel-sdk could not open {port_path}")
    ph = PacketHandler(2.0)
    sw = GroupSyncWrite(port, ph, GOAL, 4)
    sr = GroupSyncRead(port, ph, PRESENT, 4)
    for i, g in zip((1, 2, 3), SETPOINT, strict=True):
        sw.addParam(i, list(g.to_bytes(4, "little")))
        sr.addParam(i)

    def step() -> None:
        if sw.txPacket() != COMM_SUCCESS or sr.txRxPacket() != COMM_SUCCESS:
            FAILED["sdk"] += 1

    return step, port.closePort


def wire_bound_rt_per_s() -> float:
    """Round trips/s the bytes of one exchange allow at 1 Mbaud (10 bits per byte), ignoring latency."""
    sw = P.encode(P.SyncWrite(GOAL, 4, {i: bytes(4) for i in (1, 2, 3)}))
    sr = P.encode(P.SyncRead(PRESENT, 4, (1, 2, 3)))
    replies = 3 * len(P.encode(P.Status(1, 0, bytes(4))))
    return BAUD / 10 / (len(sw) + len(sr) + replies)


def serve() -> int:
    """Child mode: serve ControlTableDevice on a pty, print its path, run until stdin closes."""
    from firmware_proto.device import ControlTableDevice
    from firmware_proto.profile import load_profile
    from firmware_proto.pty_serve import PtyServer

    dev = ControlTableDevice(load_profile())
    with PtyServer(dev.feed) as srv:
        print(srv.port, flush=True)
        sys.stdin.read()
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=2.0, help="seconds per timed phase (default 2)")
    ap.add_argument("--rounds", type=int, default=3, help="alternating ours/sdk rounds (default 3)")
    ap.add_argument("--serve", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.serve:
        return serve()
    if args.seconds <= 0 or args.rounds < 1:
        print("error: --seconds must be > 0 and --rounds >= 1", file=sys.stderr)
        return 2
    try:
        import dynamixel_sdk  # noqa: F401
    except ImportError:
        print("error: dynamixel-sdk is not installed; pip install dynamixel-sdk (a dev dependency)", file=sys.stderr)
        return 2

    print_machine()
    ours_c, sdk_c = [], []
    f_ours, f_sdk = codec_ours(), codec_sdk()
    for _ in range(args.rounds):
        o, t = cpu_per_call((f_ours, f_sdk), args.seconds)
        ours_c.append(1 / o)
        sdk_c.append(1 / t)
    oc, sc = statistics.median(ours_c), statistics.median(sdk_c)
    print(f"codec  encode+decode per CPU s: ours {oc:,.0f}  dynamixel-sdk {sc:,.0f}  ratio {oc / sc:.2f}")

    child = subprocess.Popen([sys.executable, os.path.abspath(__file__), "--serve"], stdin=subprocess.PIPE,
                             stdout=subprocess.PIPE, text=True)
    phase = args.seconds / 4
    try:
        port_path = child.stdout.readline().strip()
        if not port_path:
            print("error: the pty device process did not start", file=sys.stderr)
            return 1
        ours_r, sdk_r, ours_cpu, sdk_cpu = [], [], [], []
        step_o, close_o = rt_ours(port_path)
        try:
            for _ in range(4 * args.rounds):  # alternate so machine-load drift hits both sides alike
                r, c = rate(step_o, phase)
                ours_r.append(r)
                ours_cpu.append(c)
                close_o()
                step_s, close_s = rt_sdk(port_path)
                r, c = rate(step_s, phase)
                sdk_r.append(r)
                sdk_cpu.append(c)
                close_s()
                step_o, close_o = rt_ours(port_path)
        finally:
            close_o()
    finally:
        child.stdin.close()
        try:
            child.wait(timeout=5)
        except subprocess.TimeoutExpired:
            child.kill()
    orr, srr = statistics.median(ours_r), statistics.median(sdk_r)
    print(f"pty    setpoint round trips/s:  ours {orr:,.0f}  dynamixel-sdk {srr:,.0f}  ratio {orr / srr:.2f}  "
          f"(client CPU per round trip: ours {statistics.median(ours_cpu) * 1e6:.0f} us, "
          f"sdk {statistics.median(sdk_cpu) * 1e6:.0f} us; 1 Mbaud wire bound {wire_bound_rt_per_s():,.0f}/s; "
          f"a pty is not paced; failed exchanges ours {FAILED['ours']}, sdk {FAILED['sdk']})")
    ratio = ((oc / sc) * (orr / srr)) ** 0.5
    print_machine("machine after")
    print(f"ratio_vs_sdk={ratio:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
