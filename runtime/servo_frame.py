"""Board mm <-> servo degrees of a profile's arm, with its calibrated zero offsets (pure maths).

A servo reads `geometric deg + zero_offset_deg` (firmware_proto/profile.py, Joint); its limits are in the
servo's own frame (what its control table stores). IK (runtime/kinematics.py) gives geometric angles;
the offsets are added before the limits are checked and before anything becomes ticks. With zero
offsets this is exactly `kinematics.inverse` + `check_limits` on `ArmGeometry.from_profile`.
"""

from __future__ import annotations

import numpy as np

from firmware_proto.profile import DeviceProfile
from runtime import kinematics as K


def offsets(p: DeviceProfile) -> tuple[float, float]:
    return p.shoulder.zero_offset_deg, p.elbow.zero_offset_deg


def servo_to_board(p: DeviceProfile, shoulder_deg, elbow_deg) -> tuple[np.ndarray, np.ndarray]:
    """Servo readings (deg) -> pen tip, board mm, as this profile believes the arm is built."""
    o1, o2 = offsets(p)
    return K.forward(K.ArmGeometry.from_profile(p), np.asarray(shoulder_deg) - o1, np.asarray(elbow_deg) - o2)


def board_to_servo(p: DeviceProfile, bx, by, pen_deg: float) -> np.ndarray:
    """Board mm (arrays) -> checked servo degrees [..., 3] (shoulder, elbow, pen).

    IK gives the geometric angles; the offsets are added and the result is checked against the servos'
    own limits. Raises K.UnreachableError / K.JointLimitError naming the first bad point; nothing is
    returned unless every point is within the limits."""
    g = K.ArmGeometry.from_profile(p)  # the profile's links, and its limits in the servo frame
    q1, q2 = K.inverse(g, bx, by)
    o1, o2 = offsets(p)
    lo = g.shoulder.min_deg
    s1 = (q1 + o1 - lo) % 360.0 + lo  # the shoulder wrapped into [min, min + 360) again, as `inverse` does
    s2 = q2 + o2
    qp = np.broadcast_to(np.float64(pen_deg), s1.shape)
    K.check_limits(g, s1, s2, qp)
    return np.stack([s1, s2, qp], axis=-1)
