"""--export with --text (or --count on a page): one file for the whole page, for the formats a plotter reads.

`.svg` and `.gcode` / `.nc` get one page file: every glyph's strokes (runtime/exports.py `Trajectory.strokes`,
the model's own path) placed where its box was on the page, in mm, the page's top-left corner the SVG origin
and its bottom-left corner the G-code origin. `.npz` (stroke-3, one sketch per file) and `.json` (one sample's
record, what --replay reads) stay one file per glyph (FILE_iii.EXT), as with --count.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from firmware_proto.atomic import atomic_write_text
from firmware_proto.profile import Page, WritingBox
from runtime.exports import GcodeStyle, Trajectory, gcode_style

PAGE_SUFFIXES = (".svg", ".gcode", ".nc")


def _page_strokes(glyphs: list[tuple[Trajectory, WritingBox]], page: Page) -> list[tuple[np.ndarray, float]]:
    """Each stroke of each glyph as [n, 2] page mm (x right, y down from the page's top-left) and its width mm."""
    x0, _, _, y1 = page.bounds_mm
    out = []
    for tr, box in glyphs:
        for st in tr.strokes():
            xy = np.array([box.paper_to_board(x, y) for x, y in st[:, :2]])
            mm = np.column_stack([xy[:, 0] - x0, y1 - xy[:, 1]])
            width = float(np.mean([tr.pen.width_px(z) for z in st[1:, 2]])) * box.mm_per_unit
            out.append((mm, width))
    return out


def write_page_svg(glyphs: list[tuple[Trajectory, WritingBox]], page: Page, path: Path, text: str) -> None:
    w, h = page.size_mm
    lines = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{w:g}mm" height="{h:g}mm" viewBox="0 0 {w:g} {h:g}">',
             f'<title>cal-robot page "{text}"</title>',
             '<g fill="none" stroke="black" stroke-linecap="round" stroke-linejoin="round">']
    for mm, width in _page_strokes(glyphs, page):
        d = " ".join(f"{'M' if j == 0 else 'L'}{x:.3f},{y:.3f}" for j, (x, y) in enumerate(mm))
        lines.append(f'<path d="{d}" stroke-width="{width:.3f}"/>')
    lines += ["</g>", "</svg>", ""]
    atomic_write_text(path, "\n".join(lines))


def write_page_gcode(glyphs: list[tuple[Trajectory, WritingBox]], page: Page, path: Path, text: str,
                     style: GcodeStyle, speed_mm_s: float) -> None:
    """GRBL as runtime/exports.write_gcode writes one glyph, for the whole page (Y up from its bottom edge)."""
    h = page.size_mm[1]
    feed = style.feed_mm_min or speed_mm_s * 60.0
    up = f"G0 Z{style.z_up_mm:.3f}" if style.pen == "z" else "M5"
    down = f"G1 Z{style.z_down_mm:.3f} F{feed:.0f}" if style.pen == "z" else f"M3 S{style.m3_s}"
    strokes = _page_strokes(glyphs, page)
    body, dist = [up], 0.0
    for mm, _ in strokes:
        body += [f"G0 X{mm[0, 0]:.3f} Y{h - mm[0, 1]:.3f}", down]
        body += [f"G1 X{x:.3f} Y{h - y:.3f} F{feed:.0f}" for x, y in mm[1:]]
        body.append(up)
        dist += sum(math.dist(a, b) for a, b in zip(mm[:-1], mm[1:], strict=True))
    body += ["G0 X0 Y0", "M2"]
    head = [f'; cal-robot page "{text}": {len(glyphs)} glyphs, {len(strokes)} strokes, {dist:.1f} mm inked',
            f"; time estimate: {dist / feed * 60.0:.1f} s of drawing at F{feed:.0f} mm/min (plus G0 travel)",
            f"; page: X 0..{page.size_mm[0]:g} Y 0..{h:g} mm, origin bottom-left; pen by "
            f"{'Z' if style.pen == 'z' else 'M3 S / M5'}", "G21", "G90"]
    atomic_write_text(path, "\n".join(head + body) + "\n")


def export_page(paths: list[Path], glyphs: list[tuple[Trajectory, WritingBox]], page: Page, text: str,
                speed_mm_s: float, profile: str | Path | None = None) -> list[Path]:
    """The page files of `paths` (the .svg / .gcode ones); returns those written."""
    out = []
    for p in paths:
        suffix = p.suffix.lower()
        if suffix == ".svg":
            write_page_svg(glyphs, page, p, text)
        elif suffix in (".gcode", ".nc"):
            write_page_gcode(glyphs, page, p, text, gcode_style(profile), speed_mm_s)
        else:
            continue
        out.append(p)
    return out
