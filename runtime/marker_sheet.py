"""The marker sheet to print: the profile's four ArUco markers around its writing box, 1:1 in mm (SVG or PDF).

The sheet is laid with its top edge away from the arm's base and its box centre at the profile's
`writing_box.center_mm` (board frame, docs/contracts.md). It carries the box outline, a cross at the
shoulder axis when that falls on the page (so the sheet can be laid by eye), and a 50 mm scale bar to
check that the printer kept the scale (print at 100 %, no "fit to page"). Marker cells come from OpenCV's
own dictionary (`cv2.aruco.generateImageMarker`), so what is printed is what the vision path looks for.
`sheet()` lays everything out once; the writers (by file extension, as python-can picks log writers)
only draw it: `.svg` here, `.pdf` through fpdf2 (`pip install fpdf2`; it is not in the base install).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from firmware_proto.atomic import atomic_path, atomic_write_text
from firmware_proto.profile import WritingBox

PAGES_MM = {"a4": (210.0, 297.0), "letter": (215.9, 279.4), "a5": (148.0, 210.0)}
SCALE_BAR_MM = 50.0
BOX_GREY = 0.6  # the box outline's grey level (0 black .. 1 white): visible, never mistaken for ink


class SheetError(ValueError):
    """The markers and box do not fit the page, the dictionary is unknown, or the format is not known."""


@dataclass
class Sheet:
    """Everything on the page, page mm (x right, y down the page = toward the base)."""

    size_mm: tuple[float, float]
    cells: dict[int, list[tuple[float, float, float]]] = field(default_factory=dict)  # id -> black (x, y, side)
    box: list[tuple[float, float]] = field(default_factory=list)  # outline corners
    shoulder: tuple[float, float] | None = None  # the cross, when on the page
    caption: str = ""


def marker_cells(dictionary: str, marker_id: int) -> np.ndarray:
    """The marker as a bool grid of cells, border included (True = black), e.g. 6 x 6 for a 4x4 dictionary."""
    if not hasattr(cv2.aruco, dictionary):
        raise SheetError(f"unknown ArUco dictionary {dictionary!r} in [writing_box] marker_dict; use e.g. DICT_4X4_50")
    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary))
    n = d.markerSize + 2
    img = cv2.aruco.generateImageMarker(d, int(marker_id), n, borderBits=1)
    return img < 128


def board_to_sheet(box: WritingBox, page_mm: tuple[float, float], bx: float, by: float) -> tuple[float, float]:
    """Board mm -> page mm: the box centre sits at the page centre."""
    cx, cy = box.center_mm
    return bx - (cx - page_mm[0] / 2), (cy + page_mm[1] / 2) - by


def sheet(box: WritingBox, page: str = "a4", label: str = "") -> Sheet:
    if page not in PAGES_MM:
        raise SheetError(f"unknown page {page!r}; known: {', '.join(PAGES_MM)}")
    w, h = PAGES_MM[page]
    out = Sheet((w, h))
    for mid, corners in box.marker_corners_mm().items():
        pts = np.array([board_to_sheet(box, (w, h), x, y) for x, y in corners])
        if pts.min() < 0 or pts[:, 0].max() > w or pts[:, 1].max() > h:
            raise SheetError(f"marker {mid} falls off the {page} page; use a larger page")
        x0, y0 = pts[0]  # printed top-left
        cells = marker_cells(box.marker_dict, mid)
        c = box.marker_size_mm / cells.shape[0]
        rows, cols = np.nonzero(cells)
        out.cells[mid] = [(float(x0 + col * c), float(y0 + r * c), c) for r, col in zip(rows, cols, strict=True)]
    out.box = [board_to_sheet(box, (w, h), x, y) for x, y in box.corners_mm()]
    sx, sy = board_to_sheet(box, (w, h), 0.0, 0.0)
    out.shoulder = (sx, sy) if 0 <= sx <= w and 0 <= sy <= h else None
    out.caption = (f"cal-robot {label}: {SCALE_BAR_MM:g} mm bar (check with a ruler); box {box.size_mm:g} mm, "
                   f"markers {box.marker_size_mm:g} mm {box.marker_dict} ids {list(box.marker_ids)}; "
                   "top edge away from the arm")
    return out


def _f(v: float) -> str:
    return f"{v:.3f}".rstrip("0").rstrip(".")


def to_svg(s: Sheet) -> str:
    """SVG text (width/height in mm, viewBox in mm: 1 user unit = 1 mm)."""
    w, h = s.size_mm
    g = int(round(255 * BOX_GREY))
    out = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{_f(w)}mm" height="{_f(h)}mm" '
           f'viewBox="0 0 {_f(w)} {_f(h)}">',
           "<title>cal-robot marker sheet: print at 100 % scale</title>",
           f'<rect x="0" y="0" width="{_f(w)}" height="{_f(h)}" fill="white"/>']
    for mid, cells in s.cells.items():
        out.append(f'<g id="marker-{mid}" fill="black" stroke="none">')
        out += [f'<rect x="{_f(x)}" y="{_f(y)}" width="{_f(c)}" height="{_f(c)}"/>' for x, y, c in cells]
        out.append("</g>")
    out.append(f'<polygon id="box" fill="none" stroke="#{g:02x}{g:02x}{g:02x}" stroke-width="0.2" points="'
               + " ".join(f"{_f(x)},{_f(y)}" for x, y in s.box) + '"/>')
    if s.shoulder is not None:
        sx, sy = s.shoulder
        out.append(f'<path id="shoulder" fill="none" stroke="black" stroke-width="0.3" d="M {_f(sx - 5)} {_f(sy)} '
                   f'h 10 M {_f(sx)} {_f(sy - 5)} v 10"/>')
    out.append(f'<path id="scale-bar" fill="none" stroke="black" stroke-width="0.5" d="M 10 {_f(h - 10)} '
               f'h {_f(SCALE_BAR_MM)}"/>')
    out.append(f'<text x="10" y="{_f(h - 13)}" font-size="3" font-family="sans-serif">{s.caption}</text>')
    out.append("</svg>")
    return "\n".join(out) + "\n"


def write_pdf(s: Sheet, path: Path) -> None:
    """The same sheet as a one-page PDF in mm, through fpdf2."""
    try:
        from fpdf import FPDF
    except ImportError:
        raise SheetError("a PDF sheet needs fpdf2 (pip install fpdf2); or write the sheet as .svg") from None
    w, h = s.size_mm
    pdf = FPDF(unit="mm", format=(w, h))
    pdf.set_auto_page_break(False)
    pdf.set_margin(0)
    pdf.add_page()
    pdf.set_fill_color(0)
    for cells in s.cells.values():
        for x, y, c in cells:
            pdf.rect(x, y, c, c, style="F")
    g = int(round(255 * BOX_GREY))
    pdf.set_draw_color(g)
    pdf.set_line_width(0.2)
    pdf.polygon(s.box, style="D")
    pdf.set_draw_color(0)
    if s.shoulder is not None:
        sx, sy = s.shoulder
        pdf.set_line_width(0.3)
        pdf.line(sx - 5, sy, sx + 5, sy)
        pdf.line(sx, sy - 5, sx, sy + 5)
    pdf.set_line_width(0.5)
    pdf.line(10, h - 10, 10 + SCALE_BAR_MM, h - 10)
    pdf.set_font("helvetica", size=8)
    pdf.text(10, h - 13, s.caption)
    with atomic_path(path, suffix=".pdf") as tmp:
        pdf.output(str(tmp))


def write_sheet(path: str | Path, box: WritingBox, page: str = "a4", label: str = "") -> None:
    """The sheet to `path`, in the format its extension names (.svg, .pdf); atomic."""
    path = Path(path)
    s = sheet(box, page, label)
    ext = path.suffix.lower()
    if ext == ".svg":
        atomic_write_text(path, to_svg(s))
    elif ext == ".pdf":
        write_pdf(s, path)
    else:
        raise SheetError(f"cannot write a sheet as {ext or 'a file without extension'}: use .svg or .pdf")
