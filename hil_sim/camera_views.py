"""A printed sheet held in front of the emulated camera: synthetic views for camera calibration.

`render_sheet(profile, sheet, mm_per_px, pose)` renders a flat picture (e.g. a ChArUco board from
OpenCV) at a pose in the camera frame through the emulated lens (hil_sim/camera.py `pixel_rays`:
pinhole from the field of view, radial k1), 2x2 supersampled, with the camera's defocus blur, sensor
noise and JPEG round trip, so a calibration sees what it would see of the board on the emulated arm.
`calibration_poses` gives the spread of poses a person would hold a board in (tilted up to ~35 deg,
near and far, the board reaching into every part of the frame, where distortion shows most).
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from firmware_proto.profile import DeviceProfile

from .camera import CameraEffects, pixel_rays

Pose = tuple[np.ndarray, np.ndarray]  # (R [3, 3], t [3] mm): sheet point (X, Y, 0) mm -> R @ p + t, camera frame


def _rot(rx: float, ry: float, rz: float) -> np.ndarray:
    cx, sx, cy, sy, cz, sz = math.cos(rx), math.sin(rx), math.cos(ry), math.sin(ry), math.cos(rz), math.sin(rz)
    rxm = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    rym = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rzm = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return rzm @ rym @ rxm


def calibration_poses(profile: DeviceProfile, sheet_mm: tuple[float, float], n: int = 18,
                      seed: int = 0) -> list[Pose]:
    """n poses of a sheet (width, height mm; origin at its top-left corner) that each keep it in the frame."""
    rng = np.random.default_rng(seed)
    cam = profile.camera
    f = (cam.width / 2) / math.tan(math.radians(cam.fov_deg) / 2)
    w, h = sheet_mm
    out: list[Pose] = []
    tries = 0
    while len(out) < n and tries < 5000:
        tries += 1
        R = _rot(*np.radians(rng.uniform([-35, -35, -20], [35, 35, 20])))
        z = rng.uniform(1.6, 3.0) * max(w, h) * f / cam.width  # the sheet spans ~1/3 .. 2/3 of the frame
        # aim the sheet's centre anywhere in the frame's middle 70 %
        u, v = rng.uniform(0.15, 0.85) * cam.width, rng.uniform(0.15, 0.85) * cam.height
        centre = np.array([(u - cam.width / 2) / f * z, (v - cam.height / 2) / f * z, z])
        t = centre - R @ np.array([w / 2, h / 2, 0.0])
        corners = np.array([[0, 0, 0], [w, 0, 0], [w, h, 0], [0, h, 0]], float) @ R.T + t
        px = corners[:, :2] / corners[:, 2:] * f + [cam.width / 2, cam.height / 2]
        margin = 12
        if (corners[:, 2] > 0).all() and (px[:, 0] > margin).all() and (px[:, 0] < cam.width - margin).all() \
                and (px[:, 1] > margin).all() and (px[:, 1] < cam.height - margin).all():
            out.append((R, t))
    return out


def render_sheet(profile: DeviceProfile, sheet: np.ndarray, mm_per_px: float, pose: Pose, seed: int = 0,
                 effects: CameraEffects | None = None) -> np.ndarray:
    """The camera frame (uint8 BGR) of `sheet` (uint8 grey, mm_per_px mm per pixel) held at `pose`,
    in front of a grey wall."""
    cam = profile.camera
    e = effects or CameraEffects()
    ss = 2  # supersampling per axis
    u, v = np.meshgrid((np.arange(cam.width * ss) + 0.5) / ss - 0.5, (np.arange(cam.height * ss) + 0.5) / ss - 0.5)
    xn, yn = pixel_rays(cam, u, v)
    R, t = pose
    n = R[:, 2]  # the sheet's normal, camera frame
    d = np.stack([xn, yn, np.ones_like(xn)], -1)
    s = float(n @ t) / (d @ n)
    local = (d * s[..., None] - t) @ R  # R^T (p - t): sheet mm
    map_x = (local[..., 0] / mm_per_px - 0.5).astype(np.float32)
    map_y = (local[..., 1] / mm_per_px - 0.5).astype(np.float32)
    behind = s <= 0
    map_x[behind] = -1e6
    img = cv2.remap(sheet.astype(np.float32), map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                    borderValue=120.0)
    img = cv2.resize(img, (cam.width, cam.height), interpolation=cv2.INTER_AREA) * 0.9 + 10.0
    if e.blur_sigma_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), e.blur_sigma_px)
    rng = np.random.default_rng(seed)
    img = img + rng.normal(0.0, e.noise_sigma, img.shape)
    frame = cv2.cvtColor(np.clip(img, 0, 255).astype(np.uint8), cv2.COLOR_GRAY2BGR)
    ok, buf = cv2.imencode(".jpg", frame, [cv2.IMWRITE_JPEG_QUALITY, int(e.jpeg_quality)])
    return cv2.imdecode(buf, cv2.IMREAD_COLOR)
