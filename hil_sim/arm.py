"""The arm's physics: a pymunk two-link arm (top view) with position servos and a pen lift.

Each joint is a hobby position servo: a motor rotor (the gear train's reflected inertia) pivots
on the joint axis and drives the link through a backlash gap (a pymunk RotaryLimitJoint with
the profile's backlash as its slack). The servo electronics read the *output* angle (the pot is
on the output shaft) and apply a PD torque, clipped to the stall torque and to the motor's
torque-speed line (which is what limits speed), and switched off inside the deadband. Gear
friction is a zero-rate SimpleMotor with a small max force (pymunk's idiom for joint friction).
End stops at the joint limits are RotaryLimitJoints, so a present position never leaves them.

Units inside the space are SI (m, kg, s, N.m); the public API speaks degrees and board mm.
The step is fixed at 1 kHz; nothing here is random, so a run is a pure function of its inputs.
Per-step Python work is kept to a few reads and writes of the bodies' memory (hil_sim/pymunk_fast.py) because
the Python controller, not pymunk's solver, dominates the cost (measured while the emulator was prototyped).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import pymunk

from firmware_proto.profile import DeviceProfile

from .pymunk_fast import A as _A
from .pymunk_fast import FastAccess
from .pymunk_fast import T as _T
from .pymunk_fast import W as _W
from .servo_model import ServoGains

DT = 0.001  # s, the fixed physics step (1 kHz)
_RAD = math.pi / 180.0
_DEG = 180.0 / math.pi
N_JOINTS = 3  # shoulder, elbow, pen


@dataclass(frozen=True)
class MechParams:
    """Masses and inertias the profile does not state: a small 3D-printed arm with hobby servos."""

    upper_link_kg: float = 0.035
    fore_link_kg: float = 0.025
    elbow_servo_kg: float = 0.055  # MG996R carried at the elbow by the upper arm
    tip_kg: float = 0.020  # pen holder + SG90 pen lift at the forearm's end
    rotor_inertia: tuple[float, float, float] = (2.5e-4, 2.5e-4, 2.0e-5)  # reflected gear inertia, kg.m^2
    pen_lever_inertia: float = 2.0e-5  # kg.m^2, the pen lift's horn + brush carriage
    # Coulomb friction of each gear train: an unpowered hobby servo is stiff to turn by hand (a few % of
    # stall at the output, felt as ~3 % by its own motor), which also stops a coasting arm after an e-stop
    gear_friction_nm: tuple[float, float, float] = (0.03, 0.025, 0.006)
    bearing_friction_nm: float = 0.005  # the output shaft's own bearing: stops it flopping inside the backlash
    brush_stiffness_nm_per_unit: float = 0.01  # board pushes the pen servo back when z < contact_z
    # a return spring lifts the brush whenever the pen servo lets go (torque off, e-stop, watchdog):
    # a limp arm must never draw
    pen_return_spring_nm: float = 0.02
    # ... through a damped slide, so a released brush rises at ~10 rad/s instead of slamming the stop
    pen_damping_nms: float = 0.002


def _rod_moment(mass: float, length: float, cog: float) -> float:
    """Moment of a uniform rod [0, length] about the body's centre of gravity at `cog`."""
    return mass * length * length / 12.0 + mass * (length / 2.0 - cog) ** 2


class ArmPhysics:
    """Two-link arm + pen lift in one pymunk space, stepped at a fixed 1 kHz.

    Inputs: `goal_deg[i]` (servo targets), `torque_on[i]`, `stalled[i]` (fault: joint jammed).
    Outputs after each step: `angle_deg()`, `velocity_dps()`, `load[i]` (signed fraction of stall
    torque), `tip_mm()` and `z()`. `steps` counts physics steps since power-on (time = steps * DT).
    """

    def __init__(self, profile: DeviceProfile, mech: MechParams | None = None) -> None:
        self.profile = profile
        self.mech = mech or MechParams()
        self.gains = [ServoGains.of(j) for j in profile.joints]
        self.steps = 0
        self._down = False
        self.goal_deg = [j.home_deg for j in profile.joints]
        self.torque_on = [False, False, False]
        self.load = [0.0, 0.0, 0.0]
        self.stalled = [False, False, False]
        self._stall_joints: list[pymunk.Constraint | None] = [None, None, None]
        self._f = FastAccess()
        self._build()

    # ---- construction -------------------------------------------------------------------
    def _build(self) -> None:
        p, m = self.profile, self.mech
        l1, l2 = p.upper_mm / 1000.0, p.fore_mm / 1000.0
        sp = self.space = pymunk.Space()
        sp.iterations = 5  # short joint chains: the step response and square numbers equal those at 10
        static = sp.static_body

        # upper arm: rod + elbow servo at its end; body origin on the shoulder axis
        m1 = m.upper_link_kg + m.elbow_servo_kg
        c1 = (m.upper_link_kg * l1 / 2 + m.elbow_servo_kg * l1) / m1
        i1 = _rod_moment(m.upper_link_kg, l1, c1) + m.elbow_servo_kg * (l1 - c1) ** 2
        # forearm: rod + pen carriage at the tip; body origin on the elbow axis
        m2 = m.fore_link_kg + m.tip_kg
        c2 = (m.fore_link_kg * l2 / 2 + m.tip_kg * l2) / m2
        i2 = _rod_moment(m.fore_link_kg, l2, c2) + m.tip_kg * (l2 - c2) ** 2

        q1, q2 = math.radians(p.shoulder.home_deg), math.radians(p.elbow.home_deg)
        # chipmunk rotates a body about its centre of gravity, so set the angle first, then the origin
        up = self.upper = pymunk.Body(m1, i1)
        up.center_of_gravity = (c1, 0.0)
        up.angle = q1
        up.position = (0.0, 0.0)
        fo = self.fore = pymunk.Body(m2, i2)
        fo.center_of_gravity = (c2, 0.0)
        fo.angle = q1 + q2
        fo.position = (l1 * math.cos(q1), l1 * math.sin(q1))
        # rotors: small discs on the joint axes carrying the gear train's reflected inertia
        ri = m.rotor_inertia
        rs = self.rotor_s = pymunk.Body(0.01, ri[0])
        rs.angle = q1
        re = self.rotor_e = pymunk.Body(0.01, ri[1])
        re.position = fo.position
        re.angle = q1 + q2
        # pen lift: rotor + lever on their own axis (its plane is vertical; it shares no joint with the arm)
        qp = math.radians(p.pen_joint.home_deg)
        pen_axis = (0.5, 0.5)
        rp = self.rotor_p = pymunk.Body(0.01, ri[2])
        rp.position = pen_axis
        rp.angle = qp
        pl = self.pen_lever = pymunk.Body(0.01, m.pen_lever_inertia)
        pl.position = pen_axis
        pl.angle = qp
        sp.add(up, fo, rs, re, rp, pl)

        g = self.gains
        fr = m.gear_friction_nm
        cons: list[pymunk.Constraint] = [
            pymunk.PivotJoint(static, up, (0, 0), (0, 0)),
            pymunk.PivotJoint(up, fo, (l1, 0), (0, 0)),
            # rotors and the pen lift need no pivots: only angular constraints act on them, so
            # nothing can push them sideways (and four fewer constraints is a quarter of the solver)
            # backlash: the output may turn +-backlash/2 relative to the rotor before the gears bite
            pymunk.RotaryLimitJoint(rs, up, -g[0].backlash / 2, g[0].backlash / 2),
            pymunk.RotaryLimitJoint(re, fo, -g[1].backlash / 2, g[1].backlash / 2),
            pymunk.RotaryLimitJoint(rp, pl, -g[2].backlash / 2, g[2].backlash / 2),
            # end stops at the joint limits (the shoulder's against the base, the elbow's against the upper arm)
        ]
        stops = [pymunk.RotaryLimitJoint(static, up, g[0].lo, g[0].hi),
                 pymunk.RotaryLimitJoint(up, fo, g[1].lo, g[1].hi),
                 pymunk.RotaryLimitJoint(static, pl, g[2].lo, g[2].hi),
                 # the pen lift rests on its upper stop whenever the pen is up; stopping its rotor too
                 # keeps the solver from letting the servo push the lever through the stop
                 pymunk.RotaryLimitJoint(static, rp, g[2].lo - g[2].backlash / 2, g[2].hi + g[2].backlash / 2)]
        for stop in stops:
            # end stops are hard: correct any penetration within a few steps (chipmunk's default is soft)
            stop.error_bias = 1e-9
        # (chipmunk only acts once a limit is crossed, so a joint hitting a stop at speed pokes past it
        # by up to one step of travel, speed x 1 ms; the emulator reports the pot reading at the stop)
        cons += stops
        bf = m.bearing_friction_nm
        for housing, rotor, f in ((static, rs, fr[0]), (up, re, fr[1]), (static, rp, fr[2]),
                                  (static, up, bf), (up, fo, bf)):  # gear trains, then the output bearings
            fm = pymunk.SimpleMotor(housing, rotor, 0.0)
            fm.max_force = f
            cons.append(fm)
        for c in cons:
            c.collide_bodies = False
        sp.add(*cons)
        f = self._f
        self._v = [f.view(b, sp) for b in (up, fo, rs, re, rp, pl)]
        self._space_step = f.space_stepper(sp)
        pen = self.profile.pen_joint
        z_per_rad = 5.0 / math.radians(pen.max_deg - pen.min_deg)
        pmin = math.radians(pen.min_deg)
        self._consts = tuple((g.kp, g.kd, g.stall, 1.0 / g.wmax, g.deadband * 0.5) for g in self.gains) + (
            (self.profile.upper_mm, self.profile.fore_mm, m.brush_stiffness_nm_per_unit, m.pen_return_spring_nm,
             m.pen_damping_nms, pmin, z_per_rad, pmin + self.profile.pen.contact_z / z_per_rad),)

    # ---- stepping ------------------------------------------------------------------------
    # C901: three joints' servo law inlined in the 1 kHz loop; a call per joint per step costs more than the solver
    def step(self, n: int = 1, on_tip=None, on_lift=None) -> None:  # noqa: C901
        """Advance n fixed steps.

        `on_tip(x_mm, y_mm, z)` is called after every other step in which the brush was below its
        contact height (the only steps that can ink), so pen-up travel costs nothing extra; `on_lift()`
        once when the brush leaves the board.
        The servo law is inlined (`servo_model.servo_torque` is the readable version): a function call
        per joint per step would cost more than the physics solver.
        """
        vu, vf, vrs, vre, vrp, vpl = self._v
        A, W, T = _A, _W, _T
        g = self.goal_deg
        goal0, goal1, goal2 = g[0] * _RAD, g[1] * _RAD, g[2] * _RAD
        d0, d1, d2 = self.torque_on  # a stalled joint still drives: it pushes against the jam
        ((kp0, kd0, s0, iw0, db0), (kp1, kd1, s1, iw1, db1), (kp2, kd2, s2, iw2, db2),
         (l1, l2, kb, spring, damp, pmin, z_per_rad, contact)) = self._consts
        cstep, sh = self._space_step
        cos, sin = math.cos, math.sin
        t0 = t1 = t2 = 0.0
        down = self._down
        tip_due = False  # the previous step inked: report its tip with this step's fresh reads
        for k in range(n):
            a1 = vu[A]
            a12 = vf[A]
            ap = vpl[A]
            if tip_due:
                on_tip(l1 * cos(a1) + l2 * cos(a12), l1 * sin(a1) + l2 * sin(a12), (ap - pmin) * z_per_rad)
            if d0:
                e = goal0 - a1
                if -db0 < e < db0:
                    t0 = 0.0  # (pymunk clears torques after every step: nothing to apply)
                else:
                    w = vu[W]
                    t0 = kp0 * e - kd0 * w
                    hi = s0 * (1.0 - w * iw0)
                    lo = -s0 * (1.0 + w * iw0)
                    t0 = (hi if hi < s0 else s0) if t0 > hi else ((lo if lo > -s0 else -s0) if t0 < lo else t0)
                    vrs[T] = t0
            if d1:
                e = goal1 - a12 + a1
                if -db1 < e < db1:
                    t1 = 0.0
                else:
                    w = vf[W] - vu[W]
                    t1 = kp1 * e - kd1 * w
                    hi = s1 * (1.0 - w * iw1)
                    lo = -s1 * (1.0 + w * iw1)
                    t1 = (hi if hi < s1 else s1) if t1 > hi else ((lo if lo > -s1 else -s1) if t1 < lo else t1)
                    vre[T] = t1
                    vu[T] = -t1  # the elbow servo's housing sits on the upper arm
            pen_t = spring  # the return spring; its damper matters only while the lever moves freely
            if d2:
                e = goal2 - ap
                if -db2 < e < db2:
                    t2 = 0.0
                else:
                    w = vpl[W]
                    pen_t -= damp * w
                    t2 = kp2 * e - kd2 * w
                    hi = s2 * (1.0 - w * iw2)
                    lo = -s2 * (1.0 + w * iw2)
                    t2 = (hi if hi < s2 else s2) if t2 > hi else ((lo if lo > -s2 else -s2) if t2 < lo else t2)
                    vrp[T] = t2
            else:
                pen_t -= damp * vpl[W]
            if ap < contact:  # the brush touches: bristles push the pen lift up, and it may ink
                vpl[T] = pen_t + kb * (contact - ap) * z_per_rad
                cstep(sh, DT)
                down = True
                # the tip is reported every other step: 500 Hz is 0.4 mm apart at 200 mm/s, where the
                # chord to a curve of >= 2 mm radius is off by < 0.01 mm (and a chunk's last step always)
                tip_due = on_tip is not None and (k & 1 == 1 or k == n - 1)
            else:
                vpl[T] = pen_t
                cstep(sh, DT)
                tip_due = False
                if down:
                    down = False
                    if on_lift is not None:
                        on_lift()
        if tip_due:
            a1, a12 = vu[A], vf[A]
            on_tip(l1 * cos(a1) + l2 * cos(a12), l1 * sin(a1) + l2 * sin(a12), (vpl[A] - pmin) * z_per_rad)
        self._down = down
        self.steps += n
        self.load[0] = t0 / s0 if d0 else 0.0
        self.load[1] = t1 / s1 if d1 else 0.0
        self.load[2] = t2 / s2 if d2 else 0.0

    # ---- faults that change the mechanism ------------------------------------------------
    def set_stalled(self, i: int, stalled: bool) -> None:
        """Jam joint i at its present angle (a stripped gear / obstacle) or free it again."""
        if stalled == self.stalled[i]:
            return
        self.stalled[i] = stalled
        if stalled:
            a, b = ((self.space.static_body, self.upper), (self.upper, self.fore),
                    (self.space.static_body, self.pen_lever))[i]
            rel = b.angle - a.angle
            jam = pymunk.RotaryLimitJoint(a, b, rel, rel)
            jam.collide_bodies = False
            self._stall_joints[i] = jam
            self.space.add(jam)
        else:
            jam = self._stall_joints[i]
            if jam is not None:
                self.space.remove(jam)
            self._stall_joints[i] = None

    # ---- readouts --------------------------------------------------------------------------
    def state(self) -> tuple[float, float, float, float, float, float, float, float, float]:
        """(shoulder, elbow, pen) deg, their velocities in deg/s, tip x, y (mm) and z, in one cheap call."""
        vu, vf, _, _, _, vpl = self._v
        a1, a12, ap = vu[_A], vf[_A], vpl[_A]
        w1, w12, wp = vu[_W], vf[_W], vpl[_W]
        l1, l2 = self.profile.upper_mm, self.profile.fore_mm
        c = self._consts[3]
        return (a1 * _DEG, (a12 - a1) * _DEG, ap * _DEG, w1 * _DEG, (w12 - w1) * _DEG, wp * _DEG,
                l1 * math.cos(a1) + l2 * math.cos(a12), l1 * math.sin(a1) + l2 * math.sin(a12), (ap - c[5]) * c[6])

    @property
    def time_s(self) -> float:
        return self.steps * DT

    def angle_deg(self) -> tuple[float, float, float]:
        a1, a12 = self.upper.angle, self.fore.angle
        return math.degrees(a1), math.degrees(a12 - a1), math.degrees(self.pen_lever.angle)

    def velocity_dps(self) -> tuple[float, float, float]:
        w1, w12 = self.upper.angular_velocity, self.fore.angular_velocity
        return math.degrees(w1), math.degrees(w12 - w1), math.degrees(self.pen_lever.angular_velocity)

    def tip_mm(self) -> tuple[float, float]:
        a1, a12 = self.upper.angle, self.fore.angle
        l1, l2 = self.profile.upper_mm, self.profile.fore_mm
        return l1 * math.cos(a1) + l2 * math.cos(a12), l1 * math.sin(a1) + l2 * math.sin(a12)

    def z(self) -> float:
        return self.profile.pen_deg_to_z(math.degrees(self.pen_lever.angle))

    def joint_inertia(self, i: int) -> float:
        """Moment of inertia (kg.m^2) joint i drives with the other joints held: the servo model's load.

        Shoulder: the whole arm about the shoulder axis plus both rotors; elbow: the forearm about the
        elbow plus its rotor; pen: lever plus rotor. (Rotors only rotate: they have no pivot.)
        """
        def about(body: pymunk.Body, axis: tuple[float, float]) -> float:
            c = body.local_to_world(body.center_of_gravity)
            return body.moment + body.mass * ((c.x - axis[0]) ** 2 + (c.y - axis[1]) ** 2)

        if i == 0:
            return about(self.upper, (0, 0)) + about(self.fore, (0, 0)) + self.rotor_s.moment + self.rotor_e.moment
        if i == 1:
            e = self.fore.position
            return about(self.fore, (e.x, e.y)) + self.rotor_e.moment
        return self.pen_lever.moment + self.rotor_p.moment

    def is_settled(self, tol_deg: float | None = None) -> bool:
        """All joints within their deadband (or tol) of the goal and nearly still."""
        ang, vel = self.angle_deg(), self.velocity_dps()
        for i, j in enumerate(self.profile.joints):
            tol = tol_deg if tol_deg is not None else max(j.servo.deadband_deg, 0.2) + j.servo.backlash_deg
            if abs(self.goal_deg[i] - ang[i]) > tol or abs(vel[i]) > 2.0:
                return False
        return True

