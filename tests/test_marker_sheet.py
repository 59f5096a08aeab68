"""The printed marker sheet: 1:1 in mm (read back by svgelements) and detectable by OpenCV once rendered."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from firmware_proto.profile import load_profile
from runtime.marker_sheet import PAGES_MM, SheetError, board_to_sheet, marker_cells, sheet, to_svg
from tools.cal_proto.cli import main

svgelements = pytest.importorskip("svgelements")
PROFILE = load_profile()
PX_PER_MM = 8.0


def _parse(path: Path):
    return svgelements.SVG.parse(str(path), ppi=25.4)  # 1 user unit = 1 mm when ppi = 25.4


def _render(svg, size_mm: tuple[float, float]) -> np.ndarray:
    """Raster of the parsed sheet's filled black shapes at PX_PER_MM (our own rasteriser, svgelements' geometry)."""
    img = np.full((int(size_mm[1] * PX_PER_MM), int(size_mm[0] * PX_PER_MM)), 255, np.uint8)
    for el in svg.elements():
        if isinstance(el, svgelements.Rect) and el.fill is not None and el.fill.value is not None \
                and el.fill.hex == "#000000":
            x0, y0, x1, y1 = el.bbox()
            cv2.rectangle(img, (int(round(x0 * PX_PER_MM)), int(round(y0 * PX_PER_MM))),
                          (int(round(x1 * PX_PER_MM)) - 1, int(round(y1 * PX_PER_MM)) - 1), 0, -1)
    return img


def test_sheet_is_one_to_one_and_its_markers_are_where_the_profile_says(tmp_path: Path) -> None:
    out = tmp_path / "sheet.svg"
    assert main(["sheet", "--out", str(out)]) == 0
    svg = _parse(out)
    w, h = PAGES_MM["a4"]
    assert (svg.width, svg.height) == pytest.approx((w, h))
    box = PROFILE.box
    # the box outline and the 50 mm scale bar, in mm
    poly = next(e for e in svg.elements() if getattr(e, "id", None) == "box")
    x0, y0, x1, y1 = poly.bbox()
    assert (x1 - x0, y1 - y0) == pytest.approx((box.size_mm, box.size_mm), abs=1e-3)  # svgelements: mm to 5e-7
    bar = next(e for e in svg.elements() if getattr(e, "id", None) == "scale-bar")
    assert bar.bbox()[2] - bar.bbox()[0] == pytest.approx(50.0, abs=1e-3)
    # each marker group spans its layout square
    for mid, corners in box.marker_corners_mm().items():
        group = next(e for e in svg.elements() if getattr(e, "id", None) == f"marker-{mid}")
        gx0, gy0, gx1, gy1 = group.bbox()
        want = np.array([board_to_sheet(box, (w, h), x, y) for x, y in corners])
        assert (gx0, gy0) == pytest.approx(tuple(want.min(0)), abs=1e-3)
        assert (gx1, gy1) == pytest.approx(tuple(want.max(0)), abs=1e-3)
    # rendered from the parsed geometry, OpenCV finds every marker with the corners at the layout's mm
    img = _render(svg, (w, h))
    det = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, box.marker_dict)))
    corners, ids, _ = det.detectMarkers(img)
    assert ids is not None and sorted(ids.ravel().tolist()) == sorted(box.marker_ids)
    for c, i in zip(corners, ids.ravel(), strict=True):
        want = np.array([board_to_sheet(box, (w, h), x, y) for x, y in box.marker_corners_mm()[int(i)]])
        got = c.reshape(4, 2) / PX_PER_MM
        assert np.abs(got - want).max() < 2.0 / PX_PER_MM, (i, got, want)  # corner order TL, TR, BR, BL too


def test_sheet_marks_the_shoulder_and_refuses_a_page_too_small(tmp_path: Path) -> None:
    svg = to_svg(sheet(PROFILE.box))
    assert 'id="shoulder"' in svg  # the shoulder axis falls on an A4 page for the shipped profile
    with pytest.raises(SheetError, match="page"):
        sheet(PROFILE.box, page="b0")
    assert main(["sheet", "--out", str(tmp_path / "sheet.png")]) == 1


def test_sheet_command_also_writes_a_charuco_board_that_opencv_detects(tmp_path: Path, capsys) -> None:
    out, board = tmp_path / "s.svg", tmp_path / "charuco.png"
    assert main(["sheet", "--out", str(out), "--charuco", str(board)]) == 0
    from runtime.calibrate_camera import CharucoSpec

    img = cv2.imread(str(board), cv2.IMREAD_GRAYSCALE)
    spec = CharucoSpec()
    assert img.shape[1] == pytest.approx(spec.size_mm[0] * 300 / 25.4, abs=1)
    framed = cv2.copyMakeBorder(img, 60, 60, 60, 60, cv2.BORDER_CONSTANT, value=255)
    _, ids, _, _ = cv2.aruco.CharucoDetector(spec.board()).detectBoard(framed)
    assert ids is not None and len(ids) == (spec.squares[0] - 1) * (spec.squares[1] - 1)
    assert "300 dpi" in capsys.readouterr().out


def test_pdf_sheet_is_one_to_one_and_its_markers_detect(tmp_path: Path) -> None:
    """The PDF writer draws the same sheet: pypdf reads the page (A4 in pt) and its filled rectangles, which,
    rendered, OpenCV detects at the layout's mm."""
    pypdf = pytest.importorskip("pypdf")
    pytest.importorskip("fpdf")
    out = tmp_path / "sheet.pdf"
    assert main(["sheet", "--out", str(out)]) == 0
    page = pypdf.PdfReader(str(out)).pages[0]
    k = 72 / 25.4  # pt per mm
    w, h = PAGES_MM["a4"]
    assert (float(page.mediabox.width) / k, float(page.mediabox.height) / k) == pytest.approx((w, h), abs=0.01)
    ops = pypdf.generic.ContentStream(page.get_contents(), page.pdf).operations
    rects, pending = [], None
    for operands, op in ops:
        if op == b"re":
            pending = [float(v) / k for v in operands]
        elif op == b"f" and pending is not None:
            x, y, rw, rh = pending
            rects.append((x, h - y, rw, -rh))  # PDF y grows up from the page's bottom
            pending = None
    box = PROFILE.box
    cells = sum(int(np.count_nonzero(marker_cells(box.marker_dict, m))) for m in box.marker_ids)
    assert len(rects) == cells
    img = np.full((int(h * PX_PER_MM), int(w * PX_PER_MM)), 255, np.uint8)
    for x, y, rw, rh in rects:
        cv2.rectangle(img, (int(round(x * PX_PER_MM)), int(round(y * PX_PER_MM))),
                      (int(round((x + rw) * PX_PER_MM)) - 1, int(round((y + rh) * PX_PER_MM)) - 1), 0, -1)
    det = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, box.marker_dict)))
    corners, ids, _ = det.detectMarkers(img)
    assert ids is not None and sorted(ids.ravel().tolist()) == sorted(box.marker_ids)
    for c, i in zip(corners, ids.ravel(), strict=True):
        want = np.array([board_to_sheet(box, (w, h), x, y) for x, y in box.marker_corners_mm()[int(i)]])
        assert np.abs(c.reshape(4, 2) / PX_PER_MM - want).max() < 2.0 / PX_PER_MM
