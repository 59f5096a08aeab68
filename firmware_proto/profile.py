"""Device profile: one TOML file describes an arm (geometry, limits, servos, pen, camera).

The emulator loads it and exposes it through the control table; the runtime learns it from
the device. The pure geometry helpers here (paper frame <-> board mm, brush width) are the
single definition every part shares, so the trainer's simulated writer, the emulator's ink
and the runtime's vision cannot drift apart.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from firmware_proto.servo_models import DEFAULT_MODEL, DXL_MODELS
from firmware_proto.units import TICK_MAX, deg_to_ticks

PROFILES_DIR = Path(__file__).parent / "profiles"
DEFAULT_PROFILE = PROFILES_DIR / "scara_hobby_v1.toml"

PAPER_SIZE = 28.0  # the writing box is 28 x 28 paper units (the MNIST frame)
Z_MAX = 5.0  # paper units of the brush-height coordinate
# Gap between a writing-box corner and the nearest corner of its ArUco marker, mm on the board (both
# axes). 0: each marker has one corner *on* its box corner (docs/hil.md).
MARKER_GAP_MM = 0.0
# How the host reaches the servos: through our bridge board (id 200, its own table and watchdog), or straight
# onto the DYNAMIXEL bus through a USB adapter (U2D2), where each servo's own control table is all there is.
TOPOLOGIES = ("bridge", "dxl-direct")
WATCHDOG_STEP_MS = 20  # a DYNAMIXEL Bus Watchdog counts in 20 ms (the direct topology's watchdog)


class ProfileError(ValueError):
    """A device profile is missing a field or holds an impossible value."""


@dataclass(frozen=True)
class ServoModel:
    name: str
    speed_dps: float
    stall_torque_nm: float
    deadband_deg: float
    backlash_deg: float
    kp: float
    kd: float


@dataclass(frozen=True)
class Joint:
    name: str
    id: int
    servo: ServoModel
    min_deg: float
    max_deg: float
    home_deg: float
    # The servo's reading (profile deg) when its link is at geometric 0 deg: servo deg = geometric deg + this.
    # Written by `cal-proto calibrate arm` (a horn a spline tooth off, a pot mounted askew); 0 when not calibrated.
    zero_offset_deg: float = 0.0
    model: str = DEFAULT_MODEL  # the DYNAMIXEL model whose control table the servo has (servo_models.DXL_MODELS)

    def within(self, deg: float) -> bool:
        return self.min_deg <= deg <= self.max_deg


@dataclass(frozen=True)
class Pen:
    contact_z: float
    width_at_contact_px: float
    width_at_zero_px: float
    lift_mm_per_unit: float

    def width_px(self, z: float) -> float:
        """Stroke width in paper pixels for brush height z; 0 at or above contact (pen up)."""
        if z >= self.contact_z:
            return 0.0
        press = (self.contact_z - max(z, 0.0)) / self.contact_z
        return self.width_at_contact_px + press * (self.width_at_zero_px - self.width_at_contact_px)


@dataclass(frozen=True)
class WritingBox:
    center_mm: tuple[float, float]
    size_mm: float
    marker_size_mm: float
    marker_dict: str
    marker_ids: tuple[int, int, int, int]

    @property
    def mm_per_unit(self) -> float:
        return self.size_mm / PAPER_SIZE

    def paper_to_board(self, x: float, y: float) -> tuple[float, float]:
        """Paper (column, row) in 0..28 -> board mm. Image rows grow toward the arm base."""
        s = self.mm_per_unit
        cx, cy = self.center_mm
        return cx + (x - PAPER_SIZE / 2) * s, cy - (y - PAPER_SIZE / 2) * s

    def board_to_paper(self, bx: float, by: float) -> tuple[float, float]:
        s = self.mm_per_unit
        cx, cy = self.center_mm
        return (bx - cx) / s + PAPER_SIZE / 2, (cy - by) / s + PAPER_SIZE / 2

    def corners_mm(self) -> list[tuple[float, float]]:
        """Box corners in board mm: top-left, top-right, bottom-right, bottom-left (paper frame)."""
        return [self.paper_to_board(x, y) for x, y in ((0, 0), (28, 0), (28, 28), (0, 28))]

    def marker_corners_mm(self, gap_mm: float = MARKER_GAP_MM) -> dict[int, list[tuple[float, float]]]:
        """Board-mm corners of each ArUco marker, in ArUco corner order (TL, TR, BR, BL as printed).

        The one marker layout: the emulator's camera draws it, the runtime's vision rectifies with it.
        Markers are printed upright in the paper frame (top edge toward paper y = 0, away from the
        base), each diagonally outside its box corner: marker_ids[0] top-left, [1] top-right,
        [2] bottom-right, [3] bottom-left of the box.
        """
        m = self.marker_size_mm / self.mm_per_unit  # marker side in paper units
        g = gap_mm / self.mm_per_unit
        p = PAPER_SIZE
        origins = [(-g - m, -g - m), (p + g, -g - m), (p + g, p + g), (-g - m, p + g)]  # each marker's TL, paper
        out = {}
        for mid, (x0, y0) in zip(self.marker_ids, origins, strict=True):
            square = ((x0, y0), (x0 + m, y0), (x0 + m, y0 + m), (x0, y0 + m))
            out[int(mid)] = [self.paper_to_board(x, y) for x, y in square]
        return out


@dataclass(frozen=True)
class Page:
    """The sheet several glyphs share (the optional [page] table): a band of the board with four more
    ArUco markers diagonally outside its corners, and how a writer lays glyphs out on it.

    Where the sheet is (`center_mm`, `size_mm` = width, height, `marker_ids` TL, TR, BR, BL) is a fact of
    the rig: the device reports it (bridge table) and bounds the box registers by it. The layout
    (`glyph_mm`, `spacing_mm`, `line_mm`, the jitter) is the writer's choice: the host reads it from the
    profile (runtime/page.py). The writing box's own markers stay where they are, so a glyph is rectified
    with the nearest four markers of both sets (runtime/vision.py).
    """

    center_mm: tuple[float, float]
    size_mm: tuple[float, float]
    marker_ids: tuple[int, int, int, int]
    glyph_mm: float  # side of a glyph box before jitter
    spacing_mm: float  # gap between neighbouring glyph boxes on a line
    line_mm: float  # baseline to baseline
    jitter_size: float = 0.0  # standard deviation of a glyph's size, relative (0.03 = 3%)
    jitter_baseline_mm: float = 0.0  # standard deviation of a glyph's baseline, mm
    jitter_slant: float = 0.0  # standard deviation of an added slant (shear of x by y, as runtime/style.py)

    @property
    def bounds_mm(self) -> tuple[float, float, float, float]:
        """left, bottom (toward the base), right, top in board mm."""
        (cx, cy), (w, h) = self.center_mm, self.size_mm
        return cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2

    def marker_corners_mm(self, marker_size_mm: float, gap_mm: float = MARKER_GAP_MM
                          ) -> dict[int, list[tuple[float, float]]]:
        """The page's four markers as WritingBox.marker_corners_mm places a box's: TL, TR, BR, BL corners each."""
        x0, y0, x1, y1 = self.bounds_mm
        m, g = marker_size_mm, gap_mm
        tls = [(x0 - g - m, y1 + g + m), (x1 + g, y1 + g + m), (x1 + g, y0 - g), (x0 - g - m, y0 - g)]
        return {int(mid): [(x, y), (x + m, y), (x + m, y - m), (x, y - m)]
                for mid, (x, y) in zip(self.marker_ids, tls, strict=True)}


def all_markers_mm(box: WritingBox, page: Page | None) -> dict[int, list[tuple[float, float]]]:
    """Every marker on the board (the box's, and the page's when there is one): the one layout the
    emulator's camera draws and the runtime's vision rectifies with."""
    out = box.marker_corners_mm()
    if page is not None:
        out.update(page.marker_corners_mm(box.marker_size_mm))
    return out


@dataclass(frozen=True)
class Camera:
    width: int
    height: int
    fov_deg: float
    position_mm: tuple[float, float, float]
    look_at_mm: tuple[float, float, float]
    distortion_k1: float
    fps: int
    # Written by `cal-proto calibrate camera` (OpenCV's calibrateCamera on ChArUco views); None / () before it.
    # intrinsics_px = [fx, fy, cx, cy] of a width x height frame; distortion = OpenCV's (k1, k2, p1, p2, k3).
    # The vision path undistorts with them when present. distortion_k1 above is the *emulated* lens (hil_sim).
    intrinsics_px: tuple[float, float, float, float] | None = None
    distortion: tuple[float, ...] = ()
    calibration_rms_px: float | None = None
    url: str = ""  # where a host fetches frames when no bridge table says (the direct topology); "" = none given


@dataclass(frozen=True)
class DeviceProfile:
    name: str
    model_number: int
    firmware_version: int
    protocol_version: int
    watchdog_timeout_ms: int
    upper_mm: float
    fore_mm: float
    elbow_branch: str
    box: WritingBox
    pen: Pen
    shoulder: Joint
    elbow: Joint
    pen_joint: Joint
    bridge_id: int
    camera: Camera
    servos: dict[str, ServoModel] = field(default_factory=dict)
    source: str = ""
    topology: str = "bridge"  # one of TOPOLOGIES
    page: Page | None = None  # the optional [page] table

    @property
    def markers_mm(self) -> dict[int, list[tuple[float, float]]]:
        return all_markers_mm(self.box, self.page)

    @property
    def joints(self) -> tuple[Joint, Joint, Joint]:
        return (self.shoulder, self.elbow, self.pen_joint)

    def pen_z_to_deg(self, z: float) -> float:
        j = self.pen_joint
        return j.min_deg + (min(max(z, 0.0), Z_MAX) / Z_MAX) * (j.max_deg - j.min_deg)

    def pen_deg_to_z(self, deg: float) -> float:
        j = self.pen_joint
        return (deg - j.min_deg) / (j.max_deg - j.min_deg) * Z_MAX


# Every key a profile may hold, per table: anything else is a typo or a field this release does not know,
# and a profile is a claim about the arm, so it is refused rather than ignored.
_JOINT_KEYS = frozenset({"id", "servo", "min_deg", "max_deg", "home_deg", "zero_offset_deg", "model"})
_KEYS: dict[str, frozenset[str] | None] = {
    # topology: TOPOLOGIES (default "bridge"); model_number / firmware_version / protocol_version describe the
    # bridge and may be left out of a dxl-direct profile, whose watchdog_timeout_ms is the servos' Bus Watchdog
    "device": frozenset({"name", "model_number", "firmware_version", "protocol_version", "watchdog_timeout_ms",
                         "topology"}),
    "links": frozenset({"upper_mm", "fore_mm", "elbow_branch"}),
    "writing_box": frozenset({"center_mm", "size_mm", "marker_size_mm", "marker_dict", "marker_ids"}),
    "pen": frozenset({"contact_z", "width_at_contact_px", "width_at_zero_px", "lift_mm_per_unit"}),
    "joints": frozenset({"shoulder", "elbow", "pen"}),
    "bridge": frozenset({"id"}),
    "servos": frozenset(),  # any servo name
    "camera": frozenset({"width", "height", "fov_deg", "position_mm", "look_at_mm", "distortion_k1", "fps",
                        "intrinsics_px", "distortion", "calibration_rms_px", "url"}),
    "page": frozenset({"center_mm", "size_mm", "marker_ids", "glyph_mm", "spacing_mm", "line_mm", "jitter_size",
                       "jitter_baseline_mm", "jitter_slant"}),  # Page above: what each key means
    "gcode": None,  # optional; its reader (runtime.exports.gcode_style) owns and checks its keys
}
_SERVO_KEYS = frozenset(f for f in ServoModel.__dataclass_fields__ if f != "name")


_ENTRY_KEYS = {"servos": _SERVO_KEYS, "joints": _JOINT_KEYS}  # tables of tables: the keys each entry may hold


def _unknown_key(raw: dict) -> str | None:
    """The first key the schema above does not know, as `[table] key`, or None."""
    for key, value in raw.items():
        if key not in _KEYS:
            return f"top-level table [{key}]"
        allowed = _KEYS[key]
        if allowed is None:
            continue
        if not isinstance(value, dict):
            return f"'{key}' (a value where a [{key}] table belongs)"
        for sub, v in value.items():
            if allowed and sub not in allowed:  # an empty set (servos) takes any entry name
                return f"'{sub}' in [{key}]"
            entry = _ENTRY_KEYS.get(key)
            extra = sorted(set(v) - entry) if entry is not None and isinstance(v, dict) else []
            if extra:
                return f"'{extra[0]}' in [{key}.{sub}]"
    return None


def _req(table: dict, key: str, where: str):
    if key not in table:
        raise ProfileError(f"device profile: missing '{key}' in [{where}]; see firmware_proto/profiles/")
    return table[key]


def _camera(cam: dict) -> Camera:
    intr = cam.get("intrinsics_px")
    if intr is not None and (len(intr) != 4 or not all(float(v) > 0 for v in intr)):
        raise ProfileError("device profile: [camera] intrinsics_px must be [fx, fy, cx, cy], all > 0; "
                           "rerun cal-proto calibrate camera")
    dist = tuple(float(v) for v in cam.get("distortion", ()))
    if len(dist) not in (0, 4, 5, 8):
        raise ProfileError(f"device profile: [camera] distortion has {len(dist)} terms; OpenCV takes 4, 5 or 8 "
                           "(k1, k2, p1, p2[, k3 ...]); rerun cal-proto calibrate camera")
    rms = cam.get("calibration_rms_px")
    return Camera(int(cam["width"]), int(cam["height"]), float(cam["fov_deg"]), tuple(cam["position_mm"]),
                  tuple(cam["look_at_mm"]), float(cam["distortion_k1"]), int(cam["fps"]),
                  tuple(float(v) for v in intr) if intr is not None else None, dist,
                  float(rms) if rms is not None else None, str(cam.get("url", "")))


def _model(spec: dict, name: str) -> str:
    model = str(spec.get("model", DEFAULT_MODEL))
    if model not in DXL_MODELS:
        raise ProfileError(f"device profile: joint {name} names DYNAMIXEL model '{model}'; known: "
                           f"{', '.join(DXL_MODELS)}")
    return model


def _topology(dev: dict) -> str:
    topo = str(dev.get("topology", "bridge"))
    if topo not in TOPOLOGIES:
        raise ProfileError(f"device profile: [device] topology = '{topo}'; choose one of {', '.join(TOPOLOGIES)}")
    wd = int(dev["watchdog_timeout_ms"])
    if topo == "dxl-direct" and not 0 <= wd <= 127 * WATCHDOG_STEP_MS:
        raise ProfileError(f"device profile: watchdog_timeout_ms = {wd} does not fit a DYNAMIXEL Bus Watchdog "
                           f"(0 = off, up to {127 * WATCHDOG_STEP_MS} ms in {WATCHDOG_STEP_MS} ms steps)")
    return topo


def _build(raw: dict, p: Path) -> DeviceProfile:
    servos = {
        name: ServoModel(name=name, **{k: float(v) for k, v in spec.items()})
        for name, spec in _req(raw, "servos", "root").items()
    }

    def joint(name: str) -> Joint:
        spec = _req(_req(raw, "joints", "root"), name, "joints")
        sname = _req(spec, "servo", f"joints.{name}")
        if sname not in servos:
            raise ProfileError(f"device profile: joint {name} names servo '{sname}' with no [servos.{sname}]")
        j = Joint(name, int(spec["id"]), servos[sname], float(spec["min_deg"]), float(spec["max_deg"]),
                  float(spec["home_deg"]), float(spec.get("zero_offset_deg", 0.0)),
                  _model(spec, name))
        if not j.min_deg < j.max_deg or not j.within(j.home_deg):
            raise ProfileError(f"device profile: joint {name} limits/home inconsistent")
        if not 0 <= deg_to_ticks(j.min_deg) < deg_to_ticks(j.max_deg) <= TICK_MAX:
            raise ProfileError(f"device profile: joint {name} limits {j.min_deg}..{j.max_deg} deg fall outside the "
                               "servo's tick range (-180 .. +179.9 deg); narrow them")
        return j

    dev, links, box, pen, cam = (_req(raw, k, "root") for k in ("device", "links", "writing_box", "pen", "camera"))
    topology = _topology(dev)
    direct = topology == "dxl-direct"  # no bridge: its keys may be left out

    def bridge_key(key: str) -> int:
        return int(dev.get(key, 0)) if direct else int(_req(dev, key, "device"))

    return DeviceProfile(
        name=str(dev["name"]),
        model_number=bridge_key("model_number"),
        firmware_version=bridge_key("firmware_version"),
        protocol_version=bridge_key("protocol_version"),
        watchdog_timeout_ms=int(dev["watchdog_timeout_ms"]),
        upper_mm=float(links["upper_mm"]),
        fore_mm=float(links["fore_mm"]),
        elbow_branch=str(links.get("elbow_branch", "right")),
        box=WritingBox(tuple(box["center_mm"]), float(box["size_mm"]), float(box["marker_size_mm"]),
                       str(box["marker_dict"]), tuple(box["marker_ids"])),
        pen=Pen(float(pen["contact_z"]), float(pen["width_at_contact_px"]), float(pen["width_at_zero_px"]),
                float(pen["lift_mm_per_unit"])),
        shoulder=joint("shoulder"),
        elbow=joint("elbow"),
        pen_joint=joint("pen"),
        bridge_id=int(raw.get("bridge", {}).get("id", 200) if direct else _req(raw, "bridge", "root")["id"]),
        camera=_camera(cam),
        servos=servos,
        source=str(p),
        topology=topology,
        page=_page(raw["page"], box) if "page" in raw else None,
    )


_PAGE_REQUIRED = ("center_mm", "size_mm", "marker_ids")


def _page(t: dict, box: dict) -> Page:
    for k in _PAGE_REQUIRED:
        _req(t, k, "page")
    pg = Page(tuple(float(v) for v in t["center_mm"]), tuple(float(v) for v in t["size_mm"]),
              tuple(int(v) for v in t["marker_ids"]), float(t.get("glyph_mm", box["size_mm"])),
              float(t.get("spacing_mm", 0.0)), float(t.get("line_mm", t["size_mm"][1])),
              float(t.get("jitter_size", 0.0)), float(t.get("jitter_baseline_mm", 0.0)),
              float(t.get("jitter_slant", 0.0)))
    if len(pg.center_mm) != 2 or len(pg.size_mm) != 2 or len(pg.marker_ids) != 4:
        raise ProfileError("device profile: [page] center_mm and size_mm take 2 numbers, marker_ids 4")
    if set(pg.marker_ids) & {int(v) for v in box["marker_ids"]}:
        raise ProfileError("device profile: [page] marker_ids repeat ids of [writing_box] marker_ids; each marker "
                           "on the board needs its own id")
    if min(pg.size_mm) <= 0 or not 0 < pg.glyph_mm <= min(pg.size_mm) or pg.spacing_mm < 0 or pg.line_mm <= 0:
        raise ProfileError("device profile: [page] needs size_mm > 0, 0 < glyph_mm <= the page's height and "
                           "width, spacing_mm >= 0 and line_mm > 0")
    if min(pg.jitter_size, pg.jitter_baseline_mm, pg.jitter_slant) < 0 or pg.jitter_size > 0.2:
        raise ProfileError("device profile: [page] jitter values are standard deviations: >= 0 (jitter_size <= 0.2)")
    bx, by = box["center_mm"]
    half = float(box["size_mm"]) / 2
    x0, y0, x1, y1 = pg.bounds_mm
    if not (x0 <= bx - half and bx + half <= x1 and y0 <= by - half and by + half <= y1):
        raise ProfileError("device profile: the [writing_box] must lie on the [page] (a single sample is written "
                           "there); move or grow the page")
    return pg


def load_profile(path: str | Path | None = None) -> DeviceProfile:
    """Load a device profile TOML (default: the shipped hobby SCARA)."""
    p = Path(path) if path else DEFAULT_PROFILE
    try:
        raw = tomllib.loads(p.read_text())
    except FileNotFoundError:
        raise ProfileError(f"device profile not found: {p}; pass --profile with an existing TOML") from None
    except (OSError, UnicodeDecodeError) as e:  # a directory, no permission, not text
        why = "is a directory" if p.is_dir() else (getattr(e, "strerror", None) or str(e))
        raise ProfileError(f"device profile {p} cannot be read ({why}); pass --profile with a TOML file") from None
    except tomllib.TOMLDecodeError as e:
        raise ProfileError(f"device profile {p} is not valid TOML: {e}") from None
    unknown = _unknown_key(raw)
    if unknown:
        raise ProfileError(f"device profile {p}: unknown key {unknown}; fix the spelling or remove it "
                           "(the keys are those of firmware_proto/profiles/scara_hobby_v1.toml)")

    try:
        prof = _build(raw, p)
    except KeyError as e:
        raise ProfileError(f"device profile {p}: missing key '{e.args[0]}'; see firmware_proto/profiles/") from None
    except (TypeError, ValueError) as e:
        if isinstance(e, ProfileError):
            raise
        raise ProfileError(f"device profile {p}: a value has the wrong type ({e}); see firmware_proto/profiles/"
                           ) from None
    if not 0 < prof.pen.contact_z <= Z_MAX:
        raise ProfileError("device profile: pen.contact_z must be in (0, 5]")
    return prof
