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


class _Checker:
    """The invariants, checked after every action, and the state carried between checks."""

    def __init__(self, emu: Emulator, host: PacketHost, rep: CheckReport) -> None:
        self.emu, self.host, self.rep, self.prof = emu, host, rep, emu.profile
        self.lims = [(deg_to_ticks(j.min_deg), deg_to_ticks(j.max_deg)) for j in self.prof.joints]
        self.t = emu.time_s
        self.tick: dict[int, int] = {}
        self.ink = int(emu.board.snapshot().sum())
        self.off_since: list[float | None] = [None, None, None]
        self.off_angle: list[float | None] = [None, None, None]
        self.pen_z: float | None = None
        self.inked_samples = emu.board.inked_samples

    def __call__(self, what: str) -> None:
        self.rep.checks += 1
        t = self.emu.time_s  # before the reads below (each moves fast-mode time by 1 ms)
        self._clock(what, t)
        for i, sid in enumerate(self.host.servo_ids):
            self._servo(what, i, sid)
        z = self.emu.z()
        self._ink(what, z)
        self._coast(what, t)
        self.pen_z = z

    def _bad(self, what: str, text: str) -> None:
        self.rep.violations.append(f"{what}: {text}")

    def _clock(self, what: str, t: float) -> None:
        """1. time only moves forward (simulated clock; each servo's realtime tick, below)."""
        if t < self.t:
            self._bad(what, f"simulated time went back {self.t:.3f} -> {t:.3f} s")
        self.t = t

    def _servo(self, what: str, i: int, sid: int) -> None:
        """1. the realtime tick never goes back; 2. positions inside the limits."""
        host = self.host
        tick = host.read_field(sid, "realtime_tick")
        if tick is not None:
            prev = self.tick.get(sid)
            if prev is not None and (int(tick) - prev) % 32768 > 16384:
                self._bad(what, f"servo {sid} realtime_tick went back {prev} -> {tick}")
            self.tick[sid] = int(tick)
        pos = host.read_field(sid, "present_position")
        lo, hi = self.lims[i]
        if pos is not None and not lo <= int(pos) <= hi:
            self._bad(what, f"servo {sid} present_position {pos} outside {lo}..{hi}")
        j = self.prof.joints[i]
        slack = j.servo.speed_dps * 1.5 * 0.001  # one 1 ms step at 1.5x the no-load speed
        a = self.emu.joint_deg()[i]
        if not j.min_deg - slack <= a <= j.max_deg + slack:
            self._bad(what, f"joint {j.name} at {a:.2f} deg, outside {j.min_deg}..{j.max_deg}")

    def _ink(self, what: str, z: float) -> None:
        """3. ink only below contact: the raster never grows while the brush is up, no sample above it."""
        board, contact = self.emu.board, self.prof.pen.contact_z
        ink = int(board.snapshot().sum())
        if board.max_inked_z >= contact:
            self._bad(what, f"ink laid at z = {board.max_inked_z:.3f} >= contact {contact}")
        if ink > self.ink and board.inked_samples == self.inked_samples:
            self._bad(what, f"ink appeared without the brush touching (z {self.pen_z} -> {z:.2f})")
        self.ink = ink
        self.inked_samples = board.inked_samples

    def _coast(self, what: str, t: float) -> None:
        """4. no motion with torque off (all three off, as the device tells the host: nothing powered can
        back-drive a joint), once COAST_S has passed; the pen may only rise."""
        host = self.host
        ang = self.emu.joint_deg()
        if not all(host.read_field(sid, "torque_enable") == 0 for sid in host.servo_ids):
            self.off_since = [None, None, None]
            self.off_angle = [None, None, None]
            return
        for i in range(3):
            since, was = self.off_since[i], self.off_angle[i]
            if since is None:
                self.off_since[i] = t
            elif t - since < COAST_S:
                continue
            elif was is None:
                self.off_angle[i] = ang[i]
            elif i < 2 and abs(ang[i] - was) > STILL_DEG:
                self._bad(what, f"joint {self.prof.joints[i].name} moved {ang[i] - was:+.2f} deg with torque off")
            elif i == 2:
                if ang[i] - was < -STILL_DEG:
                    self._bad(what, f"the pen pressed down {ang[i] - was:+.2f} deg with torque off")
                self.off_angle[i] = ang[i]


# The random host actions: (cumulative probability, action(emu, host, rng, k) -> what it was).
def _setpoints(emu: Emulator, host: PacketHost, rng: np.random.Generator, k: int) -> str:
    goal = [int(rng.integers(deg_to_ticks(j.min_deg), deg_to_ticks(j.max_deg) + 1)) for j in emu.profile.joints]
    n = int(rng.integers(1, 8))
    for _ in range(n):
        host.setpoint(tuple(goal))
    return f"#{k} setpoint x{n} {goal}"


def _torque(emu: Emulator, host: PacketHost, rng: np.random.Generator, k: int) -> str:
    on = bool(rng.random() < 0.7)
    host.torque(on)
    return f"#{k} torque {'on' if on else 'off'}"


def _estop(emu: Emulator, host: PacketHost, rng: np.random.Generator, k: int) -> str:
    engage = bool(rng.random() < 0.5)
    host.write_field(host.bridge_id, "estop", 1 if engage else 0)
    return f"#{k} estop {int(engage)}"


def _reboot(emu: Emulator, host: PacketHost, rng: np.random.Generator, k: int) -> str:
    sid = int(rng.choice(host.servo_ids))
    host.reboot(sid)
    return f"#{k} reboot {sid}"


def _wait_idle(emu: Emulator, host: PacketHost, rng: np.random.Generator, k: int) -> str:
    host.wait_idle(max_polls=int(rng.integers(1, 20)))
    return f"#{k} wait for idle"


def _idle(emu: Emulator, host: PacketHost, rng: np.random.Generator, k: int) -> str:
    emu.advance(float(rng.uniform(0.0, 0.3)))
    return f"#{k} idle"


ACTIONS = ((0.55, _setpoints), (0.65, _torque), (0.72, _estop), (0.77, _reboot), (0.9, _wait_idle), (1.0, _idle))


def check_emulator(emu: Emulator, actions: int = 200, seed: int = 0) -> CheckReport:
    """Run `actions` random host actions on `emu` (fast mode) and check the invariants after each."""
    rng = np.random.default_rng(seed)
    host = PacketHost(emu)
    rep = CheckReport()
    check = _Checker(emu, host, rep)
    t_start = emu.time_s
    check("start")
    for k in range(actions):
        r = rng.random()
        act = next(a for p, a in ACTIONS if r < p)
        what = act(emu, host, rng, k)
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

