"""The marker sheet to print: the profile's four ArUco markers around its writing box, 1:1 in mm, as SVG.

The sheet is laid with its top edge away from the arm's base and its box centre at the profile's
`writing_box.center_mm` (board frame, docs/contracts.md). It carries the box outline, a cross at the
shoulder axis when that falls on the page (so the sheet can be laid by eye), and a 50 mm scale bar to
check that the printer kept the scale (print at 100 %, no "fit to page"). Marker cells come from OpenCV's
own dictionary (`cv2.aruco.generateImageMarker`), so what is printed is what the vision path looks for.
"""

from __future__ import annotations

import cv2
import numpy as np

from firmware_proto.profile import WritingBox

PAGES_MM = {"a4": (210.0, 297.0), "letter": (215.9, 279.4), "a5": (148.0, 210.0)}
SCALE_BAR_MM = 50.0


class SheetError(ValueError):
    """The markers and box do not fit the page, or the dictionary is unknown."""


def marker_cells(dictionary: str, marker_id: int) -> np.ndarray:
    """The marker as a bool grid of cells, border included (True = black), e.g. 6 x 6 for a 4x4 dictionary."""
    if not hasattr(cv2.aruco, dictionary):
        raise SheetError(f"unknown ArUco dictionary {dictionary!r} in [writing_box] marker_dict; use e.g. DICT_4X4_50")
    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary))
    n = d.markerSize + 2
    img = cv2.aruco.generateImageMarker(d, int(marker_id), n, borderBits=1)
    return img < 128


def sheet_origin(box: WritingBox, page_mm: tuple[float, float]) -> tuple[float, float]:
    """The board point (mm) at the page's top-left corner: the box centre sits at the page centre."""
    cx, cy = box.center_mm
    return cx - page_mm[0] / 2, cy + page_mm[1] / 2


def board_to_sheet(box: WritingBox, page_mm: tuple[float, float], bx: float, by: float) -> tuple[float, float]:
    """Board mm -> page mm (x right, y down the page = toward the base)."""
    ox, oy = sheet_origin(box, page_mm)
    return bx - ox, oy - by


def _f(v: float) -> str:
    return f"{v:.3f}".rstrip("0").rstrip(".")


def marker_sheet_svg(box: WritingBox, page: str = "a4", label: str = "") -> str:
    """The sheet as SVG text (width/height in mm, viewBox in mm: 1 user unit = 1 mm)."""
    if page not in PAGES_MM:
        raise SheetError(f"unknown page {page!r}; known: {', '.join(PAGES_MM)}")
    w, h = PAGES_MM[page]
    out = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{_f(w)}mm" height="{_f(h)}mm" '
           f'viewBox="0 0 {_f(w)} {_f(h)}">',
           f"<title>cal-robot marker sheet {label}: print at 100 % scale</title>",
           f'<rect x="0" y="0" width="{_f(w)}" height="{_f(h)}" fill="white"/>']
    for mid, corners in box.marker_corners_mm().items():
        pts = [board_to_sheet(box, (w, h), x, y) for x, y in corners]
        if min(p[0] for p in pts) < 0 or max(p[0] for p in pts) > w or min(p[1] for p in pts) < 0 or \
                max(p[1] for p in pts) > h:
            raise SheetError(f"marker {mid} falls off the {page} page; use a larger page")
        x0, y0 = pts[0]  # printed top-left
        cells = marker_cells(box.marker_dict, mid)
        c = box.marker_size_mm / cells.shape[0]
        out.append(f'<g id="marker-{mid}" fill="black" stroke="none">')
        for r, col in zip(*np.nonzero(cells), strict=True):
            out.append(f'<rect x="{_f(x0 + col * c)}" y="{_f(y0 + r * c)}" width="{_f(c)}" height="{_f(c)}"/>')
        out.append("</g>")
    bx = [board_to_sheet(box, (w, h), x, y) for x, y in box.corners_mm()]
    out.append('<polygon id="box" fill="none" stroke="#999999" stroke-width="0.2" points="'
               + " ".join(f"{_f(x)},{_f(y)}" for x, y in bx) + '"/>')
    sx, sy = board_to_sheet(box, (w, h), 0.0, 0.0)
    if 0 <= sx <= w and 0 <= sy <= h:  # the shoulder axis on the page: lay the sheet with this cross on it
        out.append(f'<path id="shoulder" fill="none" stroke="black" stroke-width="0.3" d="M {_f(sx - 5)} {_f(sy)} '
                   f'h 10 M {_f(sx)} {_f(sy - 5)} v 10"/>')
    out.append(f'<path id="scale-bar" fill="none" stroke="black" stroke-width="0.5" d="M 10 {_f(h - 10)} '
               f'h {_f(SCALE_BAR_MM)}"/>')
    out.append(f'<text x="10" y="{_f(h - 13)}" font-size="3" font-family="sans-serif">{_f(SCALE_BAR_MM)} mm '
               f'(check with a ruler); box {_f(box.size_mm)} mm, markers {_f(box.marker_size_mm)} mm '
               f'{box.marker_dict} ids {list(box.marker_ids)}; top edge away from the arm</text>')
    out.append("</svg>")
    return "\n".join(out) + "\n"
