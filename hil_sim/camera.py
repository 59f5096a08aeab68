"""The virtual camera: a pinhole webcam on a bracket above the board, and its IP-camera server.

Rendering is one `cv2.remap` per frame: for every camera pixel the (precomputed) map holds where
its ray hits the board plane, through the profile's pose (not straight down), intrinsics from
the horizontal field of view and radial distortion k1. The board texture is composed at
TEXTURE_PX_PER_MM (about the camera's own sampling density, so the remap does not alias) from
the whiteboard, the ArUco markers and the ink coverage. Then exposure, uneven light (vignette +
a side light), defocus blur and sensor noise, then JPEG.

Markers (docs/hil.md): ids `box.marker_ids` = top-left, top-right, bottom-right, bottom-left,
each an upright square of `box.marker_size_mm` placed diagonally outside its box corner, where
`WritingBox.marker_corners_mm()` puts it (the layout runtime/vision.py rectifies with).
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable
from dataclasses import dataclass
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import cv2
import numpy as np

from firmware_proto.profile import Camera as CameraSpec
from firmware_proto.profile import DeviceProfile

from .board import PX_PER_MM, Whiteboard
from .faults import FaultSet

TEXTURE_PX_PER_MM = 5.0  # half the ink raster's density: an exact 2x INTER_AREA
BOARD_BGR = (226, 230, 232)  # a slightly warm whiteboard
INK_BGR = (70, 35, 25)  # dark blue-black marker ink
TABLE_BGR = (90, 110, 130)  # beyond the whiteboard


@dataclass
class CameraEffects:
    """Image-formation knobs; all deterministic for a seed (noise is drawn from a seeded stream)."""

    exposure: float = 1.0  # linear gain before clipping
    vignette: float = 0.25  # brightness loss at the image corners
    side_light: float = 0.12  # brightness gradient across the image (a window on one side)
    blur_sigma_px: float = 0.7  # defocus
    noise_sigma: float = 2.0  # sensor noise, 8-bit levels
    ink_texture: float = 0.12  # ink density variation (a streaky marker)
    paper_texture: float = 3.0  # whiteboard grain, 8-bit levels
    jpeg_quality: int = 90


def intrinsics(cam: CameraSpec) -> tuple[float, float, float, float]:
    """(fx, fy, cx, cy) in pixels of the emulated camera: square pixels, the horizontal field of view, the
    principal point at the frame's centre. With `distortion_k1` (OpenCV's k1, no other terms) this is the
    whole lens, what `cal-proto calibrate camera` should recover."""
    f = (cam.width / 2) / math.tan(math.radians(cam.fov_deg) / 2)
    return f, f, (cam.width - 1) / 2, (cam.height - 1) / 2


def pixel_rays(cam: CameraSpec, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixel (u, v) -> its undistorted normalised ray (x_n, y_n, 1) in the camera frame: inverts
    x_d = x_n (1 + k1 r_n^2) by fixed-point iteration (k1 is small)."""
    fx, fy, cx, cy = intrinsics(cam)
    xd, yd = (u - cx) / fx, (v - cy) / fy
    k1 = cam.distortion_k1
    xn, yn = xd.copy(), yd.copy()
    for _ in range(8):
        f = 1.0 + k1 * (xn * xn + yn * yn)
        xn, yn = xd / f, yd / f
    return xn, yn


def _look_at(pos: np.ndarray, target: np.ndarray) -> np.ndarray:
    """World->camera rotation (rows: image right, image down, forward); image up = board +y."""
    fwd = target - pos
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, np.array([0.0, 1.0, 0.0]))
    if np.linalg.norm(right) < 1e-6:  # looking straight along y: fall back to board +x as right
        right = np.array([1.0, 0.0, 0.0])
    right /= np.linalg.norm(right)
    down = np.cross(fwd, right)
    return np.stack([right, down, fwd])


class VirtualCamera:
    """Renders frames of a Whiteboard as the profile's camera sees it."""

    def __init__(self, profile: DeviceProfile, board: Whiteboard, seed: int = 0,
                 effects: CameraEffects | None = None) -> None:
        self.profile, self.board = profile, board
        self.fx = self.fy = 0.0
        self.effects = effects or CameraEffects()
        self._rng = np.random.default_rng(seed + 7919)
        cam = profile.camera
        self.width, self.height = cam.width, cam.height
        self._build_maps()
        self._build_texture(np.random.default_rng(seed + 104729))
        self._build_light()

    # ---- geometry ------------------------------------------------------------------------------
    def _build_maps(self) -> None:
        cam = self.profile.camera
        w, h = cam.width, cam.height
        self.fx, self.fy, self.cx, self.cy = intrinsics(cam)
        self.R = _look_at(np.array(cam.position_mm, float), np.array(cam.look_at_mm, float))
        self.C = np.array(cam.position_mm, float)
        u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        xn, yn = pixel_rays(cam, u, v)
        rays = np.stack([xn, yn, np.ones_like(xn)], -1) @ self.R  # camera -> world directions
        t = -self.C[2] / np.where(rays[..., 2] < -1e-9, rays[..., 2], -1e-9)
        px = self.C[0] + t * rays[..., 0]
        py = self.C[1] + t * rays[..., 1]
        sky = rays[..., 2] >= -1e-9  # rays that never reach the board plane
        s = TEXTURE_PX_PER_MM
        self.map_x = ((px - self.board.x0_mm) * s - 0.5).astype(np.float32)
        self.map_y = ((self.board.y_top_mm - py) * s - 0.5).astype(np.float32)
        self.map_x[sky] = -1e6
        self.map_y[sky] = -1e6
        # whiteboard extent in texture coordinates (a 300 x 240 mm board around the box)
        bx, by = self.profile.box.center_mm
        on_board = (np.abs(px - bx) < 150) & (np.abs(py - by) < 120) & ~sky
        self._table_mask = ~on_board

    def project(self, x_mm: float, y_mm: float) -> tuple[float, float]:
        """Board point (z = 0) -> distorted image pixel (u, v): the forward model the maps invert."""
        pc = self.R @ (np.array([x_mm, y_mm, 0.0]) - self.C)
        xn, yn = pc[0] / pc[2], pc[1] / pc[2]
        f = 1.0 + self.profile.camera.distortion_k1 * (xn * xn + yn * yn)
        return float(self.fx * xn * f + self.cx), float(self.fy * yn * f + self.cy)

    # ---- board texture ---------------------------------------------------------------------------
    def _build_texture(self, rng: np.random.Generator) -> None:
        k = TEXTURE_PX_PER_MM / PX_PER_MM
        n, nw = int(round(self.board.height_px * k)), int(round(self.board.width_px * k))
        self._tex_hw = (n, nw)
        grain = rng.normal(0.0, self.effects.paper_texture, (n, nw, 1))
        bg = np.empty((n, nw, 3), np.float32)
        bg[:] = BOARD_BGR
        bg += grain.astype(np.float32)
        box = self.profile.box
        aruco = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, box.marker_dict))
        m_px = int(round(box.marker_size_mm * TEXTURE_PX_PER_MM))
        s = TEXTURE_PX_PER_MM
        for mid, corners in self.profile.markers_mm.items():
            tl_x, tl_y = corners[0]  # the printed marker's top-left, board mm
            c0 = int(round((tl_x - self.board.x0_mm) * s))
            r0 = int(round((self.board.y_top_mm - tl_y) * s))
            img = cv2.aruco.generateImageMarker(aruco, int(mid), m_px).astype(np.float32)
            shade = img[..., None] / 255.0
            bg[r0:r0 + m_px, c0:c0 + m_px] = shade * np.float32(BOARD_BGR) + (1 - shade) * 25.0
        self._bg = bg
        # streaky ink density: low-frequency noise along the board
        tex = cv2.GaussianBlur(rng.normal(0, 1, (n, nw)).astype(np.float32), (0, 0), 3.0)
        tex /= max(float(tex.std()), 1e-6)
        self._ink_density = np.clip(1.0 - self.effects.ink_texture * np.abs(tex), 0.5, 1.0).astype(np.float32)

    def _build_light(self) -> None:
        """Precompute everything static in camera space: the lit, blurred board with markers, the lit
        ink colour, the ink-density map, a noise field, and the region of interest (the only pixels ink
        can reach: where the ink raster projects)."""
        w, h = self.width, self.height
        u, v = np.meshgrid(np.linspace(-1, 1, w), np.linspace(-1, 1, h))
        e = self.effects
        light = ((1.0 - e.vignette * (u * u + v * v) / 2.0) * (1.0 + e.side_light * u) * e.exposure)
        light = light.astype(np.float32)[..., None]
        bg = cv2.remap(self._bg, self.map_x, self.map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                       borderValue=BOARD_BGR)
        bg[self._table_mask] = TABLE_BGR
        bg_lit = bg * light
        self._ink_lit = np.float32(INK_BGR) * light
        dens = cv2.remap(self._ink_density, self.map_x, self.map_y, cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_CONSTANT, borderValue=1.0)
        self._density_cam = np.where(self._table_mask, 0.0, dens / 255.0).astype(np.float32)
        n, nw = self._tex_hw
        inside = (self.map_x > -1) & (self.map_x < nw) & (self.map_y > -1) & (self.map_y < n)
        rows, cols = np.nonzero(inside)
        pad = 4 + int(math.ceil(3 * e.blur_sigma_px))
        if len(rows):
            self._roi = (slice(max(rows.min() - pad, 0), min(rows.max() + pad + 1, h)),
                         slice(max(cols.min() - pad, 0), min(cols.max() + pad + 1, w)))
        else:  # the camera does not see the box at all
            self._roi = (slice(0, 0), slice(0, 0))
        self._bg_lit = bg_lit
        self._bg_blurred = (cv2.GaussianBlur(bg_lit, (0, 0), e.blur_sigma_px) if e.blur_sigma_px > 0 else bg_lit)
        # a seeded noise field a little larger than the frame; each frame adds a randomly offset window
        self._noise_pad = 16
        nz = self._rng.normal(0.0, max(e.noise_sigma, 0.0), (h + 16, w + 16, 3))
        self._noise = np.round(nz).astype(np.int16)

    # ---- rendering ---------------------------------------------------------------------------------
    def render(self, ink: np.ndarray) -> np.ndarray:
        """One camera frame (uint8 BGR, height x width) of the board with this ink raster (uint8, 10 px/mm)."""
        n, nw = self._tex_hw
        small = cv2.resize(ink, (nw, n), interpolation=cv2.INTER_AREA)
        ry, rx = self._roi
        img = self._bg_blurred.copy()
        cov = cv2.remap(small, self.map_x[ry, rx], self.map_y[ry, rx], cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        a = (cov.astype(np.float32) * self._density_cam[ry, rx])[..., None]
        bg = self._bg_lit[ry, rx]
        roi = bg + (self._ink_lit[ry, rx] - bg) * a
        e = self.effects
        if e.blur_sigma_px > 0:
            roi = cv2.GaussianBlur(roi, (0, 0), e.blur_sigma_px)
        img[ry, rx] = roi
        if e.noise_sigma <= 0:
            return np.clip(img, 0, 255).astype(np.uint8)
        dy, dx = (int(v) for v in self._rng.integers(0, self._noise_pad, 2))
        noise = self._noise[dy:dy + self.height, dx:dx + self.width]
        return cv2.add(img, noise, dtype=cv2.CV_8U)

    def jpeg(self, frame: np.ndarray) -> bytes:
        ok, buf = cv2.imencode(".jpg", frame, [cv2.IMWRITE_JPEG_QUALITY, int(self.effects.jpeg_quality)])
        if not ok:  # pragma: no cover - cv2 only fails on an empty frame
            raise RuntimeError("JPEG encoding failed")
        return buf.tobytes()


class CameraFeed:
    """The camera as the host gets it: the board as it is now, through the camera faults (drop, freeze).

    The VirtualCamera is built on first use (its maps cost ~0.3 s). The board is copied under the
    emulator's lock; rendering and JPEG run outside it.
    """

    def __init__(self, profile: DeviceProfile, board: Whiteboard, seed: int, effects: CameraEffects | None,
                 faults: FaultSet, now_s: Callable[[], float], lock: threading.RLock) -> None:
        self._args = (profile, board, seed, effects)
        self._camera: VirtualCamera | None = None
        self._board, self._faults, self._now_s, self._lock = board, faults, now_s, lock
        self._frozen_jpeg: bytes | None = None

    @property
    def camera(self) -> VirtualCamera:
        if self._camera is None:
            self._camera = VirtualCamera(*self._args)
        return self._camera

    def frame(self) -> np.ndarray:
        """The camera's view of the board right now (uint8 BGR), no faults."""
        with self._lock:
            ink = self._board.snapshot()
        return self.camera.render(ink)

    def snapshot_jpeg(self) -> bytes | None:
        """JPEG of the board as it is now; None when a camera fault drops the frame."""
        with self._lock:
            dropped = self._faults.camera_frame_dropped()
            freeze = self._faults.camera_freeze
            frozen = freeze is not None and self._now_s() >= freeze.at_s
            if frozen and self._frozen_jpeg is not None:
                return self._frozen_jpeg
            ink = self._board.snapshot()
        if dropped:
            return None
        jpg = self.camera.jpeg(self.camera.render(ink))
        if frozen:
            self._frozen_jpeg = jpg
        return jpg


# ---- the IP-camera server ------------------------------------------------------------------------
BOUNDARY = "calhilframe"


class _QuietHTTPServer(ThreadingHTTPServer):
    """A viewer hanging up mid-frame is normal for an IP camera: no traceback on stderr for that."""

    def handle_error(self, request, client_address) -> None:
        import sys

        if not isinstance(sys.exc_info()[1], ConnectionError | TimeoutError):
            super().handle_error(request, client_address)


class CameraServer:
    """`/snapshot.jpg` and `/stream.mjpg` on 127.0.0.1, in a daemon thread; `POST /NAME` runs one of the
    emulator-only `controls` (`POST /wipe`: a clean whiteboard, docs/hil.md).

    `grab()` is called per request and must return JPEG bytes of the board *now* (or None when a
    camera fault drops the frame); nothing is cached, so a snapshot is never stale.
    """

    def __init__(self, grab, fps: float, host: str = "127.0.0.1", port: int = 0,
                 controls: dict[str, Callable[[], None]] | None = None) -> None:
        self._grab = grab
        self._controls = dict(controls or {})
        self._period = 1.0 / max(fps, 1.0)
        self._stop = threading.Event()
        server = self

        class Handler(BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.0"

            def log_message(self, fmt, *args):  # keep stdout clean: it carries the port lines
                pass

            def do_GET(self):  # noqa: N802 - http.server's naming
                path = self.path.split("?", 1)[0]
                if path in ("/snapshot.jpg", "/snapshot", "/"):
                    server._snapshot(self)
                elif path in ("/stream.mjpg", "/stream", "/video"):
                    server._stream(self)
                else:
                    self.send_error(404, "try /snapshot.jpg or /stream.mjpg")

            def do_POST(self):  # noqa: N802
                control = server._controls.get(self.path.split("?", 1)[0].strip("/"))
                if control is None:
                    self.send_error(404, f"controls: {', '.join('POST /' + c for c in server._controls) or 'none'}")
                    return
                control()
                self.send_response(204)
                self.end_headers()

        self.httpd = _QuietHTTPServer((host, port), Handler)
        self.httpd.daemon_threads = True
        self.port = self.httpd.server_address[1]
        self._thread = threading.Thread(target=self.httpd.serve_forever, kwargs={"poll_interval": 0.1},
                                        name="hil-camera", daemon=True)

    @property
    def snapshot_url(self) -> str:
        return f"http://127.0.0.1:{self.port}/snapshot.jpg"

    @property
    def stream_url(self) -> str:
        return f"http://127.0.0.1:{self.port}/stream.mjpg"

    def start(self) -> CameraServer:
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        self.httpd.shutdown()
        self.httpd.server_close()
        self._thread.join(timeout=2.0)

    def _snapshot(self, h: BaseHTTPRequestHandler) -> None:
        jpg = self._grab()
        if jpg is None:
            h.send_error(503, "camera frame dropped")
            return
        h.send_response(200)
        h.send_header("Content-Type", "image/jpeg")
        h.send_header("Content-Length", str(len(jpg)))
        h.send_header("Cache-Control", "no-store")
        h.end_headers()
        h.wfile.write(jpg)

    def _stream(self, h: BaseHTTPRequestHandler) -> None:
        h.send_response(200)
        h.send_header("Content-Type", f"multipart/x-mixed-replace; boundary={BOUNDARY}")
        h.send_header("Cache-Control", "no-store")
        h.end_headers()
        try:
            while not self._stop.is_set():
                jpg = self._grab()
                if jpg is not None:
                    h.wfile.write(f"--{BOUNDARY}\r\nContent-Type: image/jpeg\r\nContent-Length: {len(jpg)}\r\n\r\n"
                                  .encode())
                    h.wfile.write(jpg)
                    h.wfile.write(b"\r\n")
                    h.wfile.flush()
                self._stop.wait(self._period)
        except (BrokenPipeError, ConnectionResetError):
            pass  # the viewer went away
