"""Camera frame -> the 28x28 image the GRU sees (the paper's W(.), docs/contracts.md).

Pipeline: find the ArUco markers nearest the writing box (its own four just outside its corners, and a
page's when glyphs are written away from them) -> homography from their corners to the box's paper
frame (the nearest four seen, so the lens distortion is mostly absorbed) -> rectify the box to 280x280
(10 px per paper unit) -> binarise ink against the board's own white level -> cv2.INTER_AREA to
28x28, float32 in [0, 1], 1 = ink. runtime/render.py computes the same quantity analytically.

The trainer imports this module, so it holds no device or link code.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

from firmware_proto.profile import MARKER_GAP_MM, PAPER_SIZE, WritingBox
from runtime.digits import CANVAS

RECT_PX = 280  # rectified box side: 10 px per paper unit
PX_PER_UNIT = RECT_PX / PAPER_SIZE
INK_FRACTION = 0.65  # ink if darker than this fraction of the white level (tuned on the virtual camera, see docs)


class VisionError(RuntimeError):
    """The board markers could not be found (camera pointed away, occluded, or wrong dictionary)."""


def marker_layout_mm(box: WritingBox, gap_mm: float = MARKER_GAP_MM) -> dict[int, np.ndarray]:
    """Board-mm corners of each marker (ArUco order TL, TR, BR, BL): `WritingBox.marker_corners_mm` as arrays."""
    return {mid: np.array(c, dtype=np.float64) for mid, c in box.marker_corners_mm(gap_mm).items()}


def marker_layout_paper(box: WritingBox, gap_mm: float = MARKER_GAP_MM) -> dict[int, np.ndarray]:
    return {mid: np.array([box.board_to_paper(x, y) for x, y in c]) for mid, c in marker_layout_mm(box, gap_mm).items()}


@dataclass(frozen=True)
class Lens:
    """A calibrated camera (`cal-proto calibrate camera`): OpenCV's camera matrix and distortion terms, for
    frames of `size` (width, height). The vision path undistorts whole frames with it before marker search."""

    intrinsics_px: tuple[float, float, float, float]  # fx, fy, cx, cy
    distortion: tuple[float, ...]  # k1, k2, p1, p2[, k3]
    size: tuple[int, int]

    @classmethod
    def from_profile(cls, profile) -> Lens | None:
        """The profile's [camera] calibration, or None when it has none."""
        cam = profile.camera
        if cam.intrinsics_px is None:
            return None
        return cls(tuple(cam.intrinsics_px), tuple(cam.distortion), (cam.width, cam.height))

    @property
    def matrix(self) -> np.ndarray:
        fx, fy, cx, cy = self.intrinsics_px
        return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])

    def undistort_maps(self) -> tuple[np.ndarray, np.ndarray]:
        """remap() tables from the undistorted frame (same camera matrix) to the raw one."""
        return cv2.initUndistortRectifyMap(self.matrix, np.array(self.distortion, float), None, self.matrix,
                                           self.size, cv2.CV_16SC2)


@dataclass
class VisionResult:
    image: np.ndarray  # 28x28 float32 in [0, 1], 1 = ink
    board: np.ndarray  # 280x280 uint8 grey rectified view of the box
    ink: np.ndarray  # 280x280 bool
    markers_seen: tuple[int, ...]
    reused_homography: bool


class BoardVision:
    """Finds the box in a frame and turns it into the GRU's input. Keeps the last good homography,
    so a frame where the arm hides a marker still rectifies (the camera is fixed to the board)."""

    NEAREST = 4  # markers that make one box's homography: the ones nearest it, so distortion stays local

    def __init__(self, box: WritingBox, gap_mm: float = MARKER_GAP_MM, ink_fraction: float = INK_FRACTION,
                 lens: Lens | None = None, markers_mm: dict[int, list[tuple[float, float]]] | None = None) -> None:
        """`markers_mm`: every marker on the board (`DeviceInfo.markers_mm`); default the box's own four."""
        self.box = box
        self.lens = lens
        self._maps = lens.undistort_maps() if lens is not None else None
        self.ink_fraction = ink_fraction
        name = box.marker_dict
        if not hasattr(cv2.aruco, name):
            raise VisionError(f"unknown ArUco dictionary {name!r} in the device's writing box")
        params = cv2.aruco.DetectorParameters()
        # sub-pixel corners: the markers are only ~15-20 px wide in a 640x480 webcam view, where the
        # default pixel-contour corners sit about half a pixel inside the true ones
        params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
        self._detector = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name)), params)
        layout = box.marker_corners_mm(gap_mm) if markers_mm is None else markers_mm
        self._layout_mm = {int(mid): np.asarray(c, dtype=np.float64) for mid, c in layout.items()}
        self._targets = {int(mid): np.array([box.board_to_paper(x, y) for x, y in c]) * PX_PER_UNIT
                         for mid, c in layout.items()}
        # nearest first: a marker's centre distance to the box centre (paper px)
        mid_px = PAPER_SIZE / 2 * PX_PER_UNIT
        self._rank = {mid: float(np.hypot(*(t.mean(axis=0) - mid_px))) for mid, t in self._targets.items()}
        self.homography: np.ndarray | None = None
        self._roi: tuple[int, int, int, int] | None = None  # x0, y0, x1, y1 around the last markers seen

    ROI_MARGIN_PX = 40

    def find_markers(self, grey: np.ndarray) -> dict[int, np.ndarray]:
        """Marker corners (image px). Searches first around where the markers were last seen (the
        camera is fixed to the board, and detection on a crop is several times faster than on the
        frame), then the whole frame if that does not find at least two."""
        roi = self._roi
        if roi is not None:
            x0, y0, x1, y1 = roi
            found = self._detect(grey[y0:y1, x0:x1], (x0, y0))
            if len(found) >= 2:
                return found
        found = self._detect(grey, (0, 0))
        if found:
            pts = np.concatenate(list(found.values()))
            m = self.ROI_MARGIN_PX
            h, w = grey.shape[:2]
            self._roi = (max(int(pts[:, 0].min()) - m, 0), max(int(pts[:, 1].min()) - m, 0),
                         min(int(pts[:, 0].max()) + m, w), min(int(pts[:, 1].max()) + m, h))
        return found

    def _detect(self, grey: np.ndarray, offset: tuple[int, int]) -> dict[int, np.ndarray]:
        corners, ids, _ = self._detector.detectMarkers(grey)
        found: dict[int, np.ndarray] = {}
        if ids is None:
            return found
        for c, i in zip(corners, ids.ravel(), strict=True):
            if int(i) in self._targets:
                found[int(i)] = c.reshape(4, 2).astype(np.float64) + offset
        return found

    def locate(self, grey: np.ndarray) -> tuple[np.ndarray, tuple[int, ...], bool]:
        found = self.find_markers(grey)
        # Two markers give 8 non-collinear correspondences: enough for a homography; more is better.
        if len(found) > self.NEAREST:
            found = {i: found[i] for i in sorted(found, key=self._rank.__getitem__)[:self.NEAREST]}
        if len(found) >= 2:
            src = np.concatenate([found[i] for i in sorted(found)])
            dst = np.concatenate([self._targets[i] for i in sorted(found)])
            H, _ = cv2.findHomography(src, dst, 0)
            if H is not None:
                self.homography = H
                return H, tuple(sorted(found)), False
        if self.homography is not None:
            return self.homography, tuple(sorted(found)), True
        raise VisionError(f"board markers not found (saw ids {sorted(found)}, need >= 2 of "
                          f"{sorted(self._targets)} from {self.box.marker_dict}); point the camera at the box")

    def undistort(self, grey: np.ndarray) -> np.ndarray:
        """The frame as a distortion-free pinhole camera would see it (unchanged without a Lens)."""
        if self._maps is None:
            return grey
        if grey.shape[::-1] != self.lens.size:
            raise VisionError(f"camera frames are {grey.shape[1]}x{grey.shape[0]}, the calibration is for "
                              f"{self.lens.size[0]}x{self.lens.size[1]}; calibrate this camera mode again")
        return cv2.remap(grey, *self._maps, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)

    def rectify(self, frame: np.ndarray) -> tuple[np.ndarray, tuple[int, ...], bool]:
        grey = self.undistort(frame if frame.ndim == 2 else cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY))
        H, seen, reused = self.locate(grey)
        board = cv2.warpPerspective(grey, H, (RECT_PX, RECT_PX), flags=cv2.INTER_LINEAR,
                                    borderMode=cv2.BORDER_REPLICATE)
        return board, seen, reused

    def binarise(self, board: np.ndarray) -> np.ndarray:
        # The board's white level from its brightest pixels: robust to lighting, and an empty box
        # (all white) stays empty instead of being split in two by an adaptive threshold.
        white = white_level(board)
        return board < self.ink_fraction * white

    def region(self, frame: np.ndarray, bounds_mm: tuple[float, float, float, float], px_per_mm: float = 4.0
               ) -> np.ndarray:
        """A board region (left, bottom, right, top mm; a page) rectified from every marker seen, grey,
        `px_per_mm`, image up = away from the base: the page image of --text."""
        grey = self.undistort(frame if frame.ndim == 2 else cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY))
        self._roi = None  # the whole frame: every marker counts here
        found = self.find_markers(grey)
        if len(found) < 2:
            raise VisionError(f"board markers not found for the page view (saw ids {sorted(found)})")
        x0, y0, x1, y1 = bounds_mm
        src = np.concatenate([found[i] for i in sorted(found)])
        mm = np.concatenate([self._layout_mm[i] for i in sorted(found)])
        dst = np.stack([(mm[:, 0] - x0) * px_per_mm, (y1 - mm[:, 1]) * px_per_mm], axis=1)
        H, _ = cv2.findHomography(src, dst, 0)
        if H is None:
            raise VisionError("the page's markers give no homography (are they in a line?)")
        size = (int(round((x1 - x0) * px_per_mm)), int(round((y1 - y0) * px_per_mm)))
        return cv2.warpPerspective(grey, H, size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)

    def process(self, frame: np.ndarray) -> VisionResult:
        board, seen, reused = self.rectify(frame)
        ink = self.binarise(board)
        return VisionResult(to_canvas(ink), board, ink, seen, reused)


def white_level(board: np.ndarray, q: float = 0.95) -> float:
    """The q-quantile grey of a uint8 image from its histogram (np.percentile sorts: ~100x slower)."""
    hist = np.bincount(board.ravel(), minlength=256)
    return float(np.searchsorted(np.cumsum(hist), q * board.size))


def canonical_image(ink: np.ndarray, style) -> np.ndarray:
    """The 28x28 the GRU sees when its points were written with ``style`` (runtime/style.py): the 280x280
    ink mapped back into the canonical frame (inverse of the style's affine, nearest sample), then pooled
    as `to_canvas` does. The mask is carried as 0/100 in uint8, so INTER_AREA's 10x10 mean is the exact
    ink count of each pixel (one uint8 warp instead of a float one: the step's cost)."""
    if style.identity:
        return to_canvas(ink)
    back = cv2.resize(_warp_back(ink, style), (CANVAS, CANVAS), interpolation=cv2.INTER_AREA)
    return back.astype(np.float32) * np.float32(0.01)


class CanonicalView:
    """`canonical_image` for one sample's style, brought up to date from the part of the ink that changed.

    The nearest-sample warp is a fixed gather for a fixed style: the source pixel of every destination pixel
    is found once, by warping an image of source indices with the same matrix and flags (three uint8 planes,
    the depth `canonical_image` warps, so OpenCV picks each pixel exactly as it does there). A step then
    gathers and pools only the 10x10 blocks whose source pixels may lie in the changed rectangle; a step
    with nothing new inked costs a copy. tests/test_runtime_vision.py checks it against `canonical_image`.
    """

    def __init__(self, style) -> None:
        self.style = style
        m = style.canonical_from_paper(PX_PER_UNIT)
        inv = cv2.invertAffineTransform(m)
        self._inv = tuple(float(v) for v in inv.ravel())
        # one 4-channel uint8 warp of the source coordinates' bytes (x, y as little-endian int16; the border
        # 0xFFFF = -1 outside the view): read back it is an exact map for cv2.remap (-1 reads its border, 0)
        w = cv2.warpAffine(_index_planes(), m, (RECT_PX, RECT_PX), flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP,
                           borderValue=(255, 255, 255, 255))
        self._map = w.view("<i2")  # [280, 280, 2] source (x, y) of each canonical sample
        self._counts = np.zeros((CANVAS, CANVAS), np.uint8)  # inked samples of each canonical pixel

    def image(self, ink: np.ndarray, changed: tuple[int, int, int, int] | None = None) -> np.ndarray:
        """28x28 float32 as `canonical_image(ink, style)`. ``changed``: (r0, r1, c0, c1) paper pixels holding
        every ink sample changed since the last call (None: anything may have changed)."""
        if self.style.identity:
            return to_canvas(ink)
        box = (0, CANVAS, 0, CANVAS) if changed is None else self._dst_blocks(changed)
        if box is not None:
            b0, b1, a0, a1 = box
            back = cv2.remap(ink.view(np.uint8), self._map[b0 * 10:b1 * 10, a0 * 10:a1 * 10], None,
                             cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
            self._counts[b0:b1, a0:a1] = cv2.resize(back * np.uint8(100), (a1 - a0, b1 - b0),
                                                    interpolation=cv2.INTER_AREA)
        return self._counts.astype(np.float32) * np.float32(0.01)

    def _dst_blocks(self, changed: tuple[int, int, int, int]) -> tuple[int, int, int, int] | None:
        """Canonical pixel blocks (rows b0:b1, columns a0:a1) whose nearest source sample can lie in
        ``changed``: its corners (grown by a sample for the rounding) mapped forward, plus a margin."""
        r0, r1, c0, c1 = changed
        if r0 >= r1 or c0 >= c1:
            return None
        ss = RECT_PX // CANVAS
        m00, m01, m02, m10, m11, m12 = self._inv
        xs, ys = (c0 * ss - 1.5, c1 * ss + 0.5), (r0 * ss - 1.5, r1 * ss + 0.5)
        dx = [m00 * x + m01 * y + m02 for x in xs for y in ys]
        dy = [m10 * x + m11 * y + m12 for x in xs for y in ys]
        a0, a1 = max(int((min(dx) - 1) // ss), 0), min(int(-(-(max(dx) + 2) // ss)), CANVAS)
        b0, b1 = max(int((min(dy) - 1) // ss), 0), min(int(-(-(max(dy) + 2) // ss)), CANVAS)
        return (b0, b1, a0, a1) if a0 < a1 and b0 < b1 else None


@lru_cache(maxsize=1)
def _index_planes() -> np.ndarray:
    """[280, 280, 4] uint8: the little-endian int16 bytes of each sample's (x, y) (read-only)."""
    xy = np.stack(np.meshgrid(np.arange(RECT_PX), np.arange(RECT_PX)), axis=-1).astype("<i2")
    planes = np.ascontiguousarray(xy).view(np.uint8).copy()
    planes.flags.writeable = False
    return planes


def _warp_back(ink: np.ndarray, style) -> np.ndarray:
    """The 280x280 ink (as 0/100 uint8) mapped back into the canonical frame, nearest sample."""
    src = ink.view(np.uint8) * np.uint8(100)
    return cv2.warpAffine(src, style.canonical_from_paper(PX_PER_UNIT), (RECT_PX, RECT_PX),
                          flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP, borderValue=0)


def to_canvas(ink: np.ndarray) -> np.ndarray:
    """280x280 binary ink -> 28x28 float32 coverage in [0, 1] (INTER_AREA, the contract's resample)."""
    img = cv2.resize(ink.astype(np.float32), (CANVAS, CANVAS), interpolation=cv2.INTER_AREA)
    return np.clip(img, 0.0, 1.0).astype(np.float32)
