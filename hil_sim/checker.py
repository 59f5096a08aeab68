"""Step-contract checker: drive an Emulator through its public API and verify the documented invariants.

In the spirit of gymnasium's `check_env`: `check_emulator(emu)` runs a seeded random episode of
host actions (setpoints anywhere inside the limits with random brush heights, torque on/off, e-stop
and release, servo reboots, reads, idle time) through real protocol packets (`PacketHost` ->
`Emulator.feed`) and after every action checks:

1. time only moves forward (the simulated clock and the servos' realtime tick never go back);
2. every present position the device reports is inside that servo's position limits, and the
   physical joint angle is too, give or take one physics step of travel at full speed (a joint
   striking its end stop at speed pokes past it for a step before the stop pushes it back);
3. no ink above contact height: no ink is laid while the brush is at or above `pen.contact_z`, and the
   whiteboard never records an inked sample at z >= contact_z;
4. no motion with torque off: once every servo's torque is off (e-stop, watchdog, host) and COAST_S
   has passed for the arm to stop, no arm joint moves by more than STILL_DEG however the host writes
   goals, and the pen may only rise (its return spring lifts the brush), never press. (With only one
   servo off, a powered neighbour's swing can back-drive its gears: real, and not checked.)

Returns a `CheckReport` (violations listed, not raised); `assert_contract(emu)` raises
`ContractViolation` with all of them.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from firmware_proto.control_table import deg_to_ticks

from .emulator import Emulator
from .host import PacketHost

COAST_S = 0.5
STILL_DEG = 0.1


class ContractViolation(AssertionError):
    """The emulator broke a documented invariant."""


@dataclass
class CheckReport:
    actions: int = 0
    checks: int = 0
    sim_s: float = 0.0
    violations: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.violations


class _Watch:
    """State carried between checks."""

    def __init__(self, emu: Emulator) -> None:
        self.t = emu.time_s
        self.tick: dict[int, int] = {}
        self.ink = int(emu.board.snapshot().sum())
        self.off_since: list[float | None] = [None, None, None]
        self.off_angle: list[float | None] = [None, None, None]
        self.pen_z: float | None = None
        self.inked_samples = emu.board.inked_samples


def check_emulator(emu: Emulator, actions: int = 200, seed: int = 0) -> CheckReport:
    """Run `actions` random host actions on `emu` (fast mode) and check the invariants after each."""
    rng = np.random.default_rng(seed)
    host = PacketHost(emu)
    prof = emu.profile
    rep = CheckReport()
    w = _Watch(emu)
    t_start = emu.time_s
    lims = [(deg_to_ticks(j.min_deg), deg_to_ticks(j.max_deg)) for j in prof.joints]

    def check(what: str) -> None:
        rep.checks += 1
        v = rep.violations
        t = emu.time_s
        if t < w.t:
            v.append(f"{what}: simulated time went back {w.t:.3f} -> {t:.3f} s")
        w.t = t
        for i, sid in enumerate(host.servo_ids):
            tick = host.read_field(sid, "realtime_tick")
            if tick is not None:
                prev = w.tick.get(sid)
                if prev is not None and (int(tick) - prev) % 32768 > 16384:
                    v.append(f"{what}: servo {sid} realtime_tick went back {prev} -> {tick}")
                w.tick[sid] = int(tick)
            pos = host.read_field(sid, "present_position")
            if pos is not None:
                lo, hi = lims[i]
                if not lo <= int(pos) <= hi:
                    v.append(f"{what}: servo {sid} present_position {pos} outside {lo}..{hi}")
            j = prof.joints[i]
            slack = j.servo.speed_dps * 1.5 * 0.001  # one 1 ms step at 1.5x the no-load speed
            a = emu.joint_deg()[i]
            if not j.min_deg - slack <= a <= j.max_deg + slack:
                v.append(f"{what}: joint {j.name} at {a:.2f} deg, outside {j.min_deg}..{j.max_deg}")
        # ink only below contact: the raster never grows while the brush is up, and no sample above contact
        ink = int(emu.board.snapshot().sum())
        z = emu.z()
        if emu.board.max_inked_z >= prof.pen.contact_z:
            v.append(f"{what}: ink laid at z = {emu.board.max_inked_z:.3f} >= contact {prof.pen.contact_z}")
        if ink > w.ink and emu.board.inked_samples == w.inked_samples:
            v.append(f"{what}: ink appeared without the brush touching (z {w.pen_z} -> {z:.2f})")
        w.ink = ink
        w.inked_samples = emu.board.inked_samples
        # no motion with torque off (all three off, as the device tells the host: nothing powered can
        # back-drive a joint)
        ang = emu.joint_deg()
        all_off = all(host.read_field(sid, "torque_enable") == 0 for sid in host.servo_ids)
        for i in range(3):
            if not all_off:
                w.off_since[i] = w.off_angle[i] = None
                continue
            if w.off_since[i] is None:
                w.off_since[i] = t
                continue
            if t - w.off_since[i] < COAST_S:
                continue
            if w.off_angle[i] is None:
                w.off_angle[i] = ang[i]
                continue
            moved = ang[i] - w.off_angle[i]
            if i < 2 and abs(moved) > STILL_DEG:
                v.append(f"{what}: joint {prof.joints[i].name} moved {moved:+.2f} deg with torque off")
            if i == 2 and moved < -STILL_DEG:
                v.append(f"{what}: the pen pressed down {moved:+.2f} deg with torque off")
            w.off_angle[i] = ang[i] if i == 2 else w.off_angle[i]
        w.pen_z = z

    check("start")
    for k in range(actions):
        r = rng.random()
        if r < 0.55:
            goal = [int(rng.integers(lo, hi + 1)) for lo, hi in lims]
            n = int(rng.integers(1, 8))
            for _ in range(n):
                host.setpoint(tuple(goal))
            what = f"#{k} setpoint x{n} {goal}"
        elif r < 0.65:
            on = bool(rng.random() < 0.7)
            host.torque(on)
            what = f"#{k} torque {'on' if on else 'off'}"
        elif r < 0.72:
            engage = bool(rng.random() < 0.5)
            host.write_field(host.bridge_id, "estop", 1 if engage else 0)
            what = f"#{k} estop {int(engage)}"
        elif r < 0.77:
            sid = int(rng.choice(host.servo_ids))
            host.reboot(sid)
            what = f"#{k} reboot {sid}"
        elif r < 0.9:
            host.wait_idle(max_polls=int(rng.integers(1, 20)))
            what = f"#{k} wait for idle"
        else:
            emu.advance(float(rng.uniform(0.0, 0.3)))
            what = f"#{k} idle"
        rep.actions += 1
        check(what)
    rep.sim_s = emu.time_s - t_start
    return rep


def assert_contract(emu: Emulator, actions: int = 200, seed: int = 0) -> CheckReport:
    rep = check_emulator(emu, actions, seed)
    if rep.violations:
        raise ContractViolation(f"{len(rep.violations)} violations in {rep.actions} actions:\n  "
                                + "\n  ".join(rep.violations[:20]))
    return rep

