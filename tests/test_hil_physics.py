"""HIL physics and ink, in-process through the device protocol (hil_sim.host.PacketHost -> Emulator.feed).

What is measured, and the tolerance stated with it:
- the servo step response against an independent 1-DOF model of the profile's servo (PD torque
  clipped to stall torque and to the torque-speed line, deadband, Coulomb gear friction) with the
  inertia the arm presents: 10-90 % rise time within 15 %, overshoot within 4 percentage points
  (the arm adds backlash and the other links' coupling, the model does not);
- a slowly commanded square: the inked tip path stays within 1.0 mm of the square (hobby-servo
  deadband + backlash allow ~0.4 deg per joint, i.e. up to ~1.6 mm at the tip), median within 0.5 mm,
  and every ink pixel lies within half the widest stroke + 1.0 mm of the square;
- the same square commanded fast: the corners round measurably (the tip passes >= 1 mm from the
  commanded corner by >= 1.2 mm on average, at least 2.5x the slow run's corner error).
"""

from __future__ import annotations

import numpy as np
import pytest

from firmware_proto.profile import load_profile
from hil_sim.emulator import Emulator
from hil_sim.host import PacketHost
from tools.bench_hil import (
    INK_Z,
    SQUARE,
    corner_error,
    dist_to_square,
    draw_square,
    inked_path,
    measure_step,
    paper_ticks,
)

PROFILE = load_profile()
BOX = PROFILE.box


@pytest.mark.parametrize("joint_index", [0, 1])
def test_step_response_matches_servo_model(joint_index: int) -> None:
    m = measure_step(joint_index, 30.0)
    # the fast-mode clock: the goal write is one setpoint (10 ms of motion, run when the next request
    # arrives) and every read is a 1 ms tick, so sample k is at 11 + k ms after the step
    assert m["ticks_elapsed"] == 10 + m["samples"] + 1
    assert m["first_sample_frac"] < 0.1  # the 10 % crossing was sampled
    assert abs(m["rise_ms"] - m["rise_model_ms"]) <= 0.15 * m["rise_model_ms"], m
    assert abs(m["overshoot_pct"] - m["overshoot_model_pct"]) <= 4.0, m
    # and the model is the profile's: a speed-limited 30 deg move cannot rise faster than the no-load speed
    assert m["rise_ms"] >= 0.8 * 30.0 / PROFILE.joints[joint_index].servo.speed_dps * 1000 * 0.95
    assert abs(m["final_error_deg"]) < PROFILE.joints[joint_index].servo.deadband_deg + 0.5


@pytest.fixture(scope="module")
def slow_square() -> Emulator:
    return draw_square(10.0)


def test_slow_square_inks_within_tolerance(slow_square: Emulator) -> None:
    path = inked_path(slow_square)
    assert len(path) > 500
    d = dist_to_square(path)
    assert d.max() <= 1.0 and np.median(d) <= 0.5, (d.max(), np.median(d))
    # the ink itself: every inked raster pixel is within half a stroke + 1 mm of the square
    board = slow_square.board
    cov = board.coverage()
    rows, cols = np.nonzero(cov > 0.5)
    xs, ys = board.px_to_mm(cols + 0.5, rows + 0.5)
    # the brush is as wide as it was pressed: lowering it fast dips below INK_Z for a moment
    z_min = min(s.z for s in slow_square.path if s.z < PROFILE.pen.contact_z)
    half_width_mm = PROFILE.pen.width_px(z_min) * BOX.mm_per_unit / 2
    assert dist_to_square(np.column_stack([xs, ys])).max() <= half_width_mm + 1.0
    # and the whole square is inked: every commanded point has ink under it
    for (xa, ya), (xb, yb) in zip(SQUARE, SQUARE[1:], strict=False):
        for u in np.linspace(0, 1, 17):
            c, r = board.mm_to_px(*BOX.paper_to_board(xa + (xb - xa) * u, ya + (yb - ya) * u))
            assert cov[int(r), int(c)] > 0.5


def test_fast_square_rounds_its_corners(slow_square: Emulator) -> None:
    fast = draw_square(200.0)
    slow_err = corner_error(inked_path(slow_square))
    fast_err = corner_error(inked_path(fast))
    assert fast_err >= 1.2 and fast_err >= 2.5 * slow_err, (slow_err, fast_err)


def test_pen_above_contact_leaves_no_ink() -> None:
    emu = Emulator(PROFILE)
    host = PacketHost(emu)
    host.torque(True)
    z_air = PROFILE.pen.contact_z + 0.3  # just above contact: the brush hovers
    for x in np.linspace(6, 22, 80):
        host.setpoint(paper_ticks(x, 14.0, z_air))
    assert host.wait_idle()
    assert emu.board.coverage().max() == 0.0 and emu.board.inked_samples == 0


def test_runs_are_deterministic_for_a_seed() -> None:
    def run(seed: int) -> tuple[np.ndarray, bytes]:
        emu = Emulator(PROFILE, seed=seed)
        host = PacketHost(emu)
        host.torque(True)
        for x in np.linspace(8, 20, 40):
            host.setpoint(paper_ticks(x, 10.0 + 0.3 * x, INK_Z))
        host.wait_idle()
        return emu.board.snapshot(), emu.snapshot_jpeg()

    a_ink, a_jpg = run(5)
    b_ink, b_jpg = run(5)
    c_ink, c_jpg = run(6)
    assert np.array_equal(a_ink, b_ink) and a_jpg == b_jpg
    assert a_ink.sum() > 0
    assert np.array_equal(a_ink, c_ink)  # the physics has no randomness
    assert a_jpg != c_jpg  # camera noise follows the seed


@pytest.mark.parametrize("err_deg, w_dps", [(12.0, 0.0), (-30.0, 200.0), (4.0, -150.0), (0.05, 0.0)])
def test_arm_loop_applies_the_readable_servo_law(err_deg: float, w_dps: float) -> None:
    """The torque the arm's inlined loop applies in one step is `servo_torque` of that step's error and speed."""
    import math

    from hil_sim.arm import ArmPhysics
    from hil_sim.servo_model import ServoGains, servo_torque

    arm = ArmPhysics(PROFILE)
    arm.upper.angular_velocity = math.radians(w_dps)
    a1 = arm.upper.angle
    arm.goal_deg[0] = math.degrees(a1 + math.radians(err_deg))
    arm.torque_on[0] = True
    g = ServoGains.of(PROFILE.shoulder)
    want = servo_torque(math.radians(arm.goal_deg[0]) - a1, math.radians(w_dps), g)
    arm.step(1)
    assert arm.load[0] * g.stall == pytest.approx(want, rel=1e-12, abs=1e-15)
    assert (want == 0.0) == (abs(err_deg) < PROFILE.shoulder.servo.deadband_deg / 2)
