"""The servo model of the profile as a 1-DOF reference, independent of the pymunk arm.

`step_response(joint, inertia, friction, step_deg)` integrates one joint at 10 kHz with the same
servo law the arm's firmware applies (PD torque outside the deadband, clipped to the stall torque
and the motor's torque-speed line) plus Coulomb gear friction, against a rigid inertia. The arm
adds what this model leaves out (backlash, the other links' coupling, the 1 kHz step), so tests
compare the two within stated tolerances; `rise_and_overshoot` is the shared measure.
"""

from __future__ import annotations

import math

import numpy as np

from firmware_proto.profile import Joint


def step_response(joint: Joint, inertia: float, friction_nm: float, step_deg: float, t_s: float = 0.6,
                  dt: float = 1e-4) -> np.ndarray:
    """Angle (deg, relative to the start) every 1 ms after a step of step_deg at t = 0."""
    s = joint.servo
    kp, kd, stall = s.kp, s.kd, s.stall_torque_nm
    wmax, half_db = math.radians(s.speed_dps), math.radians(s.deadband_deg) / 2
    q = w = 0.0
    goal = math.radians(step_deg)
    out = []
    per_ms = int(round(1e-3 / dt))
    for k in range(int(round(t_s / dt))):
        e = goal - q
        tau = 0.0
        if abs(e) >= half_db:
            lo, hi = max(-stall, -stall * (1 + w / wmax)), min(stall, stall * (1 - w / wmax))
            tau = min(max(kp * e - kd * w, lo), hi)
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
