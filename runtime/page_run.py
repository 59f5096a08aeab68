"""cal-runtime's page runs: `--text 2026` and `--count N` write each glyph in its own box on the page
(runtime/page.py), `--pause` waits for Enter between pages; per-glyph outputs plus one page image.

Without a page on the device, `--count N` (N > 1) needs `--pause` (a fresh sheet per sample) or
`--overwrite`: samples are never piled into one box silently.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import TextIO

from firmware_proto.profile import DeviceProfile, load_profile
from runtime.arm import DeviceInfo
from runtime.exports import export, export_path, export_sample, from_record
from runtime.outputs import write_png
from runtime.page import Glyph, PageError, layout, page_of, slanted
from runtime.page_export import PAGE_SUFFIXES, export_page
from runtime.policy import Policy
from runtime.session import Session, simulate

PAGE_PX_PER_MM = 4.0  # the saved page image's scale


def glyph_plan(a: argparse.Namespace, info: DeviceInfo, prof: DeviceProfile | None, digit: int | None
               ) -> list[Glyph] | None:
    """The glyphs of this run, or None for the classic run (every sample in the device's writing box)."""
    if a.text is None and a.count == 1:
        return None
    text = a.text if a.text is not None else str(digit) * a.count
    if info.page is None:
        if a.text is not None and len(a.text) > 1:
            page_of(info, None)  # raises: the device has no page
        if a.pause or a.overwrite:  # a sheet per sample (or written over, as asked) in the one box
            return [Glyph(ch, i, i if a.pause else 0, 0, info.box) for i, ch in enumerate(text)]
        raise PageError(f"--count {a.count} on a device with one writing box and no page would pile the samples "
                        "into that box: pass --pause (change the paper between samples), or give the profile a [page]")
    style = (prof or load_profile()).page  # the layout keys: the profile's (the device knows only the page)
    return layout(text, page_of(info, style), info, seed=a.seed, pages=None if a.pause else 1)


def wait_for_page(n: int, stream: TextIO | None = None, say: Callable[[str], None] | None = None) -> None:
    """Block until the user presses Enter for page `n` (a fresh sheet, a wiped board)."""
    stream = stream or sys.stdin
    (say or _stderr)(f"page {n}: put in a fresh page (wipe the board), then press Enter")
    if not stream.readline():
        raise PageError(f"no input while waiting to start page {n} (stdin closed): stopping, pen up")


def _stderr(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def write_glyphs(session: Session, glyphs: list[Glyph], policy_for: Callable[[int], Policy], a: argparse.Namespace,
                 log: Callable[[str], None], prof: DeviceProfile | None = None) -> int:
    """Write every glyph closed loop in its own box; pause between pages when asked; save per-glyph
    files and, with --save, one page image per page (page_PPP.png); --export: one .svg / .gcode per page
    (runtime/page_export.py), the other formats per glyph."""
    page = None
    pages = glyphs[-1].page + 1
    sheet = page_of(session.info, (prof or load_profile()).page) if session.info.page is not None else None
    per_glyph = [p for p in a.export if p.suffix.lower() not in PAGE_SUFFIXES]
    on_page: list = []

    def finish(n: int) -> None:
        _finish_page(session, n, a.save, log)
        if sheet is not None and on_page:
            paths = [export_path(p, n, pages) for p in a.export if p.suffix.lower() in PAGE_SUFFIXES]
            text = "".join(g.char for g in glyphs if g.page == n)
            for p in export_page(paths, on_page, sheet, text, a.speed, a.profile):
                log(f"page {n}: exported {p}")
        on_page.clear()

    for g in glyphs:
        if page is not None and g.page != page:
            finish(page)
            session.home()
            session.arm.torque(False)  # a person's hands are at the board: no torque while waiting
            wait_for_page(g.page + 1)
        page = g.page
        pol = slanted(policy_for(int(g.char)), g.slant)
        seed = a.seed + g.index
        try:
            res = session.write(pol, seed, g.index, save=a.save, overwrite=a.overwrite, box=g.box,
                                context={"glyph": g.as_json()})
        finally:
            if a.save and session.last_paths:
                log(f"glyph {g.index} '{g.char}': saved {', '.join(str(p) for p in session.last_paths.values())}")
        rec = res.record
        log(f"glyph {g.index} '{g.char}' seed {seed} in box ({g.box.center_mm[0]:.1f}, {g.box.center_mm[1]:.1f}) mm "
            f"{g.box.size_mm:.1f} mm: {len(rec.steps)} points, {res.setpoints} setpoints, {rec.wall_s:.2f} s")
        ctx = session.record_context(pol, res, {"glyph": g.as_json()})
        for p in export_sample(per_glyph, rec, replace(session.info, box=g.box), a.speed, len(glyphs), ctx,
                               curve=pol.info.curve):
            log(f"  exported {p}")
        on_page.append((from_record(rec, g.box.mm_per_unit, session.info.pen, a.speed, None, pol.info.curve), g.box))
    if page is not None:
        finish(page)
    return 0


def simulate_glyphs(a: argparse.Namespace, info: DeviceInfo, prof: DeviceProfile | None,
                    policy_for: Callable[[int], Policy], log: Callable[[str], None]) -> int:
    """--text with --dry-run / --preview: every glyph planned (IK and limits) in its own box, no motion."""
    sheet = page_of(info, (prof or load_profile()).page)
    glyphs = layout(a.text, sheet, info, seed=a.seed, pages=None if a.pause else 1)
    on_page, ex = [], None
    for g in glyphs:
        pol = slanted(policy_for(int(g.char)), g.slant)
        rec, ex = simulate(pol, replace(info, box=g.box), a.seed + g.index, g.index, a.speed, ex)
        moves = [m for s in rec.steps for m in s.motions]
        log(f"glyph {g.index} '{g.char}' in box ({g.box.center_mm[0]:.1f}, {g.box.center_mm[1]:.1f}) mm "
            f"{g.box.size_mm:.1f} mm: {len(rec.steps)} points, {sum(m['setpoints'] for m in moves)} setpoints, all "
            f"within limits; motion estimate {sum(m['duration_s'] for m in moves):.2f} s")
        on_page.append((from_record(rec, g.box.mm_per_unit, info.pen, a.speed, None, pol.info.curve), g.box))
    per_glyph = [p for p in a.export if p.suffix.lower() not in PAGE_SUFFIXES]
    for (tr, _box), g in zip(on_page, glyphs, strict=True):
        for p in per_glyph:
            q = export_path(p, g.index, len(glyphs))
            export(tr, q)
            log(f"  exported {q}")
    for p in export_page([p for p in a.export if p.suffix.lower() in PAGE_SUFFIXES], on_page, sheet, a.text,
                         a.speed, a.profile):
        log(f"page: exported {p}")
    return 0


def _finish_page(session: Session, page: int, save: Path | None, log: Callable[[str], None]) -> None:
    if save is None or session.info.page is None:
        return
    img = session.page_image(session.info.page.bounds_mm, PAGE_PX_PER_MM)
    path = Path(save) / f"page_{page:03d}.png"
    write_png(path, img)
    log(f"page {page}: saved {path}")


__all__ = ["PageError", "glyph_plan", "wait_for_page", "write_glyphs"]
