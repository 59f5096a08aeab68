"""--export FILE: a written, previewed or planned sample in the format its file extension names.

As python-can picks a log writer by extension, WRITERS maps a suffix to one small function
`(Trajectory, Path) -> None` and READERS maps the suffixes a trajectory can be read back from
(--replay, the round-trip tests). docs/outputs.md describes every format with an example.

Frames: a trajectory is in paper units (x = column, y = row, 0..28, y down; z = brush height 0..5).
The page of an export is the writing box in mm, origin at its top-left corner: SVG keeps y down
(as SVG does), G-code has Y up (as machines do), stroke-3 keeps the paper units sketch-rnn-style.
"""

from __future__ import annotations

import json
import math
import tomllib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from firmware_proto.argtypes import OutputDirError, check_writable_dir
from firmware_proto.atomic import atomic_open, atomic_write_bytes, atomic_write_text
from firmware_proto.profile import DEFAULT_PROFILE, PAPER_SIZE, Pen
from runtime.curve import POLYLINE, Curve, CurveError, trajectory_paths
from runtime.outputs import sample_json

STROKE3_SCHEMA = "cal-runtime/stroke3/1"


class ExportError(ValueError):
    """An export or replay file that cannot be written or read (one line, says what to do)."""


@dataclass(frozen=True)
class GcodeStyle:
    """How a pen plotter lifts its pen: by Z (`pen = "z"`) or by a spindle/servo command (`"m3"`:
    M3 S<s> down, M5 up). From the profile's optional [gcode] table; these are the defaults."""

    pen: str = "z"
    z_up_mm: float = 5.0
    z_down_mm: float = 0.0
    m3_s: int = 1000
    feed_mm_min: float | None = None  # None: the writing speed (--speed) in mm/min


def gcode_style(profile: str | Path | None = None) -> GcodeStyle:
    """The [gcode] table of a device profile TOML (default: the shipped profile); absent keys default."""
    p = Path(profile) if profile else DEFAULT_PROFILE
    try:
        raw = tomllib.loads(p.read_text()).get("gcode", {})
        style = GcodeStyle(**raw)
    except (OSError, tomllib.TOMLDecodeError, TypeError) as e:
        raise ExportError(f"profile {p}: cannot read its [gcode] table ({e})") from None
    if style.pen not in ("z", "m3"):
        raise ExportError(f"profile {p}: [gcode] pen must be \"z\" or \"m3\", not {style.pen!r}")
    return style


@dataclass
class Trajectory:
    """What an export needs of a sample: the points, which moves ink, the page scale and the pen."""

    points: np.ndarray  # [k, 3] paper units
    pen_down: np.ndarray  # [k] bool: the move *to* point i leaves ink (always False for i = 0)
    mm_per_unit: float
    pen: Pen
    speed_mm_s: float
    digit: int | None = None
    meta: dict | None = None  # the sample's JSON document (for .json), when there is one
    curve: Curve = POLYLINE  # the path between points (runtime/curve.py): the model's

    @property
    def page_mm(self) -> float:
        return PAPER_SIZE * self.mm_per_unit

    def strokes(self) -> list[np.ndarray]:
        """Each pen-down stroke as the [n, 3] points the pen passes through (x, y, and the z of the segment
        each point ends): a run of inked segments along the model's curve (runtime/curve.py), joined."""
        out: list[list] = []
        last = -2
        for i, path in trajectory_paths(self.points, self.pen.contact_z, self.curve):
            z = float(self.points[i, 2])
            rows = [[x, y, z] for x, y in np.asarray(path, np.float64)]
            if i == last + 1:
                out[-1].extend(rows[1:])  # the joint point is the previous segment's end
            else:
                out.append(rows)
            last = i
        return [np.array(r) for r in out]


def from_record(rec, mm_per_unit: float, pen: Pen, speed_mm_s: float, meta: dict | None = None,
                curve: Curve = POLYLINE) -> Trajectory:
    """A runtime SampleRecord (written, previewed or planned) as a Trajectory."""
    return Trajectory(rec.points, np.array([s.pen_down for s in rec.steps], bool), mm_per_unit, pen,
                      speed_mm_s, rec.digit, meta, curve)


# ---- writers ------------------------------------------------------------------------------------------
def write_svg(tr: Trajectory, path: Path) -> None:
    """mm units, one <path> per pen-down stroke (pen-up moves are not drawn), stroke width = the pen's
    mean width along the stroke, so Inkscape and AxiDraw's software see the strokes as written."""
    s, size = tr.mm_per_unit, tr.page_mm
    lines = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{size:g}mm" height="{size:g}mm" '
             f'viewBox="0 0 {size:g} {size:g}">',
             f'<title>cal-robot digit {tr.digit}</title>', '<g fill="none" stroke="black" stroke-linecap="round" '
             'stroke-linejoin="round">']
    for st in tr.strokes():
        width = float(np.mean([tr.pen.width_px(z) for z in st[1:, 2]])) * s
        d = " ".join(f"{'M' if j == 0 else 'L'}{x * s:.3f},{y * s:.3f}" for j, (x, y) in enumerate(st[:, :2]))
        lines.append(f'<path d="{d}" stroke-width="{width:.3f}"/>')
    lines += ["</g>", "</svg>", ""]
    atomic_write_text(path, "\n".join(lines))


def _gcode_xy(tr: Trajectory, p: np.ndarray) -> str:
    return f"X{p[0] * tr.mm_per_unit:.3f} Y{(PAPER_SIZE - p[1]) * tr.mm_per_unit:.3f}"


def write_gcode(tr: Trajectory, path: Path, style: GcodeStyle | None = None) -> None:
    """GRBL dialect: G21 (mm) G90 (absolute), G0 for pen-up travel, G1 F<feed> for inked moves, the pen
    by Z or M3 S / M5 (GcodeStyle), a header with the time estimate at the feed."""
    style = style or gcode_style()
    feed = style.feed_mm_min or tr.speed_mm_s * 60.0
    up = f"G0 Z{style.z_up_mm:.3f}" if style.pen == "z" else "M5"
    down = f"G1 Z{style.z_down_mm:.3f} F{feed:.0f}" if style.pen == "z" else f"M3 S{style.m3_s}"
    body, dist, here, is_down = [up], 0.0, None, False
    for st in tr.strokes():
        if here is None or not np.allclose(here, st[0, :2]):
            if is_down:
                body.append(up)
            body.append(f"G0 {_gcode_xy(tr, st[0])}")
            is_down = False
        if not is_down:
            body.append(down)
            is_down = True
        for p0, p1 in zip(st[:-1], st[1:], strict=True):
            body.append(f"G1 {_gcode_xy(tr, p1)} F{feed:.0f}")
            dist += math.dist(p0[:2], p1[:2]) * tr.mm_per_unit
        here = st[-1, :2]
    body += [up, "G0 X0 Y0", "M2"]
    est = dist / feed * 60.0
    head = [f"; cal-robot digit {tr.digit}: {len(tr.strokes())} strokes, {dist:.1f} mm inked",
            f"; time estimate: {est:.1f} s of drawing at F{feed:.0f} mm/min (plus G0 travel at the machine's rate)",
            f"; page: X 0..{tr.page_mm:g} Y 0..{tr.page_mm:g} mm, origin bottom-left; pen by "
            f"{'Z' if style.pen == 'z' else 'M3 S / M5'}", "G21", "G90"]
    atomic_write_text(path, "\n".join(head + body) + "\n")


def stroke3(tr: Trajectory) -> np.ndarray:
    """sketch-rnn's stroke-3: rows [dx, dy, p] in paper units, offsets from the previous row's point
    (the first from the page origin), p = 1 on the last point of a stroke (the pen lifts after it)."""
    pts, lift = [], []
    for st in tr.strokes():
        pts.extend(st[:, :2])
        lift.extend([0.0] * (len(st) - 1) + [1.0])
    if not pts:
        return np.zeros((0, 3), np.float32)
    xy = np.array(pts, np.float64)
    d = np.diff(np.vstack([[0.0, 0.0], xy]), axis=0)
    return np.column_stack([d, lift]).astype(np.float32)


def write_npz(tr: Trajectory, path: Path) -> None:
    """A sketch-rnn data file (`train` = [the one sketch], empty `valid`/`test`, plain arrays, no pickle),
    plus what stroke-3 drops so --replay is exact: `points`, `pen_down`, `mm_per_unit`."""
    s3 = stroke3(tr)
    with atomic_open(path, "wb") as f:
        np.savez(f, train=s3[None], valid=np.zeros((0, 0, 3), np.float32), test=np.zeros((0, 0, 3), np.float32),
                 points=np.asarray(tr.points, np.float64), pen_down=np.asarray(tr.pen_down, bool),
                 mm_per_unit=np.float64(tr.mm_per_unit), digit=np.int64(-1 if tr.digit is None else tr.digit),
                 curve=np.str_(json.dumps(tr.curve.as_metadata())),
                 schema=np.str_(STROKE3_SCHEMA))


def write_json(tr: Trajectory, path: Path) -> None:
    """The sample's JSON document as --save writes it (docs/outputs.md), or its points when there is none."""
    doc = dict(tr.meta or {"digit": tr.digit, "points": np.round(tr.points, 4).tolist(),
                           "pen_down": [bool(v) for v in tr.pen_down]})
    doc["curve"] = tr.curve.as_metadata()  # --replay follows the same path
    atomic_write_bytes(path, (json.dumps(doc, indent=1) + "\n").encode())


WRITERS: dict[str, Callable[[Trajectory, Path], None]] = {
    ".svg": write_svg, ".gcode": write_gcode, ".nc": write_gcode, ".npz": write_npz, ".json": write_json}


def check_exports(paths: list[Path]) -> list[Path]:
    """Every --export names a known extension and a directory that exists: refused before anything moves."""
    for p in paths:
        if p.suffix.lower() not in WRITERS:
            raise ExportError(f"--export {p}: unknown extension {p.suffix or '(none)'!r}; use one of "
                              f"{', '.join(WRITERS)}")
        if not p.parent.is_dir():
            raise ExportError(f"--export {p}: directory {p.parent} does not exist; create it first")
        if p.is_dir():
            raise ExportError(f"--export {p}: is a directory; name a file in it, e.g. {p / ('digit' + p.suffix)}")
        try:  # an unwritable place is found now, not with a traceback after the digit
            check_writable_dir(p.parent, "--export")
        except OutputDirError as e:
            raise ExportError(str(e)) from None
    return paths


def export_path(path: Path, sample: int, count: int) -> Path:
    """With --count > 1, one file per sample: out.svg -> out_000.svg, out_001.svg, ..."""
    return path if count == 1 else path.with_name(f"{path.stem}_{sample:03d}{path.suffix}")


def export(tr: Trajectory, path: Path) -> Path:
    WRITERS[path.suffix.lower()](tr, path)
    return path


# ---- readers (--replay, round trips) ----------------------------------------------------------------
def read_trajectory(path: str | Path) -> tuple[np.ndarray, np.ndarray, int | None, Curve]:
    """(points [k, 3] paper units, pen_down [k], digit, curve) of a saved .json or .npz (ExportError if not).
    A record without a curve (an older --save JSON) was written along straight segments."""
    p = Path(path)
    curve_meta = None
    try:
        if p.suffix.lower() == ".json":
            doc = json.loads(p.read_text())
            pts, down, digit = doc["points"], doc["pen_down"], doc.get("digit")
            curve_meta = doc.get("curve") or (doc.get("model") or {}).get("curve")
        elif p.suffix.lower() == ".npz":
            with np.load(p, allow_pickle=False) as z:
                pts, down, digit = z["points"], z["pen_down"], int(z["digit"])
                curve_meta = json.loads(str(z["curve"])) if "curve" in z.files else None
        else:
            raise ExportError(f"--replay {p}: unknown extension {p.suffix or '(none)'!r}; use a .json or .npz "
                              "written by --save or --export")
        curve = POLYLINE if curve_meta is None else Curve.from_metadata(curve_meta)
    except FileNotFoundError:
        raise ExportError(f"--replay {p}: no such file") from None
    except (OSError, ValueError, KeyError, TypeError, CurveError) as e:
        if isinstance(e, ExportError):
            raise
        raise ExportError(f"--replay {p}: not a saved trajectory ({type(e).__name__}: {e})") from None
    pts, down = np.asarray(pts, np.float64).reshape(-1, 3), np.asarray(down, bool).reshape(-1)
    if len(pts) == 0 or len(pts) != len(down) or not np.isfinite(pts).all():
        raise ExportError(f"--replay {p}: points and pen_down must be non-empty, finite and of one length")
    return pts, down, (None if digit is None or int(digit) < 0 else int(digit)), curve


READERS = (".json", ".npz")


def export_sample(paths: list[Path], rec, info, speed_mm_s: float, count: int = 1, context: dict | None = None,
                  profile: str | Path | None = None, curve: Curve = POLYLINE) -> list[Path]:
    """Write every --export of one sample (rec: a runtime SampleRecord; info: the DeviceInfo it was
    written on) and return the files written."""
    if not paths or not rec.steps:
        return []
    tr = from_record(rec, info.box.mm_per_unit, info.pen, speed_mm_s,
                     None if context is None else sample_json(rec, context), curve)
    style = gcode_style(profile) if any(p.suffix.lower() in (".gcode", ".nc") for p in paths) else None
    out = []
    for p in paths:
        q = export_path(p, rec.sample, count)
        (write_gcode(tr, q, style) if p.suffix.lower() in (".gcode", ".nc") else export(tr, q))
        out.append(q)
    return out


__all__ = ["READERS", "WRITERS", "ExportError", "GcodeStyle", "Trajectory", "check_exports", "export",
           "export_path", "export_sample", "from_record", "gcode_style", "read_trajectory", "stroke3"]
