"""Fast-mode speed of the HIL emulator: simulated seconds per wall second while writing a digit.

    python -m tools.bench_hil [--digit 3] [--repeat 7] [--speed 80]

The host side is what cal-runtime does, in-process and without a pty: the runtime's Planner turns a
fixed, human-like trajectory of the digit into pen moves and Cartesian-straight segments (IK'd,
10 ms setpoints); each setpoint is one SYNC WRITE packet through `Emulator.feed` (the device's own
decoder, checks and hooks, the fast-mode clock, physics, ink), and after each motion the host polls
the servos' `moving` flags until they clear, as `runtime.arm.Arm.wait_done` does. Setpoint packets
are encoded before the clock starts, so the number is the emulator's cost, not the host's.

`protocol path only` is the emulator's own cost per setpoint with the physics stubbed out, for whole
frames and after the host once delivered a frame in two chunks (the ratio shows that the one-frame fast
path survives a split).

Prints a few lines of detail and, last, `realtime_factor=X` (wall clock, the best of --repeat runs: the
least disturbed by other work on the machine; the median is printed too). The same runs are also timed in
CPU time of the emulator's thread (`time.thread_time`), which other processes on a busy machine do not
inflate: that factor is what one free core gives.
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import time

import numpy as np

from firmware_proto.control_table import SERVO_TABLE, deg_to_ticks, ticks_to_deg
from firmware_proto.packet import SyncRead, SyncWrite, encode
from firmware_proto.profile import load_profile
from hil_sim.arm import ArmPhysics, MechParams
from hil_sim.emulator import Emulator
from hil_sim.host import PacketHost
from hil_sim.servo_model import rise_and_overshoot, step_response
from runtime import kinematics as K
from runtime.planner import Planner
from tools.machine import print_machine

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

    sim0, wall0, cpu0 = emu.time_s, time.perf_counter(), time.thread_time()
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
    cpu = time.thread_time() - cpu0
    sim = emu.time_s - sim0
    ink = float(emu.board.paper28().sum())
    return {"sim_s": sim, "wall_s": wall, "factor": sim / wall, "cpu_factor": sim / cpu, "setpoints": n_setpoints,
            "polls": polls, "ink_px": ink, "motions": len(motions)}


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


def protocol_path(split_first: bool, n: int = 1000, repeat: int = 5) -> float:
    """CPU us per setpoint of the emulator's own path (framing, clock rule, firmware, bookkeeping) with the
    physics step stubbed out; `split_first` feeds one frame in two chunks first, as a pty may deliver it."""
    emu = Emulator(load_profile(), mode="fast")
    PacketHost(emu).torque(True)
    arm = emu.arm

    def no_physics(k: int, on_tip=None, on_lift=None) -> None:
        arm.steps += k

    arm.step = no_physics
    goal = SERVO_TABLE["goal_position"]
    frames = [encode(SyncWrite(goal.address, goal.size, {s: goal.encode(2048 + k % 50) for s in (1, 2, 3)}))
              for k in range(n)]
    if split_first:
        emu.feed(frames[0][:5])
        emu.feed(frames[0][5:])
    best = math.inf
    for _ in range(repeat):
        t0 = time.thread_time()
        for f in frames:
            emu.feed(f)
        best = min(best, time.thread_time() - t0)
    return best / n * 1e6


# ---- measurements shared with tests/test_hil_physics.py (and printed by --report) ----------------
PROFILE = load_profile()
GEOM = K.ArmGeometry.from_profile(PROFILE)
SQUARE = [(6.0, 6.0), (22.0, 6.0), (22.0, 22.0), (6.0, 22.0), (6.0, 6.0)]  # paper units, closed
INK_Z = 2.0


def measure_step(joint_index: int, step_deg: float, samples: int = 400) -> dict:
    """A goal step through the protocol, sampled every request, against the 1-DOF servo model."""
    emu = Emulator(PROFILE)
    host = PacketHost(emu)
    host.torque(True)
    host.wait_idle()
    sid = PROFILE.joints[joint_index].id
    start = ticks_to_deg(int(host.read_field(sid, "present_position")))
    t0 = int(host.read_field(sid, "realtime_tick"))
    host.write_field(sid, "goal_position", deg_to_ticks(start + step_deg))
    trace = np.array([ticks_to_deg(int(host.read_field(sid, "present_position"))) - start for _ in range(samples)])
    t1 = int(host.read_field(sid, "realtime_tick"))
    inertia = ArmPhysics(PROFILE).joint_inertia(joint_index)  # a fresh arm is at the same (home) pose
    ref = step_response(PROFILE.joints[joint_index], inertia, MechParams().gear_friction_nm[joint_index], step_deg)
    rise, over = rise_and_overshoot(trace, step_deg)
    rise_ref, over_ref = rise_and_overshoot(ref[10:], step_deg)  # ref[i] is at i + 1 ms; sample k at 11 + k
    return {"joint": PROFILE.joints[joint_index].name, "step_deg": step_deg, "samples": samples,
            "ticks_elapsed": t1 - t0, "first_sample_frac": float(trace[0] / step_deg),
            "rise_ms": rise, "rise_model_ms": rise_ref, "overshoot_pct": over, "overshoot_model_pct": over_ref,
            "final_error_deg": float(trace[-1] - step_deg)}


def paper_ticks(x: float, y: float, z: float) -> tuple[int, int, int]:
    """Paper point + brush height -> servo ticks (the runtime's IK)."""
    return tuple(int(t) for t in K.deg_to_ticks(K.paper_to_joints(GEOM, PROFILE.box, x, y, z).reshape(3)))


def draw_square(speed_mm_s: float) -> Emulator:
    """Command the square as 10 ms setpoints along straight lines at speed_mm_s (abrupt corners)."""
    emu = Emulator(PROFILE)
    host = PacketHost(emu)
    host.torque(True)
    for _ in range(60):
        host.setpoint(paper_ticks(*SQUARE[0], 5.0))
    host.wait_idle()
    for _ in range(20):
        host.setpoint(paper_ticks(*SQUARE[0], INK_Z))
    host.wait_idle()
    for (xa, ya), (xb, yb) in zip(SQUARE, SQUARE[1:], strict=False):
        n = max(1, round(math.hypot(xb - xa, yb - ya) * PROFILE.box.mm_per_unit / speed_mm_s / 0.01))
        for k in range(1, n + 1):
            u = k / n
            host.setpoint(paper_ticks(xa + (xb - xa) * u, ya + (yb - ya) * u, INK_Z))
    host.wait_idle()
    for _ in range(20):
        host.setpoint(paper_ticks(*SQUARE[-1], 5.0))
    host.wait_idle()
    return emu


def dist_to_square(pts: np.ndarray) -> np.ndarray:
    corners = np.array([PROFILE.box.paper_to_board(*c) for c in SQUARE])
    d = np.full(len(pts), np.inf)
    for a, b in zip(corners, corners[1:], strict=False):
        ab = b - a
        t = np.clip(((pts - a) @ ab) / (ab @ ab), 0.0, 1.0)
        d = np.minimum(d, np.linalg.norm(pts - (a + t[:, None] * ab), axis=1))
    return d


def inked_path(emu: Emulator) -> np.ndarray:
    return np.array([(s.x_mm, s.y_mm) for s in emu.path if s.z < PROFILE.pen.contact_z])


def corner_error(path: np.ndarray) -> float:
    """Mean distance (mm) from the three inner commanded corners to the tip path (as a polyline, so the
    10 ms sampling of a fast path does not inflate it)."""
    a, b = path[:-1], path[1:]
    ab = b - a
    den = np.maximum((ab * ab).sum(axis=1), 1e-12)
    out = []
    for c in (np.array(PROFILE.box.paper_to_board(*q)) for q in SQUARE[1:4]):
        t = np.clip(((c - a) * ab).sum(axis=1) / den, 0.0, 1.0)
        out.append(np.linalg.norm(a + t[:, None] * ab - c, axis=1).min())
    return float(np.mean(out))


def report() -> None:
    """The physics numbers quoted in docs/hil.md."""
    for j in (0, 1):
        m = measure_step(j, 30.0)
        print(f"step 30 deg {m['joint']}: rise 10-90 % {m['rise_ms']:.0f} ms (model {m['rise_model_ms']:.0f}), "
              f"overshoot {m['overshoot_pct']:.2f} % (model {m['overshoot_model_pct']:.2f}), "
              f"final error {m['final_error_deg']:+.2f} deg")
    slow, fast = draw_square(10.0), draw_square(200.0)
    d = dist_to_square(inked_path(slow))
    print(f"square at 10 mm/s: inked tip path within {d.max():.2f} mm of the square (median {np.median(d):.2f})")
    print(f"corner error: {corner_error(inked_path(slow)):.2f} mm at 10 mm/s, "
          f"{corner_error(inked_path(fast)):.2f} mm at 200 mm/s")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tools.bench_hil", description=__doc__.split("\n\n")[0])
    ap.add_argument("--digit", type=int, default=3, choices=sorted(DIGITS))
    ap.add_argument("--repeat", type=int, default=7, help="runs of the digit (each ~0.05 s); the best is reported")
    ap.add_argument("--speed", type=float, default=80.0, help="planner tip speed, mm/s (runtime default 80)")
    ap.add_argument("--report", action="store_true", help="also print the step-response and square numbers")
    args = ap.parse_args(argv)
    if args.repeat < 1:
        print("error: --repeat must be at least 1", file=sys.stderr)
        return 2
    print_machine()
    runs = [write_digit(args.digit, args.speed) for _ in range(args.repeat)]
    r = runs[0]
    print(f"digit {args.digit}: {r['motions']} motions, {r['setpoints']} setpoints, {r['polls']} moving polls, "
          f"{r['sim_s']:.2f} s simulated, ink {r['ink_px']:.1f} paper px")
    print("wall s per run: " + ", ".join(f"{x['wall_s']:.3f}" for x in runs))
    factors = [x["factor"] for x in runs]
    print(f"realtime factor median {statistics.median(factors):.1f}, best {max(factors):.1f}")
    cpu = [x["cpu_factor"] for x in runs]
    print(f"simulated s per CPU s of this thread (what an idle core would give): median {statistics.median(cpu):.1f}, "
          f"best {max(cpu):.1f}")
    print(f"per setpoint: {1e6 * statistics.median(x['wall_s'] for x in runs) / r['setpoints']:.0f} us wall, "
          f"{1e6 * r['sim_s'] / statistics.median(cpu) / r['setpoints']:.0f} us CPU (median runs)")
    print(f"physics+ink only (no protocol): {physics_only():.1f}x")
    whole, split = protocol_path(False), protocol_path(True)
    print(f"protocol path only (no physics): {whole:.0f} us CPU per setpoint; after one split chunk {split:.0f} us "
          f"(ratio {split / whole:.2f})")
    if args.report:
        report()
    print_machine("machine after")
    print(f"cpu_factor={max(cpu):.1f}")
    print(f"realtime_factor={max(factors):.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
