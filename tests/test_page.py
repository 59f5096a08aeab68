"""Glyphs on a page (issue 19 items 0-2): the layout and its refusals, the box registers, `--text 2026` on the
emulator read back glyph by glyph, `--count 5` on one emulator (wiped between pages) against five fresh
ones, and feed hold by signals."""

from __future__ import annotations

import io
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from firmware_proto.link import DeviceStatusError, open_link
from firmware_proto.profile import DEFAULT_PROFILE, ProfileError, load_profile
from hil_sim.harness import wipe_board
from runtime import cli
from runtime.arm import device_info_from_profile
from runtime.page import PageError, capacity, layout, page_of, write_box

sys.path.insert(0, str(Path(__file__).parent))
sys.path.insert(0, str(Path(__file__).parent.parent))
from test_runtime_hil import SHIPPED, check_outputs, models  # noqa: E402,F401

from tools.demo import classify  # noqa: E402

PROFILE = load_profile()
INFO = device_info_from_profile(PROFILE)


def _profile_with(tmp_path: Path, page: str) -> Path:
    text = DEFAULT_PROFILE.read_text()
    start = text.index("[page]")
    end = text.index("[pen]")
    p = tmp_path / "arm.toml"
    p.write_text(text[:start] + page + "\n" + text[end:])
    return p


def test_layout_of_2026_on_the_shipped_page() -> None:
    page = page_of(INFO, PROFILE.page)
    assert capacity(page) == (4, 1)
    glyphs = layout("2026", page, INFO, seed=0)
    assert [g.char for g in glyphs] == list("2026")
    xs = [g.box.center_mm[0] for g in glyphs]
    assert xs == sorted(xs) and abs(sum(xs)) < 1e-6  # left to right, centred on the page
    x0, y0, x1, y1 = page.bounds_mm
    for g in glyphs:
        (bx0, by0), (bx1, by1) = g.box.paper_to_board(0, 28), g.box.paper_to_board(28, 0)
        assert x0 <= bx0 and bx1 <= x1 and y0 <= by0 and by1 <= y1
    sizes = {round(g.box.size_mm, 3) for g in glyphs}
    assert len(sizes) == 4 and all(abs(s - page.glyph_mm) <= 2.5 * page.jitter_size * page.glyph_mm for s in sizes)
    assert layout("2026", page, INFO, seed=0) == glyphs  # reproducible from the seed
    assert layout("2026", page, INFO, seed=1) != glyphs


@pytest.mark.parametrize("text, why", [("20267", "do not fit the page: it holds 4"), ("2a", "digits only"),
                                       ("", "digits only")])
def test_layout_refuses(text: str, why: str) -> None:
    with pytest.raises(PageError, match=why):
        layout(text, page_of(INFO, PROFILE.page), INFO)


def test_more_pages_only_when_asked() -> None:
    glyphs = layout("3" * 9, page_of(INFO, PROFILE.page), INFO, pages=None)
    assert [g.page for g in glyphs] == [0] * 4 + [1] * 4 + [2]


def test_a_page_out_of_reach_or_over_a_marker_is_refused(tmp_path: Path) -> None:
    head = "[page]\ncenter_mm = [0.0, 130.0]\nmarker_ids = [4, 5, 6, 7]\n"
    wide = _profile_with(tmp_path, head + "size_mm = [330.0, 56.0]\nglyph_mm = 52.0\nspacing_mm = 4.0\n")
    p = load_profile(wide)
    info = device_info_from_profile(p)
    with pytest.raises(PageError, match="out of the arm's reach"):
        layout("12345", page_of(info, p.page), info)
    tall = _profile_with(tmp_path, head + "size_mm = [220.0, 80.0]\nglyph_mm = 70.0\nspacing_mm = 0.0\n")
    p = load_profile(tall)
    info = device_info_from_profile(p)
    with pytest.raises(PageError, match="covers marker"):
        layout("123", page_of(info, p.page), info)


@pytest.mark.parametrize("page, why", [
    ("[page]\ncenter_mm = [0.0, 130.0]\nsize_mm = [250.0, 56.0]\nmarker_ids = [0, 5, 6, 7]\n", "repeat ids"),
    ("[page]\ncenter_mm = [0.0, 130.0]\nsize_mm = [250.0, 56.0]\nmarker_ids = [4, 5, 6, 7]\nglyph_size = 3\n",
     "unknown key 'glyph_size' in \\[page\\]"),
    ("[page]\ncenter_mm = [100.0, 130.0]\nsize_mm = [50.0, 56.0]\nmarker_ids = [4, 5, 6, 7]\nglyph_mm = 40.0\n",
     "must lie on the"),
    ("[page]\ncenter_mm = [0.0, 130.0]\nsize_mm = [250.0, 56.0]\n", "missing 'marker_ids'"),
])
def test_profile_page_refused(tmp_path: Path, page: str, why: str) -> None:
    with pytest.raises(ProfileError, match=why):
        load_profile(_profile_with(tmp_path, page))


def _read_back(out: Path, text: str) -> list[int]:
    return [classify(out / f"digit{ch}_{i:03d}.png")[0] for i, ch in enumerate(text)]


@pytest.mark.hil
def test_text_2026_reads_back_glyph_by_glyph(hil_factory, models: Path, tmp_path: Path, capsys) -> None:  # noqa: F811
    h = hil_factory("--fast", "--serial", "pty")
    assert cli.main(["--port", h.serial, "--text", "2026", "--models", str(models), "--save", str(tmp_path)]) == 0
    boxes = []
    for i, ch in enumerate("2026"):
        doc = check_outputs(tmp_path, int(ch), i)  # complete, every command inside the device's limits
        assert doc["glyph"]["char"] == ch
        assert np.allclose(doc["box"]["center_mm"], doc["glyph"]["box"]["center_mm"], atol=1e-3)
        boxes.append(doc["box"]["center_mm"][0])
    assert boxes == sorted(boxes) and boxes[-1] - boxes[0] > 150  # across the page, not one box
    if models == SHIPPED and classify(tmp_path / "digit2_000.png"):
        assert _read_back(tmp_path, "2026") == [2, 0, 2, 6]
    page = tmp_path / "page_000.png"
    assert page.is_file() and page.stat().st_size > 1000
    with open_link("serial", h.serial, timeout_s=0.05, retries=8) as link:  # the profile's box back in the registers
        assert int(link.read_field(200, "box_center_x")) == round(PROFILE.box.center_mm[0] * 10)
        assert int(link.read_field(200, "box_size")) == round(PROFILE.box.size_mm * 10)
        off = PROFILE.box.__class__((200.0, 130.0), 52.0, 10.0, "DICT_4X4_50", (0, 1, 2, 3))
        with pytest.raises(DeviceStatusError):
            write_box(link, off)  # the device's range: a centre off the page is refused
        assert int(link.read_field(200, "box_center_x")) == round(PROFILE.box.center_mm[0] * 10)


@pytest.mark.hil
def test_text_refused_before_torque_when_it_does_not_fit(hil_factory, models: Path, capsys) -> None:  # noqa: F811
    h = hil_factory("--fast", "--serial", "pty")
    assert cli.main(["--port", h.serial, "--text", "202612", "--models", str(models)]) == 1
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("error:")]
    assert len(err) == 1 and "holds 4" in err[0] and "--pause" in err[0]
    with open_link("serial", h.serial, timeout_s=0.05, retries=8) as link:
        assert all(int(link.read_field(i, "torque_enable")) == 0 for i in (1, 2, 3))


@pytest.mark.hil
@pytest.mark.firmware("python")  # the emulator's own control: no firmware takes part
def test_wipe_cleans_the_board_without_a_restart(hil_factory, models: Path, tmp_path: Path, capsys) -> None:  # noqa: F811
    h = hil_factory("--fast", "--serial", "pty")
    args = ["--port", h.serial, "--digit", "1", "--models", str(models)]
    assert cli.main([*args, "--save", str(tmp_path / "a")]) == 0
    assert cli.main(args) == 1 and "already" in capsys.readouterr().err  # inked: refused
    rc = subprocess.run([sys.executable, "-m", "hil_sim.cli", "wipe", h.camera], capture_output=True, text=True)
    assert rc.returncode == 0, rc.stderr
    assert cli.main([*args, "--save", str(tmp_path / "b")]) == 0  # clean again, same emulator
    doc = json.loads((tmp_path / "b" / "digit1_000.json").read_text())
    assert doc["complete"] and doc["baseline_ink"] <= 0.002
    bad = subprocess.run([sys.executable, "-m", "hil_sim.cli", "wipe", "http://127.0.0.1:9/"], capture_output=True,
                         text=True)
    assert bad.returncode == 1 and bad.stderr.startswith("error: nothing answers")


class _Sheets(io.StringIO):
    """stdin for --pause: each Enter comes after the emulator's board was wiped (a fresh sheet)."""

    def __init__(self, camera: str) -> None:
        super().__init__()
        self.camera, self.pages = camera, 0

    def readline(self, *args) -> str:
        wipe_board(self.camera)
        self.pages += 1
        return "\n"


@pytest.mark.hil
@pytest.mark.firmware("python")  # ten samples; the box registers are exercised on both by the 2026 test
def test_count_5_on_one_emulator_reads_like_five_fresh_ones(hil_factory, models: Path, tmp_path: Path,  # noqa: F811
                                                             monkeypatch, capsys) -> None:
    digit, n = 3, 5
    h = hil_factory("--fast", "--serial", "pty")
    sheets = _Sheets(h.camera)
    monkeypatch.setattr(sys, "stdin", sheets)
    one = tmp_path / "one"
    assert cli.main(["--port", h.serial, "--digit", str(digit), "--count", str(n), "--pause", "--models", str(models),
                     "--save", str(one)]) == 0
    assert sheets.pages == 1  # four boxes on the first page, the fifth on a fresh one
    assert "press Enter" in capsys.readouterr().err
    docs = [check_outputs(one, digit, i) for i in range(n)]
    assert all(d["baseline_ink"] <= 0.002 for d in docs)  # every sample began in a clean box
    assert (one / "page_000.png").is_file() and (one / "page_001.png").is_file()
    fresh = tmp_path / "fresh"
    for i in range(n):
        hf = hil_factory("--fast", "--serial", "pty", "--seed", str(i))
        assert cli.main(["--port", hf.serial, "--digit", str(digit), "--seed", str(i), "--models", str(models),
                         "--save", str(fresh / str(i))]) == 0
        check_outputs(fresh / str(i), digit)
        hf.stop()
    if models != SHIPPED or classify(one / f"digit{digit}_000.png") is None:
        return  # stand-in models (no shipped ones): what they write is not a digit to read
    rate_one = np.mean([classify(one / f"digit{digit}_{i:03d}.png")[0] == digit for i in range(n)])
    rate_fresh = np.mean([classify(fresh / str(i) / f"digit{digit}_000.png")[0] == digit for i in range(n)])
    assert rate_one >= rate_fresh, (rate_one, rate_fresh)


@pytest.mark.hil
def test_count_on_a_pageless_device_needs_pause(hil_factory, models: Path, tmp_path: Path, capsys) -> None:  # noqa: F811
    p = _profile_with(tmp_path, "")
    h = hil_factory("--fast", "--serial", "pty", "--profile", str(p))
    assert cli.main(["--port", h.serial, "--digit", "3", "--count", "2", "--models", str(models)]) == 1
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("error:")]
    assert len(err) == 1 and "--pause" in err[0] and "pile" in err[0]


@pytest.mark.hil
def test_feed_hold_by_signals(models: Path, tmp_path: Path) -> None:  # noqa: F811
    """SIGTSTP mid-digit: pen up, the arm held (past the 500 ms watchdog, torque kept), SIGCONT: it carries on
    and the digit completes as without the hold."""
    from hil_sim.emulator import Emulator

    with Emulator(mode="realtime") as emu:
        emu.start()
        port = emu.start_serial()
        emu.start_camera()
        proc = subprocess.Popen([sys.executable, "-m", "runtime.cli", "--port", port, "--digit", "0", "--models",
                                 str(models), "--save", str(tmp_path)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
        try:
            deadline = time.monotonic() + 60
            while emu.board.coverage().sum() < 50:  # writing has begun
                assert proc.poll() is None and time.monotonic() < deadline
                time.sleep(0.05)
            proc.send_signal(signal.SIGTSTP)
            time.sleep(1.5)
            ink = emu.board.coverage().sum()
            z_held, pos = emu.z(), emu.tip_mm()
            time.sleep(1.0)
            assert z_held >= PROFILE.pen.contact_z  # pen up
            assert abs(emu.board.coverage().sum() - ink) < 1.0 and np.allclose(emu.tip_mm(), pos, atol=0.3)  # held
            assert all(emu.arm.torque_on)  # the watchdog was fed while holding
            proc.send_signal(signal.SIGCONT)
            out, err = proc.communicate(timeout=120)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    assert proc.returncode == 0, err
    assert "feed hold" in err and "resumed" in err
    doc = check_outputs(tmp_path, 0)
    assert doc["complete"]


def test_text_dry_run_exports_one_page_file(tmp_path: Path, capsys) -> None:
    """--text with --export: one .svg and one .gcode for the page (read back by svgelements and gcodeparser:
    page size, one path per pen-down stroke of every glyph, every move on the page, pen state right), one
    .npz per glyph."""
    from gcodeparser import parse_gcode_lines
    from svgelements import SVG
    from svgelements import Path as SvgPath

    from runtime.exports import GcodeStyle, read_trajectory

    out = tmp_path / "p"
    assert cli.main(["--text", "2026", "--dry-run", "--export", f"{out}.svg", "--export", f"{out}.gcode",
                     "--export", f"{out}.npz"]) == 0
    w, h = PROFILE.page.size_mm
    svg = SVG.parse(f"{out}.svg")
    px_per_mm = 96 / 25.4
    assert abs(svg.width / px_per_mm - w) < 1e-3 and abs(svg.height / px_per_mm - h) < 1e-3
    paths = [el for el in svg.elements() if isinstance(el, SvgPath)]
    strokes = 0
    for i, ch in enumerate("2026"):
        pts, pen_down, digit, curve = read_trajectory(tmp_path / f"p_{i:03d}.npz")
        assert digit == int(ch)
        strokes += sum(1 for j in range(1, len(pen_down)) if pen_down[j] and not pen_down[j - 1])
    assert len(paths) == strokes
    xs = [p.x / px_per_mm for el in paths for p in el.as_points()]
    assert min(xs) < w / 4 and max(xs) > 3 * w / 4  # strokes across the whole page, not one box
    style = GcodeStyle()
    down, n_g1 = False, 0
    for line in parse_gcode_lines(Path(f"{out}.gcode").read_text()):
        cmd, p = f"{line.command[0]}{line.command[1]}", line.params
        if cmd in ("G0", "G1") and "Z" in p:
            down = p["Z"] <= style.z_down_mm + 1e-9
        elif cmd in ("G0", "G1") and ("X" in p or "Y" in p):
            assert 0 <= p["X"] <= w and 0 <= p["Y"] <= h, p
            assert (cmd == "G1") == down and (cmd == "G0" or p["F"] > 0)
            n_g1 += cmd == "G1"
    assert n_g1 > 20
