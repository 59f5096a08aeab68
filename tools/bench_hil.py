"""Fast-mode speed of the HIL emulator: simulated seconds per wall second while writing a digit.

    python -m tools.bench_hil [--digit 3] [--repeat 3] [--speed 80]

The host side is what cal-runtime does, in-process and without a pty: the runtime's Planner turns a
fixed, human-like trajectory of the digit into pen moves and Cartesian-straight segments (IK'd,
10 ms setpoints); each setpoint is one SYNC WRITE packet through `Emulator.feed` (the device's own
decoder, checks and hooks, the fast-mode clock, physics, ink), and after each motion the host polls
the servos' `moving` flags until they clear, as `runtime.arm.Arm.wait_done` does. Setpoint packets
are encoded before the clock starts, so the number is the emulator's cost, not the host's.

Prints a few lines of detail and, last, `realtime_factor=X` (the best of --repeat runs: the least
disturbed by other work on the machine; the median is printed too).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

import numpy as np

from firmware_proto.control_table import SERVO_TABLE
from firmware_proto.packet import SyncRead, SyncWrite, encode
from firmware_proto.profile import load_profile
from hil_sim.emulator import Emulator
from hil_sim.host import PacketHost
from runtime import kinematics as K
from runtime.planner import Planner

# Hand-written trajectories in the paper frame (x, y, z): first point places the brush, z < 4 inks.
DIGITS = {
    1: [(12, 8, 5), (15, 5, 2), (15, 23, 2)],
    3: [(9, 6, 5), (15, 4, 2), (20, 8, 2), (14, 13, 1.5), (21, 18, 2), (15, 24, 2), (8, 21, 2.5)],
    4: [(17, 4, 5), (8, 17, 2), (21, 17, 2), (17, 10, 5), (17, 24, 2)],
    7: [(7, 5, 5), (21, 5, 2), (12, 24, 2)],
}


def write_digit(digit: int, speed_mm_s: float, seed: int = 0) -> dict:
    prof = load_profile()
    emu = Emulator(prof, mode="fast", seed=seed)
    host = PacketHost(emu)
    host.torque(True)
    geom = K.ArmGeometry.from_profile(prof)
    planner = Planner(geom, prof.box, speed_mm_s=speed_mm_s)
    traj = np.array(DIGITS[digit], dtype=np.float64)
    goal = SERVO_TABLE["goal_position"]
    moving = SERVO_TABLE["moving"]
    poll = encode(SyncRead(moving.address, moving.size, (1, 2, 3)))

    joints = np.array(emu.joint_deg())
    motions = []
    prev = None
    for i, q in enumerate(traj):
        ms = planner.step(prev, q, i, joints, None if prev is None else prev)
        motions += ms
        joints = ms[-1].joints_deg[-1]
        prev = q
    frames = [[encode(SyncWrite(goal.address, goal.size, {s: goal.encode(int(t)) for s, t in zip((1, 2, 3), row,
                                                                                                strict=True)}))
               for row in m.ticks] for m in motions]
    n_setpoints = sum(len(f) for f in frames)

    sim0, wall0 = emu.time_s, time.perf_counter()
    polls = 0
    for fs in frames:
        for fr in fs:
            emu.feed(fr)
        for _ in range(200):  # wait_done: poll moving until every servo is still
            polls += 1
            st = host._decoder.feed(emu.feed(poll))
            if len(st) == 3 and not any(s.data[0] for s in st):
                break
    wall = time.perf_counter() - wall0
    sim = emu.time_s - sim0
    ink = float(emu.board.paper28().sum())
    return {"sim_s": sim, "wall_s": wall, "factor": sim / wall, "setpoints": n_setpoints, "polls": polls,
            "ink_px": ink, "motions": len(motions)}


def physics_only(seconds: float = 3.0) -> float:
    """Sim s per wall s of the bare physics + ink with the arm swinging and the pen down (no protocol)."""
    emu = Emulator(load_profile(), mode="fast")
    arm = emu.arm
    arm.torque_on = [True, True, True]
    arm.goal_deg = [60.0, 80.0, 20.0]
    emu.advance(0.5)
    t0 = time.perf_counter()
    n = int(seconds / 0.01)
    for k in range(n):
        arm.goal_deg[0] = 60.0 + 15.0 * np.sin(k * 0.02)
        arm.goal_deg[1] = 80.0 + 15.0 * np.cos(k * 0.03)
        emu.advance(0.01)
    return seconds / (time.perf_counter() - t0)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tools.bench_hil", description=__doc__.split("\n\n")[0])
    ap.add_argument("--digit", type=int, default=3, choices=sorted(DIGITS))
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--speed", type=float, default=80.0, help="planner tip speed, mm/s (runtime default 80)")
    args = ap.parse_args(argv)
    if args.repeat < 1:
        print("error: --repeat must be at least 1", file=sys.stderr)
        return 2
    runs = [write_digit(args.digit, args.speed) for _ in range(args.repeat)]
    r = runs[0]
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"digit {args.digit}: {r['motions']} motions, {r['setpoints']} setpoints, {r['polls']} moving polls, "
          f"{r['sim_s']:.2f} s simulated, ink {r['ink_px']:.1f} paper px")
    print("wall s per run: " + ", ".join(f"{x['wall_s']:.3f}" for x in runs))
    factors = [x["factor"] for x in runs]
    print(f"realtime factor median {statistics.median(factors):.1f}, best {max(factors):.1f} "
          f"(load average {load:.2f} on {os.cpu_count()} cores)")
    print(f"physics+ink only (no protocol): {physics_only():.1f}x")
    print(f"realtime_factor={max(factors):.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
