"""Glyphs on a page: where each of `--text 2026` (or each sample of `--count N`) goes, and telling the device.

The page's place on the board and its markers are the device's (bridge table `page_*`); how glyphs are
laid out on it (size, spacing, baseline to baseline, the jitter people have) is the writer's, from the
profile's [page] table (firmware_proto.profile.Page). Lines fill from the far edge of the page (image
top) toward the base, each line centred; every box is checked before any motion: on the page, clear
of every marker, and reachable at every point (kinematics.box_fits), or the text is refused in one line.

Before each glyph the host writes the box registers (`box_center_x`, `box_center_y`, `box_size`, one
WRITE): the device's range (the page) refuses a box off the page whatever the host computed, and any
other tool reading the table (cal-proto monitor, a second host) sees which box is being written. The
writing box of the profile goes back into them when the run ends.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, replace

import numpy as np

from firmware_proto.control_table import BRIDGE_TABLE, SCALE_0_1
from firmware_proto.link import Link
from firmware_proto.profile import Page, WritingBox
from runtime import kinematics as K
from runtime.arm import DeviceInfo
from runtime.policy import Policy
from runtime.style import Style

JITTER_CLIP = 2.0  # a jitter draw is clipped to this many standard deviations
MARKER_CLEARANCE_MM = 0.0  # a glyph box may touch a marker's edge (a box's own markers touch its corners)


class PageError(ValueError):
    """The text cannot be laid out on the page (a character that is not a digit, too long, out of reach)."""


@dataclass(frozen=True)
class Glyph:
    """One glyph's place: its character, its box on the board, and the slant added to the model's style."""

    char: str
    index: int  # position in the text
    page: int  # which sheet (0 unless --count fills more than one, with --pause)
    line: int
    box: WritingBox
    slant: float = 0.0

    def as_json(self) -> dict:
        return {"char": self.char, "index": self.index, "page": self.page, "line": self.line,
                "box": {"center_mm": [round(v, 3) for v in self.box.center_mm], "size_mm": round(self.box.size_mm, 3)},
                "slant": round(self.slant, 5)}


def page_of(info: DeviceInfo, layout: Page | None) -> Page:
    """The device's page with the layout keys of the profile's [page] (`layout`), or PageError."""
    if info.page is None:
        raise PageError(f"the device ({info.profile_name}) reports no page, only its one writing box: give its "
                        "profile a [page] table (firmware_proto/profiles/scara_hobby_v1.toml has one), or write one "
                        "sample at a time (--count 1, or --pause to change the paper between samples)")
    if layout is None:
        return info.page
    return replace(layout, center_mm=info.page.center_mm, size_mm=info.page.size_mm, marker_ids=info.page.marker_ids)


def capacity(page: Page) -> tuple[int, int]:
    """(glyphs per line, lines) the page holds at its glyph size before jitter."""
    (w, h), g, s = page.size_mm, page.glyph_mm, page.spacing_mm
    per_line = int(math.floor((w + s + 1e-9) / (g + s)))
    lines = int(math.floor((h - g + 1e-9) / page.line_mm)) + 1 if h >= g else 0
    return per_line, lines


def _jitter(rng: np.random.Generator, sd: float) -> float:
    return float(np.clip(rng.standard_normal(), -JITTER_CLIP, JITTER_CLIP)) * sd if sd > 0 else 0.0


def layout(text: str, page: Page, info: DeviceInfo, seed: int = 0, pages: int | None = 1) -> list[Glyph]:
    """Every glyph of `text` on `page` (more sheets when `pages` is None: one per page-full), or PageError
    naming the first problem. Jitter is drawn from `seed`, so a layout is reproducible."""
    bad = sorted({c for c in text if not c.isdigit()})
    if not text or bad:
        raise PageError(f"--text takes digits only (0-9), got {text!r}" + (f": {''.join(bad)!r} cannot be written"
                                                                         if bad else ""))
    per_line, lines = capacity(page)
    per_page = per_line * lines
    if per_page == 0:
        raise PageError(f"the page ({page.size_mm[0]:g} x {page.size_mm[1]:g} mm) holds no glyph of "
                        f"{page.glyph_mm:g} mm")
    if pages is not None and len(text) > per_page * pages:
        raise PageError(f"{len(text)} glyphs do not fit the page: it holds {per_page} ({per_line} per line x {lines} "
                        f"line{'s' * (lines > 1)}) of {page.glyph_mm:g} mm; shorten the text, shrink [page] glyph_mm, "
                        "or pass --pause to change the paper between pages")
    rng = np.random.default_rng(seed)
    out = []
    for i, ch in enumerate(text):
        sheet, k = divmod(i, per_page)
        line, col = divmod(k, per_line)
        on_line = min(per_line, len(text) - (sheet * per_page + line * per_line))
        out.append(_place(ch, i, sheet, line, col, on_line, page, info, rng))
    return out


def _place(ch: str, i: int, sheet: int, line: int, col: int, on_line: int, page: Page, info: DeviceInfo,
           rng: np.random.Generator) -> Glyph:
    x0, y0, x1, y1 = page.bounds_mm
    g, s = page.glyph_mm, page.spacing_mm
    size = g * (1.0 + _jitter(rng, page.jitter_size))
    lift = _jitter(rng, page.jitter_baseline_mm)
    slant = _jitter(rng, page.jitter_slant)
    left = (x0 + x1) / 2 - (on_line * g + (on_line - 1) * s) / 2  # the line is centred on the page
    cx = left + col * (g + s) + g / 2
    cy = y1 - line * page.line_mm - min(page.line_mm, y1 - y0) / 2 + lift  # centred in its line's band
    # jitter may not push a box off the sheet: pull it back in (the device would refuse it otherwise)
    half = size / 2
    cx = min(max(cx, x0 + half), x1 - half)
    cy = min(max(cy, y0 + half), y1 - half)
    box = replace(info.box, center_mm=(cx, cy), size_mm=size)
    where = f"glyph {i} ({ch!r}, line {line + 1}, box centre ({cx:.1f}, {cy:.1f}) mm, {size:.1f} mm)"
    for mid, corners in info.markers_mm.items():
        if _overlap(box, corners):
            raise PageError(f"{where} covers marker {mid}: fewer glyphs per line, a smaller glyph_mm or more "
                            "spacing_mm in the profile's [page]")
    why = K.box_fits(info.geom, box)
    if why:
        raise PageError(f"{where} is out of the arm's reach ({why.split(': ', 1)[-1]}); shorten the text or "
                        "move/shrink the profile's [page]")
    return Glyph(ch, i, sheet, line, box, slant)


def _overlap(box: WritingBox, corners: list[tuple[float, float]]) -> bool:
    (bx0, by0), (bx1, by1) = box.paper_to_board(0, 28), box.paper_to_board(28, 0)
    xs, ys = [c[0] for c in corners], [c[1] for c in corners]
    m = MARKER_CLEARANCE_MM
    return min(xs) - m < bx1 and bx0 < max(xs) + m and min(ys) - m < by1 and by0 < max(ys) + m


def write_box(link: Link, box: WritingBox) -> None:
    """Tell the device the box being written (one WRITE of the three box registers; a box off the page comes
    back as the device's range error)."""
    vals = (box.center_mm[0], box.center_mm[1], box.size_mm)
    names = ("box_center_x", "box_center_y", "box_size")
    data = b"".join(BRIDGE_TABLE[n].encode(int(round(v * SCALE_0_1))) for n, v in zip(names, vals, strict=True))
    link.write(link.bridge_id, BRIDGE_TABLE["box_center_x"].address, data)


class _SlantedStyle:
    """The model's style distribution with a page's slant added to every draw (the same rng draws, so a
    seed gives the same model style with or without a page)."""

    def __init__(self, dist, slant: float) -> None:
        self.dist, self.slant = dist, slant

    def sample(self, rng: np.random.Generator) -> Style:
        st = self.dist.sample(rng) if self.dist is not None else Style()
        return Style(st.log_height, st.slant + self.slant, st.log_width)

    def as_metadata(self) -> dict:
        meta = self.dist.as_metadata() if self.dist is not None else {}
        return {**meta, "page_slant": self.slant}


def slanted(policy: Policy, slant: float) -> Policy:
    """`policy` writing with `slant` added to its style (itself when slant is 0)."""
    if slant == 0.0:
        return policy
    p = copy.copy(policy)
    p.info = replace(policy.info, style=_SlantedStyle(policy.info.style, slant))
    return p
