"""The whiteboard: an ink raster at 10 px/mm over the writing box (or the page, when the profile has one)
plus a margin.

Ink is laid along the *simulated* tip path (what the pen actually did, not what it was told),
only while the brush is below its contact height, as anti-aliased round-capped strokes of
width `Pen.width_px(z) * mm_per_unit` mm. The raster holds ink coverage (uint8, 255 = fully
inked); colours, paper texture and lighting are the camera's business.

The tip is sampled every physics step; samples are merged into straight segments while the path
stays within CHORD_TOL_PX (0.03 mm) of the chord, so the per-step cost is a few multiplications
and the number of (costly) thick anti-aliased lines follows the path's curvature, not its length.
"""

from __future__ import annotations

import cv2
import numpy as np

from firmware_proto.profile import PAPER_SIZE, DeviceProfile, WritingBox

PX_PER_MM = 10.0
MARGIN_MM = 22.0  # room for the corner markers (and their quiet zone) around the box
MIN_STEP_PX = 1.5  # samples closer than this to the segment start only extend it
MAX_SEGMENT_PX = 40.0  # longest merged segment (4 mm)
CHORD_TOL_PX = 0.3  # merge while the path stays this close to the chord (0.03 mm)
_SHIFT = 4  # cv2 fixed-point fractional bits
_ONE = 1 << _SHIFT


class Whiteboard:
    """Ink coverage over the box (or page) + margin. Pixel (r, c) centre = board mm via `px_to_mm`."""

    def __init__(self, profile: DeviceProfile) -> None:
        self.profile = profile
        box = profile.box
        x0, y0 = box.paper_to_board(0, PAPER_SIZE)
        x1, y1 = box.paper_to_board(PAPER_SIZE, 0)
        if profile.page is not None:
            px0, py0, px1, py1 = profile.page.bounds_mm
            x0, y0, x1, y1 = min(x0, px0), min(y0, py0), max(x1, px1), max(y1, py1)
        self.x0_mm, self.y_top_mm = x0 - MARGIN_MM, y1 + MARGIN_MM  # board mm of the raster's top-left corner
        self.width_px = int(round((x1 - x0 + 2 * MARGIN_MM) * PX_PER_MM))
        self.height_px = int(round((y1 - y0 + 2 * MARGIN_MM) * PX_PER_MM))
        self.ink = np.zeros((self.height_px, self.width_px), np.uint8)
        self.mm_per_unit = box.mm_per_unit
        self._pen = profile.pen
        pen = profile.pen
        self._contact = pen.contact_z
        self._inv_contact = 1.0 / pen.contact_z
        scale = self.mm_per_unit * PX_PER_MM  # paper px -> raster px
        self._w0 = pen.width_at_contact_px * scale
        self._dw = (pen.width_at_zero_px - pen.width_at_contact_px) * scale
        self._pending: list[tuple[int, int, int, int, int]] = []
        self._last: tuple[float, float, int] | None = None  # last emitted point (px) and thickness
        self._tail: tuple[float, float] | None = None  # newest sample not yet emitted
        self._dir: tuple[float, float] | None = None  # unit direction of the open segment
        self._along = 0.0  # furthest progress along it
        self.inked_samples = 0
        self.max_inked_z = -1.0  # highest brush height at which ink was laid (checker invariant)

    # ---- geometry ----------------------------------------------------------------------------
    def mm_to_px(self, x_mm: float, y_mm: float) -> tuple[float, float]:
        """Board mm -> raster (col, row) in continuous pixel coordinates (pixel centres at +0.5)."""
        return (x_mm - self.x0_mm) * PX_PER_MM, (self.y_top_mm - y_mm) * PX_PER_MM

    def px_to_mm(self, col: float, row: float) -> tuple[float, float]:
        return self.x0_mm + col / PX_PER_MM, self.y_top_mm - row / PX_PER_MM

    def box_px(self, box: WritingBox | None = None) -> tuple[int, int, int]:
        """(col0, row0, size) of the writing box (default: the profile's) inside the raster."""
        box = box or self.profile.box
        c0, r0 = self.mm_to_px(*box.paper_to_board(0, 0))
        return int(round(c0)), int(round(r0)), int(round(box.size_mm * PX_PER_MM))

    # ---- inking --------------------------------------------------------------------------------
    # C901: the per-sample inking hot path; its merge rules (dot, direction, chord, close) share locals on purpose
    def sample(self, x_mm: float, y_mm: float, z: float) -> None:  # noqa: C901
        """One simulated tip sample with the brush at height z (called only while it touches).

        Consecutive samples are merged into one straight segment while every one of them stays within
        CHORD_TOL_PX of the segment's line and moves forward along it (and the width holds): a thick
        anti-aliased cv2.line costs about the same whatever its length, so few long segments are what
        keeps inking cheap, and checking each sample against the same line bounds the error.
        """
        if z >= self._contact:
            self.lift()
            return
        press = (self._contact - (z if z > 0.0 else 0.0)) * self._inv_contact
        th = int(self._w0 + press * self._dw + 0.5) or 1
        c = (x_mm - self.x0_mm) * PX_PER_MM
        r = (self.y_top_mm - y_mm) * PX_PER_MM
        self.inked_samples += 1
        if z > self.max_inked_z:
            self.max_inked_z = z
        last = self._last
        if last is None:  # touch-down: a dot
            self._pending.append((int(c * _ONE), int(r * _ONE), int(c * _ONE), int(r * _ONE), th))
            self._last = (c, r, th)
            self._tail = None
            self._dir = None
            return
        lc, lr, lth = last
        dc, dr = c - lc, r - lr
        if th == lth:
            u = self._dir
            if u is None:
                d2 = dc * dc + dr * dr
                if d2 < MIN_STEP_PX * MIN_STEP_PX:
                    self._tail = (c, r)
                    return
                d = d2 ** 0.5
                self._dir = (dc / d, dr / d)
                self._along = d
                self._tail = (c, r)
                return
            along = dc * u[0] + dr * u[1]
            off = dc * u[1] - dr * u[0]
            if -CHORD_TOL_PX <= off <= CHORD_TOL_PX and self._along - CHORD_TOL_PX <= along <= MAX_SEGMENT_PX:
                if along > self._along:
                    self._along = along
                self._tail = (c, r)
                return
        tail = self._tail
        if tail is not None:  # close the segment at the previous sample, then carry on from there
            tc, tr_ = tail
            self._pending.append((int(lc * _ONE), int(lr * _ONE), int(tc * _ONE), int(tr_ * _ONE), lth))
            lc, lr = tc, tr_
        self._pending.append((int(lc * _ONE), int(lr * _ONE), int(c * _ONE), int(r * _ONE), th))
        self._last = (c, r, th)
        self._tail = None
        self._dir = None
        if len(self._pending) > 512:
            self.flush()

    def lift(self) -> None:
        """The brush left the board: close the stroke at the newest sample."""
        if self._last is not None and self._tail is not None:
            lc, lr, lth = self._last
            c, r = self._tail
            self._pending.append((int(lc * _ONE), int(lr * _ONE), int(c * _ONE), int(r * _ONE), lth))
        self._last = None
        self._tail = None

    def flush(self) -> None:
        """Draw pending segments (including the open stroke's newest sample) into the raster."""
        pend = self._pending
        if self._last is not None and self._tail is not None:
            lc, lr, lth = self._last
            c, r = self._tail
            pend.append((int(lc * _ONE), int(lr * _ONE), int(c * _ONE), int(r * _ONE), lth))
            self._last = (c, r, lth)
            self._tail = None
            self._dir = None
        ink = self.ink
        for c0, r0, c1, r1, th in pend:
            # colour 255 alpha-blends monotonically: overlapping strokes only ever add coverage
            cv2.line(ink, (c0, r0), (c1, r1), 255, th, cv2.LINE_AA, _SHIFT)
        pend.clear()

    def clear(self) -> None:
        self.flush()
        self.ink[:] = 0

    # ---- views ---------------------------------------------------------------------------------
    def coverage(self) -> np.ndarray:
        """Ink coverage in [0, 1] over the whole raster (float32), pending strokes drawn first."""
        self.flush()
        return self.ink.astype(np.float32) / 255.0

    def box_coverage(self, box: WritingBox | None = None) -> np.ndarray:
        """Ink coverage of a writing box only (default: the profile's), 10 px per mm, row 0 = paper y 0 (far
        from the base)."""
        self.flush()
        c0, r0, n = self.box_px(box)
        return self.ink[r0:r0 + n, c0:c0 + n].astype(np.float32) / 255.0

    def paper28(self, box: WritingBox | None = None) -> np.ndarray:
        """A box resampled to the 28x28 paper frame (INTER_AREA), 1 = ink: the contract's W(.) done exactly."""
        return cv2.resize(self.box_coverage(box), (int(PAPER_SIZE), int(PAPER_SIZE)), interpolation=cv2.INTER_AREA)

    def snapshot(self) -> np.ndarray:
        """A copy of the coverage raster (uint8), for the camera and the recorder."""
        self.flush()
        return self.ink.copy()
