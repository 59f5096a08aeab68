"""Camera intrinsics and lens distortion from views of a printed ChArUco board (OpenCV's calibration).

Print the board (`cal-proto sheet --charuco board.png`, 1:1 at the dpi it names), hold it in front of
the camera in 15-25 poses (tilted, near and far, reaching every corner of the frame), save the frames,
then `cal-proto calibrate camera --images DIR`. Corners are found by `cv2.aruco.CharucoDetector`, the
fit is `cv2.calibrateCamera`; the result goes into the profile's [camera] table (intrinsics_px,
distortion, calibration_rms_px) and the vision path undistorts with it (runtime/vision.py `Lens`).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import cv2
import numpy as np

from runtime.vision import Lens

MIN_VIEWS = 6
MIN_CORNERS = 8  # interior corners a view must show to be used (calibrateCamera needs >= 4 non-collinear)
# distortion terms fitted: radial k1, k2 (tangential and k3 fixed at 0) suits webcams; "k1" only, or the
# full five-term model
MODELS = {
    "k1": cv2.CALIB_FIX_K2 | cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST,
    "k1k2": cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST,
    "full": 0,
}


class CameraCalibrationError(ValueError):
    """Too few usable views, or the images do not show the board."""


@dataclass(frozen=True)
class CharucoSpec:
    """The printed board: squares across x down, square and marker side in mm, the ArUco dictionary."""

    squares: tuple[int, int] = (8, 6)
    square_mm: float = 20.0
    marker_mm: float = 15.0
    dictionary: str = "DICT_5X5_100"

    def board(self) -> cv2.aruco.CharucoBoard:
        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        return cv2.aruco.CharucoBoard(self.squares, self.square_mm, self.marker_mm, d)

    @property
    def size_mm(self) -> tuple[float, float]:
        return self.squares[0] * self.square_mm, self.squares[1] * self.square_mm

    def image(self, px_per_mm: float) -> np.ndarray:
        """The board as a grey image at px_per_mm, no margin (print it at 25.4 * px_per_mm dpi)."""
        w, h = self.size_mm
        return self.board().generateImage((int(round(w * px_per_mm)), int(round(h * px_per_mm))), marginSize=0)


@dataclass(frozen=True)
class CameraFit:
    lens: Lens
    rms_px: float  # reprojection error of the fit
    views: int  # views used
    corners: int  # corners used, over all views

    def as_json(self) -> dict:
        fx, fy, cx, cy = self.lens.intrinsics_px
        return {"intrinsics_px": [round(v, 3) for v in (fx, fy, cx, cy)],
                "distortion": [round(v, 6) for v in self.lens.distortion], "rms_px": round(self.rms_px, 4),
                "views": self.views, "corners": self.corners, "size": list(self.lens.size)}


def detect(frames: Iterable[np.ndarray], spec: CharucoSpec) -> tuple[list, list, tuple[int, int]]:
    """Per usable frame: its board points (mm, z = 0) and image points; and the frame size."""
    board = spec.board()
    detector = cv2.aruco.CharucoDetector(board)
    obj, img, size = [], [], None
    for frame in frames:
        grey = frame if frame.ndim == 2 else cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
        if size is None:
            size = grey.shape[::-1]
        elif grey.shape[::-1] != size:
            raise CameraCalibrationError(f"frames of two sizes ({size} and {grey.shape[::-1]}); calibrate one "
                                         "camera mode at a time")
        corners, ids, _, _ = detector.detectBoard(grey)
        if ids is None or len(ids) < MIN_CORNERS:
            continue
        o, i = board.matchImagePoints(corners, ids)
        obj.append(o.astype(np.float32))
        img.append(i.astype(np.float32))
    if size is None:
        raise CameraCalibrationError("no images given")
    return obj, img, size


def calibrate(frames: Iterable[np.ndarray], spec: CharucoSpec = CharucoSpec(), model: str = "k1k2") -> CameraFit:
    """Fit the lens to the frames' ChArUco corners. Raises CameraCalibrationError with what to do."""
    if model not in MODELS:
        raise CameraCalibrationError(f"unknown distortion model {model!r}; known: {', '.join(MODELS)}")
    obj, img, size = detect(frames, spec)
    if len(obj) < MIN_VIEWS:
        raise CameraCalibrationError(f"the board was found in {len(obj)} image(s), need >= {MIN_VIEWS}; check "
                                     f"--squares/--dict match the printed board ({spec.squares}, {spec.dictionary})")
    rms, K, dist, _, _ = cv2.calibrateCamera(obj, img, size, None, None, flags=MODELS[model])
    d = dist.ravel()[:5]
    lens = Lens((float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])), tuple(float(v) for v in d),
                (int(size[0]), int(size[1])))
    return CameraFit(lens, float(rms), len(obj), int(sum(len(o) for o in obj)))
