"""The servo law of the profile, and a 1-DOF reference of it independent of the pymunk arm.

`ServoGains.of(joint)` is a joint's servo in SI units and `servo_torque(err, w, gains)` the law
(PD torque outside the deadband, clipped to the stall torque and the motor's torque-speed line);
hil_sim/arm.py inlines the same law in its 1 kHz loop, where a call per joint per step would cost
more than the solver. `step_response(joint, inertia, friction, step_deg)` integrates one joint at 10 kHz with that
law plus Coulomb gear friction, against a rigid inertia. The arm
adds what this model leaves out (backlash, the other links' coupling, the 1 kHz step), so tests
compare the two within stated tolerances; `rise_and_overshoot` is the shared measure.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from firmware_proto.profile import Joint


@dataclass
class ServoGains:
    """Per-joint servo parameters in SI, derived from the profile's servo model."""

    kp: float
    kd: float
    stall: float
    wmax: float  # rad/s
    deadband: float  # rad, full width
    backlash: float  # rad
    lo: float  # rad, joint limits
    hi: float

    @classmethod
    def of(cls, j: Joint) -> ServoGains:
        s = j.servo
        return cls(s.kp, s.kd, s.stall_torque_nm, math.radians(s.speed_dps), math.radians(s.deadband_deg),
                   math.radians(s.backlash_deg), math.radians(j.min_deg), math.radians(j.max_deg))


def servo_torque(err: float, w: float, g: ServoGains) -> float:
    """Torque of a hobby position servo: PD outside the deadband, clipped to the torque-speed envelope."""
    if -g.deadband * 0.5 < err < g.deadband * 0.5:
        return 0.0
    tau = g.kp * err - g.kd * w
    # motor torque-speed line: full stall torque at rest, none at no-load speed (in the direction of motion)
    s = g.stall
    hi = min(s, s * (1.0 - w / g.wmax))
    lo = max(-s, -s * (1.0 + w / g.wmax))
    return hi if tau > hi else (lo if tau < lo else tau)


def step_response(joint: Joint, inertia: float, friction_nm: float, step_deg: float, t_s: float = 0.6,
                  dt: float = 1e-4) -> np.ndarray:
    """Angle (deg, relative to the start) every 1 ms after a step of step_deg at t = 0."""
    g = ServoGains.of(joint)
    q = w = 0.0
    goal = math.radians(step_deg)
    out = []
    per_ms = int(round(1e-3 / dt))
    for k in range(int(round(t_s / dt))):
        tau = servo_torque(goal - q, w, g)
        if abs(w) > 1e-9:
            tau -= math.copysign(friction_nm, w)
        elif abs(tau) <= friction_nm:
            tau = 0.0
        else:
            tau -= math.copysign(friction_nm, tau)
        w += tau / inertia * dt
        q += w * dt
        if (k + 1) % per_ms == 0:
            out.append(math.degrees(q))
    return np.array(out)


def rise_and_overshoot(trace: np.ndarray, step: float) -> tuple[float, float]:
    """10-90 % rise time (in samples) and overshoot (% of the step) of a step-response trace."""
    frac = np.asarray(trace, dtype=np.float64) / step
    r10 = int(np.argmax(frac >= 0.1))
    r90 = int(np.argmax(frac >= 0.9))
    return float(r90 - r10), float((frac.max() - 1.0) * 100.0)
