"""The calibration commands of cal-proto; each one that measures saves into the profile (atomic, with a backup).

    cal-proto sheet --profile arm.toml --out sheet.svg [--charuco board.png]    # print these 1:1
    cal-proto calibrate-camera --profile arm.toml --images DIR                   # ChArUco views -> [camera]
    cal-proto camera-check --profile arm.toml --camera URL --out check.png       # markers + rectified box
    cal-proto calibrate-arm --profile arm.toml --points corners.json             # jog records -> offsets, links

Order (docs/hardware.md): sheet, camera, camera check, then jog + calibrate-arm.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import numpy as np

from firmware_proto.atomic import atomic_write_bytes
from firmware_proto.profile import DeviceProfile, ProfileError, load_profile
from firmware_proto.profile_edit import save_profile

from .errors import ToolError

CHARUCO_PX_PER_MM = 300 / 25.4  # the board PNG at 300 dpi
IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


def _profile(args: argparse.Namespace) -> DeviceProfile:
    try:
        return load_profile(args.profile)
    except ProfileError as e:
        raise ToolError(str(e)) from None


def _saving(args: argparse.Namespace, updates: dict) -> str:
    if args.dry_run:
        return "not saved (--dry-run)"
    if not args.profile:
        raise ToolError("give --profile FILE (your arm's copy) to save into; the shipped profile is not edited. "
                        "Or add --dry-run to only print the result")
    try:
        _, backup = save_profile(args.profile, updates)
    except (ProfileError, OSError) as e:
        raise ToolError(f"not saved: {e}") from None
    return f"saved into {args.profile} (old file kept as {backup.name})"


def cmd_sheet(args: argparse.Namespace) -> int:
    from runtime.marker_sheet import SheetError, write_sheet

    p = _profile(args)
    try:
        write_sheet(args.out, p.box, args.page, p.name)
    except SheetError as e:
        raise ToolError(str(e)) from None
    print(f"wrote {args.out}: {p.box.size_mm:g} mm box, markers {list(p.box.marker_ids)}; print at 100 % scale "
          "and check the 50 mm bar with a ruler")
    if args.charuco:
        from runtime.calibrate_camera import CharucoSpec

        spec = CharucoSpec()
        ok, buf = cv2.imencode(".png", spec.image(CHARUCO_PX_PER_MM))
        atomic_write_bytes(args.charuco, buf.tobytes())
        print(f"wrote {args.charuco}: ChArUco {spec.squares[0]}x{spec.squares[1]} squares of {spec.square_mm:g} mm, "
              f"{spec.dictionary}; print at 300 dpi, 100 % scale, glue it flat")
    return 0


def _frames(paths: list[str]) -> list[np.ndarray]:
    files: list[Path] = []
    for s in paths:
        p = Path(s)
        files += sorted(f for f in p.iterdir() if f.suffix.lower() in IMAGE_EXTS) if p.is_dir() else [p]
    frames = []
    for f in files:
        img = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise ToolError(f"{f} is not an image OpenCV can read; give PNG or JPEG frames")
        frames.append(img)
    if not frames:
        raise ToolError(f"no images in {', '.join(paths)}; save 15-25 frames of the ChArUco board there")
    return frames


def cmd_calibrate_camera(args: argparse.Namespace) -> int:
    from runtime.calibrate_camera import CameraCalibrationError, CharucoSpec, calibrate

    p = _profile(args)
    spec = CharucoSpec(tuple(args.squares), args.square_mm, args.marker_mm, args.dict)
    if not hasattr(cv2.aruco, spec.dictionary):
        raise ToolError(f"unknown ArUco dictionary {spec.dictionary!r}; e.g. DICT_5X5_100")
    try:
        fit = calibrate(_frames(args.images), spec, args.model)
    except CameraCalibrationError as e:
        raise ToolError(str(e)) from None
    if fit.lens.size != (p.camera.width, p.camera.height):
        raise ToolError(f"the frames are {fit.lens.size[0]}x{fit.lens.size[1]}, the profile's camera is "
                        f"{p.camera.width}x{p.camera.height}; set [camera] width/height to the frames' size")
    fx, fy, cx, cy = fit.lens.intrinsics_px
    print(f"fx {fx:.2f} fy {fy:.2f} cx {cx:.2f} cy {cy:.2f} px; distortion "
          + " ".join(f"{v:+.5f}" for v in fit.lens.distortion)
          + f"; {fit.views} views, {fit.corners} corners, reprojection {fit.rms_px:.3f} px rms")
    if args.json:
        print(json.dumps(fit.as_json()))
    print(_saving(args, {("camera", "intrinsics_px"): list(fit.lens.intrinsics_px),
                         ("camera", "distortion"): list(fit.lens.distortion),
                         ("camera", "calibration_rms_px"): fit.rms_px}))
    return 0


def cmd_camera_check(args: argparse.Namespace) -> int:
    from runtime.camera import CameraError, open_camera
    from runtime.camera_check import check_frame
    from runtime.vision import Lens, VisionError

    p = _profile(args)
    try:
        with open_camera(args.camera) as cam:
            frame = cam.grab()
        res = check_frame(frame, p.box, Lens.from_profile(p))
    except (CameraError, VisionError) as e:
        raise ToolError(str(e)) from None
    ok, buf = cv2.imencode(".png", res.view)
    atomic_write_bytes(args.out, buf.tobytes())
    lens = "with the profile's lens calibration" if res.lens else "raw (no [camera] calibration in the profile)"
    print(f"markers {list(res.seen)} found; marker corners fit the sheet to {res.residual_mm:.2f} mm rms "
          f"({res.max_mm:.2f} max), {lens}; rectified view with the box drawn: {args.out}")
    return 0


def cmd_calibrate_arm(args: argparse.Namespace) -> int:
    from runtime.calibrate_arm import CalibrationError, fit_arm

    p = _profile(args)
    try:
        doc = json.loads(Path(args.points).read_text())
        pts = doc["points"]
        servo = [q["servo_deg"] for q in pts]
        board = [q["board_mm"] for q in pts]
    except FileNotFoundError:
        raise ToolError(f"no points file {args.points}; record points with cal-proto jog --record") from None
    except (json.JSONDecodeError, KeyError, TypeError):
        raise ToolError(f"{args.points} is not a cal-proto points file (cal-proto jog --record writes one)") from None
    try:
        fit = fit_arm(servo, board, (p.shoulder.zero_offset_deg, p.elbow.zero_offset_deg, p.upper_mm, p.fore_mm))
    except CalibrationError as e:
        raise ToolError(str(e)) from None
    o1, o2 = fit.zero_offset_deg
    print(f"zero offsets shoulder {o1:+.3f} elbow {o2:+.3f} deg (were {p.shoulder.zero_offset_deg:+.3f} "
          f"{p.elbow.zero_offset_deg:+.3f}); links {fit.upper_mm:.3f} + {fit.fore_mm:.3f} mm (were "
          f"{p.upper_mm:g} + {p.fore_mm:g}); {fit.points} points fit to {fit.rms_mm:.3f} mm rms "
          f"({fit.max_mm:.3f} max)")
    if args.json:
        print(json.dumps(fit.as_json()))
    print(_saving(args, {("links", "upper_mm"): fit.upper_mm, ("links", "fore_mm"): fit.fore_mm,
                         ("joints.shoulder", "zero_offset_deg"): o1, ("joints.elbow", "zero_offset_deg"): o2}))
    return 0


def register(add) -> None:
    """sheet, calibrate-camera, camera-check, calibrate-arm on cal-proto's parser (tools/cal_proto/cli.py)."""
    def common(sp, saves: bool) -> None:
        sp.add_argument("--profile", metavar="FILE", help="the arm's profile TOML" + (
            " (saved into, old copy kept as FILE.<time>.bak)" if saves else " (default: the shipped one)"))
        if saves:
            sp.add_argument("--dry-run", action="store_true", help="print the result, do not save it")
            sp.add_argument("--json", action="store_true", help="print the result as one JSON object too")

    sp = add("sheet", cmd_sheet, "write the marker sheet (SVG or PDF, 1:1 mm) of the profile's box", with_link=False)
    common(sp, False)
    sp.add_argument("--out", required=True, metavar="FILE", help="where to write it: .svg, or .pdf (needs fpdf2)")
    sp.add_argument("--page", default="a4", choices=["a4", "letter", "a5"], help="paper size (default a4)")
    sp.add_argument("--charuco", metavar="FILE.png", help="also write the camera calibration board (300 dpi)")

    sp = add("calibrate-camera", cmd_calibrate_camera, "fit the camera's intrinsics and distortion to ChArUco "
             "views (OpenCV) and save them into the profile", with_link=False)
    common(sp, True)
    sp.add_argument("--images", nargs="+", required=True, metavar="PATH", help="image files or directories")
    sp.add_argument("--squares", nargs=2, type=int, default=[8, 6], metavar=("X", "Y"),
                    help="board squares across, down (default 8 6, as cal-proto sheet --charuco prints)")
    sp.add_argument("--square-mm", type=float, default=20.0, help="printed square side, mm (default 20)")
    sp.add_argument("--marker-mm", type=float, default=15.0, help="printed marker side, mm (default 15)")
    sp.add_argument("--dict", default="DICT_5X5_100", help="ArUco dictionary of the board (default DICT_5X5_100)")
    sp.add_argument("--model", default="k1k2", choices=["k1", "k1k2", "full"],
                    help="distortion terms fitted (default k1k2: radial k1, k2)")

    sp = add("camera-check", cmd_camera_check, "find the markers, save the rectified view with the box drawn",
             with_link=False)
    common(sp, False)
    sp.add_argument("--camera", required=True, help="camera: a USB index (0) or a URL (the emulator's snapshot URL)")
    sp.add_argument("--out", required=True, metavar="FILE.png", help="where to write the view")

    sp = add("calibrate-arm", cmd_calibrate_arm, "fit servo zero offsets and link lengths to jogged points "
             "(cal-proto jog --record) and save them into the profile", with_link=False)
    common(sp, True)
    sp.add_argument("--points", required=True, metavar="FILE", help="the points file cal-proto jog --record wrote")
