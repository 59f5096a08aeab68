"""The camera check: find the four markers, rectify the box and its markers, draw the box, measure the fit.

`check_frame` maps the markers' 16 corners (undistorted with the profile's lens when it has one) to the
sheet by one homography and reports how far each corner lands from where the sheet has it (mm): a flat
sheet seen through a well-corrected lens fits to a fraction of a millimetre; an uncorrected lens, a
sheet not flat, or a wrong marker size shows up as millimetres. The view is board-aligned at
VIEW_PX_PER_MM with the box outline and the expected marker outlines drawn on it.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from firmware_proto.profile import WritingBox
from runtime.vision import BoardVision, Lens, VisionError

VIEW_PX_PER_MM = 5.0
MARGIN_MM = 8.0  # shown around the markers


@dataclass
class CheckResult:
    view: np.ndarray  # BGR, board-aligned, box drawn
    seen: tuple[int, ...]
    residual_mm: float  # RMS of the marker corners after the homography
    max_mm: float
    lens: bool


def _view_frame(box: WritingBox) -> tuple[float, float, int, int]:
    """Board mm of the view's top-left and its size in px."""
    pts = np.concatenate([np.array(c) for c in box.marker_corners_mm().values()])
    x0, y1 = pts[:, 0].min() - MARGIN_MM, pts[:, 1].max() + MARGIN_MM
    w = pts[:, 0].max() - pts[:, 0].min() + 2 * MARGIN_MM
    h = pts[:, 1].max() - pts[:, 1].min() + 2 * MARGIN_MM
    return x0, y1, int(round(w * VIEW_PX_PER_MM)), int(round(h * VIEW_PX_PER_MM))


def board_homography(box: WritingBox, found: dict[int, np.ndarray]) -> tuple[np.ndarray, float, float]:
    """Image px -> board mm homography from the markers found, and the RMS / max residual in mm."""
    layout = box.marker_corners_mm()
    src = np.concatenate([found[i] for i in sorted(found)])
    dst = np.concatenate([np.array(layout[i]) for i in sorted(found)])
    H, _ = cv2.findHomography(src, dst, 0)
    if H is None:
        raise VisionError("the markers found do not give a homography; point the camera at the whole sheet")
    err = np.linalg.norm(cv2.perspectiveTransform(src[None], H)[0] - dst, axis=1)
    return H, float(np.sqrt((err ** 2).mean())), float(err.max())


def check_frame(frame: np.ndarray, box: WritingBox, lens: Lens | None) -> CheckResult:
    """Raises VisionError (one line naming the missing marker ids) unless all four markers are seen."""
    bv = BoardVision(box, lens=lens)
    grey = bv.undistort(frame if frame.ndim == 2 else cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY))
    found = bv.find_markers(grey)
    missing = [i for i in box.marker_ids if i not in found]
    if missing:
        raise VisionError(f"markers {missing} not found (saw {sorted(found)}) of {box.marker_dict}; light the "
                          "sheet evenly, keep all four corners in view, or print the sheet again (cal-proto sheet)")
    H, rms, mx = board_homography(box, found)
    x0, y1, w, h = _view_frame(box)
    s = VIEW_PX_PER_MM
    to_view = np.array([[s, 0, -x0 * s], [0, -s, y1 * s], [0, 0, 1]]) @ H  # board mm -> view px (y down)
    view = cv2.cvtColor(cv2.warpPerspective(grey, to_view, (w, h), flags=cv2.INTER_LINEAR), cv2.COLOR_GRAY2BGR)

    def px(pts) -> np.ndarray:
        p = np.array(pts, float)
        return np.round(np.stack([(p[:, 0] - x0) * s, (y1 - p[:, 1]) * s], 1)).astype(np.int32)

    for corners in box.marker_corners_mm().values():
        cv2.polylines(view, [px(corners)], True, (255, 160, 0), 1, cv2.LINE_AA)
    cv2.polylines(view, [px(box.corners_mm())], True, (0, 200, 0), 2, cv2.LINE_AA)
    cv2.putText(view, f"markers {len(found)}/4  fit {rms:.2f} mm rms  lens {'calibrated' if lens else 'raw'}",
                (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 255), 1, cv2.LINE_AA)
    return CheckResult(view, tuple(sorted(found)), rms, mx, lens is not None)
