"""Board mm <-> servo degrees of a profile's arm, with its calibrated zero offsets (pure maths).

A servo reads `geometric deg + zero_offset_deg` (firmware_proto/profile.py, Joint); its limits are in the
servo's own frame (what its control table stores). IK (runtime/kinematics.py) works in the geometric
frame, so the limits are carried over as `limit - offset` and every answer is shifted back before it
becomes ticks. With zero offsets this is exactly `ArmGeometry.from_profile`.
"""

from __future__ import annotations

import numpy as np

from firmware_proto.profile import DeviceProfile
from runtime import kinematics as K


def offsets(p: DeviceProfile) -> tuple[float, float]:
    return p.shoulder.zero_offset_deg, p.elbow.zero_offset_deg


def geometric(p: DeviceProfile) -> K.ArmGeometry:
    """The profile's arm in the geometric frame: its limits shifted by the zero offsets."""
    o1, o2 = offsets(p)
    return K.ArmGeometry(p.upper_mm, p.fore_mm, p.elbow_branch,
                         K.Limits(p.shoulder.min_deg - o1, p.shoulder.max_deg - o1),
                         K.Limits(p.elbow.min_deg - o2, p.elbow.max_deg - o2),
                         K.Limits(p.pen_joint.min_deg, p.pen_joint.max_deg))


def servo_to_board(p: DeviceProfile, shoulder_deg, elbow_deg) -> tuple[np.ndarray, np.ndarray]:
    """Servo readings (deg) -> pen tip, board mm, as this profile believes the arm is built."""
    o1, o2 = offsets(p)
    return K.forward(geometric(p), np.asarray(shoulder_deg) - o1, np.asarray(elbow_deg) - o2)


def board_to_servo(p: DeviceProfile, bx, by, pen_deg: float) -> np.ndarray:
    """Board mm (arrays) -> checked servo degrees [..., 3] (shoulder, elbow, pen).

    Raises K.UnreachableError / K.JointLimitError naming the first bad point; nothing is returned
    unless every point is within the servos' limits."""
    g = geometric(p)
    q1, q2 = K.inverse(g, bx, by)
    qp = np.broadcast_to(np.float64(pen_deg), q1.shape)
    K.check_limits(g, q1, q2, qp)
    o1, o2 = offsets(p)
    return np.stack([q1 + o1, q2 + o2, qp], axis=-1)
