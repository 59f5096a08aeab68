"""--export: each format read back by a parser nobody here wrote (svgelements, gcodeparser) or by
sketch-rnn's own stroke-3 arithmetic, and the round trip trajectory -> file -> re-import -> render."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import numpy as np
import pytest
from gcodeparser import parse_gcode_lines
from svgelements import SVG
from svgelements import Path as SvgPath

from firmware_proto.profile import PAPER_SIZE, load_profile
from runtime import cli
from runtime.arm import device_info_from_profile
from runtime.exports import (
    ExportError,
    GcodeStyle,
    check_exports,
    from_record,
    gcode_style,
    read_trajectory,
    stroke3,
    write_gcode,
    write_json,
    write_npz,
    write_svg,
)
from runtime.policy import load_policy
from runtime.render import render_trajectory
from runtime.session import simulate

sys.path.insert(0, str(Path(__file__).parent))
from test_runtime_hil import assert_commands_within_limits, models  # noqa: E402,F401  (the models fixture)

PROFILE = load_profile()
INFO = device_info_from_profile(PROFILE)
S = INFO.box.mm_per_unit
PAGE = PAPER_SIZE * S
PX_PER_MM = 96 / 25.4  # svgelements' user unit is the CSS px (its mm constant is rounded to ~1e-6)


@pytest.fixture(scope="module", params=[0, 3, 4, 8])
def traj(request, models: Path):  # noqa: F811
    pol = load_policy(models, request.param)
    rec, _ = simulate(pol, INFO, seed=request.param)
    tr = from_record(rec, S, INFO.pen, 80.0, curve=pol.info.curve)  # shipped 0, 3, 8: Catmull-Rom; 4: polyline
    assert tr.strokes(), "a digit with no pen-down stroke tests nothing"
    return tr


def corr(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.corrcoef(a.ravel(), b.ravel())[0, 1])


def render_strokes(strokes: list[tuple[np.ndarray, float]]) -> np.ndarray:
    """Render re-imported strokes ([n, 2] paper units, brush z) as the runtime would write them."""
    pts: list[list[float]] = []
    for xy, z in strokes:
        pts.append([*xy[0], 5.0])  # pen-up move to the stroke's start
        pts.extend([x, y, z] for x, y in xy[1:])
    return render_trajectory(np.array(pts), INFO.pen)


def z_of_width(width_px: float) -> float:
    """Inverse of Pen.width_px below contact (linear in z)."""
    p = INFO.pen
    press = (width_px - p.width_at_contact_px) / (p.width_at_zero_px - p.width_at_contact_px)
    return p.contact_z * (1.0 - press)


# ---- SVG ---------------------------------------------------------------------------------------
def svg_strokes(path: Path) -> tuple[SVG, list[tuple[np.ndarray, float]]]:
    svg = SVG.parse(str(path))
    px = svg.width / PAGE  # the viewBox maps our mm onto svgelements' px
    out = []
    for el in svg.elements():
        if isinstance(el, SvgPath):
            xy = np.array([[p.x, p.y] for p in el.as_points()]) / px / S
            # consecutive duplicates (svgelements yields segment start and end points)
            keep = np.r_[True, np.any(np.abs(np.diff(xy, axis=0)) > 1e-9, axis=1)]
            out.append((xy[keep], z_of_width(el.stroke_width / px / S)))
    return svg, out


def test_svg_is_mm_one_path_per_pen_down_stroke(traj, tmp_path: Path) -> None:
    write_svg(traj, tmp_path / "d.svg")
    svg, strokes = svg_strokes(tmp_path / "d.svg")
    for side in (svg.width, svg.height):  # width="56mm": 56 mm in svgelements' px
        assert abs(side / PX_PER_MM - PAGE) < 1e-4 * PAGE
    assert len(strokes) == len(traj.strokes())
    for (xy, _), mine in zip(strokes, traj.strokes(), strict=True):
        np.testing.assert_allclose(xy, mine[:, :2], atol=1e-3 / S)  # written to 0.001 mm


# ---- G-code ------------------------------------------------------------------------------------
def gcode_moves(path: Path, style: GcodeStyle) -> list[tuple[str, float, float, bool, float | None]]:
    """(G0/G1, X, Y, pen down, feed) per XY move, the pen state tracked from the Z or M3/M5 lines."""
    down, x, y, out = False, None, None, []
    for line in parse_gcode_lines(path.read_text()):
        cmd = f"{line.command[0]}{line.command[1]}"
        p = line.params
        if cmd == "M3":
            down = True
        elif cmd == "M5":
            down = False
        if cmd in ("G0", "G1"):
            if "Z" in p:
                down = p["Z"] <= style.z_down_mm + 1e-9
            if "X" in p or "Y" in p:
                x, y = p.get("X", x), p.get("Y", y)
                out.append((cmd, x, y, down, p.get("F")))
    return out


@pytest.mark.parametrize("pen", ["z", "m3"])
def test_gcode_moves_on_the_page_with_pen_matching_pen_down(traj, tmp_path: Path, pen: str) -> None:
    style = GcodeStyle(pen=pen)
    write_gcode(traj, tmp_path / "d.gcode", style)
    text = (tmp_path / "d.gcode").read_text()
    head = text.splitlines()[:6]
    assert any("time estimate" in h for h in head) and "G21" in head and "G90" in head
    moves = gcode_moves(tmp_path / "d.gcode", style)
    for cmd, x, y, down, feed in moves:
        assert 0 <= x <= PAGE and 0 <= y <= PAGE, (x, y)
        assert (cmd == "G1") == down, "inked moves are G1 with the pen down, travel is G0 with it up"
        if cmd == "G1":
            assert feed is not None and feed > 0
    inked = [(x, y) for cmd, x, y, down, _ in moves if down]
    want = [(p[0] * S, (PAPER_SIZE - p[1]) * S) for st in traj.strokes() for p in st[1:]]
    np.testing.assert_allclose(inked, want, atol=1e-3)
    assert sum(1 for cmd, *_ in moves if cmd == "G0") >= len(traj.strokes())  # a pen-up move to each stroke


def test_gcode_pen_style_from_the_profile(tmp_path: Path) -> None:
    prof = tmp_path / "p.toml"
    prof.write_text(Path(PROFILE.source).read_text() + '\n[gcode]\npen = "m3"\nm3_s = 90\n')
    assert gcode_style(prof) == GcodeStyle(pen="m3", m3_s=90)
    assert gcode_style() == GcodeStyle()  # the shipped profile: pen by Z
    prof.write_text(Path(PROFILE.source).read_text() + '\n[gcode]\npen = "laser"\n')
    with pytest.raises(ExportError, match="pen must be"):
        gcode_style(prof)


# ---- stroke-3 ----------------------------------------------------------------------------------
def sketch_rnn_lines(s3: np.ndarray) -> list[np.ndarray]:
    """sketch-rnn's strokes_to_lines: accumulate offsets, a new line after each row with p = 1."""
    x = y = 0.0
    lines, line = [], []
    for dx, dy, p in s3:
        x += float(dx)
        y += float(dy)
        line.append([x, y])
        if p == 1:
            lines.append(np.array(line))
            line = []
    if line:
        lines.append(np.array(line))
    return lines


def test_stroke3_npz_is_what_sketch_rnn_loads(traj, tmp_path: Path) -> None:
    write_npz(traj, tmp_path / "d.npz")
    data = np.load(tmp_path / "d.npz", encoding="latin1", allow_pickle=False)  # sketch-rnn's load, no pickle
    train = data["train"]
    assert len(train) == 1 and len(data["valid"]) == 0 and len(data["test"]) == 0
    s3 = train[0]
    assert s3.shape[1] == 3 and set(np.unique(s3[:, 2])) <= {0.0, 1.0}
    np.testing.assert_array_equal(s3, stroke3(traj))
    lines = sketch_rnn_lines(s3)
    assert len(lines) == len(traj.strokes()) == int(s3[:, 2].sum())
    for line, mine in zip(lines, traj.strokes(), strict=True):
        np.testing.assert_allclose(line, mine[:, :2], atol=1e-4)


# ---- round trips -------------------------------------------------------------------------------
def test_round_trip_every_format_renders_the_same_28x28(traj, tmp_path: Path) -> None:
    want = render_trajectory(traj.points, INFO.pen, curve=traj.curve)
    got = {}
    write_svg(traj, tmp_path / "d.svg")
    got["svg"] = render_strokes(svg_strokes(tmp_path / "d.svg")[1])
    write_npz(traj, tmp_path / "d.npz")
    z_mean = float(np.mean([st[1:, 2].mean() for st in traj.strokes()]))
    got["stroke-3"] = render_strokes([(ln, z_mean) for ln in sketch_rnn_lines(np.load(tmp_path / "d.npz")["train"][0])])
    style = GcodeStyle()
    write_gcode(traj, tmp_path / "d.gcode", style)
    strokes, cur = [], None
    for cmd, x, y, _down, _ in gcode_moves(tmp_path / "d.gcode", style):
        if cmd == "G0":
            cur = [[x / S, PAPER_SIZE - y / S]]
            strokes.append(cur)
        else:
            cur.append([x / S, PAPER_SIZE - y / S])
    got["gcode"] = render_strokes([(np.array(s), z_mean) for s in strokes if len(s) > 1])
    for suffix in (".json", ".npz"):
        write_json(traj, tmp_path / "d.json")
        pts, _, _, curve = read_trajectory(tmp_path / f"d{suffix}")
        assert curve == traj.curve
        got[suffix] = render_trajectory(pts, INFO.pen, curve=curve)
    for name, img in got.items():
        print(f"round trip {traj.digit} {name}: corr {corr(img, want):.4f}")
        assert corr(img, want) >= 0.99, (name, corr(img, want))


# ---- the command line --------------------------------------------------------------------------
def test_cli_exports_each_format_per_sample(models: Path, tmp_path: Path, capsys) -> None:  # noqa: F811
    outs = [tmp_path / f"d.{ext}" for ext in ("svg", "gcode", "npz", "json")]
    argv = ["--digit", "3", "--models", str(models), "--dry-run", "--count", "2"]
    assert cli.main([*argv, *sum((["--export", str(p)] for p in outs), [])]) == 0
    for p in outs:
        for i in range(2):
            f = p.with_name(f"d_{i:03d}{p.suffix}")
            assert f.stat().st_size > 0 and (f.stat().st_mode & 0o777) == 0o644, f
    doc = json.loads((tmp_path / "d_001.json").read_text())
    assert doc["seed"] == 1 and doc["mode"] == "dry-run" and len(doc["points"]) == doc["k"]
    # the files follow the model's own path between points (digit 3 ships with a Catmull-Rom curve)
    curve = load_policy(models, 3).info.curve
    assert doc["curve"] == doc["model"]["curve"] == curve.as_metadata()
    want = render_trajectory(np.array(doc["points"]), INFO.pen, curve=curve)
    assert corr(render_strokes(svg_strokes(tmp_path / "d_001.svg")[1]), want) >= 0.99


@pytest.mark.parametrize("name,msg", [("d.png", "unknown extension '.png'"), ("d", "unknown extension '(none)'"),
                                      ("nodir/d.svg", "does not exist")])
def test_bad_export_is_refused_in_one_line_before_anything(models: Path, tmp_path: Path, capsys,  # noqa: F811
                                                           name: str, msg: str) -> None:
    rc = cli.main(["--digit", "3", "--models", str(models), "--dry-run", "--export", str(tmp_path / name)])
    err = capsys.readouterr()
    assert rc != 0 and msg in err.err and len(err.err.strip().splitlines()) == 1
    assert "sample 0" not in err.out and os.listdir(tmp_path) == []
    with pytest.raises(ExportError):
        check_exports([tmp_path / name])


@pytest.mark.parametrize("where,msg", [("/proc/cal-robot.svg", "cannot write there"), ("dir.svg", "is a directory")])
def test_unwritable_export_is_refused_before_anything(models: Path, tmp_path: Path, capsys,  # noqa: F811
                                                      where: str, msg: str) -> None:
    (tmp_path / "dir.svg").mkdir()
    rc = cli.main(["--digit", "3", "--models", str(models), "--dry-run", "--export", str(tmp_path / where)])
    err = capsys.readouterr()
    assert rc != 0 and msg in err.err and len(err.err.strip().splitlines()) == 1, err.err
    assert "Traceback" not in err.err and "sample 0" not in err.out


def test_replay_dry_run_plans_the_saved_points(models: Path, tmp_path: Path, capsys) -> None:  # noqa: F811
    assert cli.main(["--digit", "5", "--models", str(models), "--dry-run", "--seed", "7",
                     "--export", str(tmp_path / "a.json"), "--export", str(tmp_path / "a.npz")]) == 0
    want = json.loads((tmp_path / "a.json").read_text())["points"]
    assert read_trajectory(tmp_path / "a.npz")[3] == load_policy(models, 5).info.curve
    for src in ("a.json", "a.npz"):
        assert cli.main(["--replay", str(tmp_path / src), "--dry-run", "--export", str(tmp_path / f"r{src}.json")]) == 0
        doc = json.loads((tmp_path / f"r{src}.json").read_text())
        np.testing.assert_allclose(doc["points"], want, atol=1e-4)
        assert doc["digit"] == 5 and doc["model"]["path"].endswith(src)
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"points": [[40, 1, 1]], "pen_down": [False]}))
    capsys.readouterr()
    assert cli.main(["--replay", str(bad), "--dry-run"]) == 1
    assert "leave the writing box" in capsys.readouterr().err


@pytest.mark.hil
def test_replay_on_the_emulator_writes_the_saved_trajectory(hil_factory, models: Path, tmp_path: Path) -> None:  # noqa: F811
    assert cli.main(["--digit", "2", "--models", str(models), "--dry-run", "--seed", "3",
                     "--export", str(tmp_path / "plan.npz")]) == 0
    h = hil_factory("--fast", "--serial", "pty")
    assert cli.main(["--port", h.serial, "--replay", str(tmp_path / "plan.npz"), "--save", str(tmp_path / "out"),
                     "--export", str(tmp_path / "written.svg")]) == 0
    doc = json.loads((tmp_path / "out" / "digit2_000.json").read_text())
    assert doc["complete"] and doc["mode"] == "arm"
    np.testing.assert_allclose(doc["points"], read_trajectory(tmp_path / "plan.npz")[0], atol=1e-4)
    assert_commands_within_limits(doc)
    assert len(svg_strokes(tmp_path / "written.svg")[1]) >= 1
