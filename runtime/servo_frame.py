"""Board mm <-> servo degrees of a profile's arm, with its calibrated zero offsets (what cal-proto jog drives).

A servo reads `geometric deg + zero_offset_deg` (firmware_proto/profile.py, Joint); `ArmGeometry.from_profile`
carries the offsets (`zero_deg`) and runtime/kinematics.py adds and removes them, so these are the
kinematics on the profile's own arm: its links, its offsets, its limits (in the servo's frame).
"""

from __future__ import annotations

import numpy as np

from firmware_proto.profile import DeviceProfile
from runtime import kinematics as K


def servo_to_board(p: DeviceProfile, shoulder_deg, elbow_deg) -> tuple[np.ndarray, np.ndarray]:
    """Servo readings (deg) -> pen tip, board mm, as this profile believes the arm is built."""
    return K.forward(K.ArmGeometry.from_profile(p), shoulder_deg, elbow_deg)


def board_to_servo(p: DeviceProfile, bx, by, pen_deg: float) -> np.ndarray:
    """Board mm (arrays) -> checked servo degrees [..., 3] (shoulder, elbow, pen).

    Raises K.UnreachableError / K.JointLimitError naming the first bad point; nothing is returned unless
    every point is within the servos' limits."""
    g = K.ArmGeometry.from_profile(p)
    q1, q2 = K.inverse(g, bx, by)
    qp = np.broadcast_to(np.float64(pen_deg), q1.shape)
    K.check_limits(g, q1, q2, qp)
    return np.stack([q1, q2, qp], axis=-1)
