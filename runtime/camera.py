"""Camera sources: a USB index or a URL, always returning a frame taken *now*.

- `http(s)://...` still-image URLs (e.g. the emulator's /snapshot.jpg, most IP cameras): one
  fresh HTTP GET per frame, so there is no buffer that could hold a stale image.
- A USB index (`0`) or a stream URL (rtsp://, an MJPEG stream): cv2.VideoCapture; before each
  read we drop what the driver has buffered, because VideoCapture hands out the *oldest*
  queued frame, which predates the move we just waited for.
"""

from __future__ import annotations

import hashlib
import time
import urllib.error
import urllib.request

import cv2
import numpy as np


class CameraError(RuntimeError):
    """The camera cannot be opened or returned no frame."""


FROZEN_RETRIES = 3  # re-fetches of a frame identical to the previous one before calling the camera frozen


class Camera:
    """A frame source. A real sensor never delivers two bit-identical frames (noise), so a frame equal
    to the previous one is a frozen or cached camera: it is fetched again, then refused."""

    _last: bytes | None = None

    def grab(self) -> np.ndarray:
        frame = self._grab()
        for _ in range(FROZEN_RETRIES):
            key = hashlib.blake2b(frame.tobytes(), digest_size=16).digest()
            if key != self._last:
                self._last = key
                return frame
            time.sleep(0.05)
            frame = self._grab()
        raise CameraError(f"camera {self.name} keeps returning the very same frame: it is frozen or a cache "
                          "serves an old image; restart the camera")

    @property
    def name(self) -> str:
        return repr(getattr(self, "url", getattr(self, "source", "?")))

    def _grab(self) -> np.ndarray:  # pragma: no cover - interface
        raise NotImplementedError

    def close(self) -> None:
        pass

    def __enter__(self) -> Camera:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class SnapshotCamera(Camera):
    """A still-image URL fetched once per frame."""

    def __init__(self, url: str, timeout_s: float = 2.0, retries: int = 5) -> None:
        self.url = url
        self.timeout_s = timeout_s
        self.retries = retries

    def _grab(self) -> np.ndarray:
        last = ""
        for attempt in range(self.retries + 1):
            try:
                req = urllib.request.Request(self.url, headers={"Cache-Control": "no-cache"})
                with urllib.request.urlopen(req, timeout=self.timeout_s) as r:
                    data = r.read()
                frame = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
                if frame is None:
                    raise CameraError(f"camera {self.url} returned {len(data)} bytes that are not an image")
                return frame
            except (urllib.error.URLError, OSError, TimeoutError) as e:
                last = str(getattr(e, "reason", e))
                time.sleep(0.05 * (attempt + 1))
        raise CameraError(f"camera unreachable at {self.url} ({last}); check --camera or the device's camera endpoint")


class CaptureCamera(Camera):
    """cv2.VideoCapture on a USB index or a stream URL.

    VideoCapture hands out the oldest queued frame. Before each read we grab (and discard) until a
    grab has to *wait* for the device: the frame that ends the wait was exposed after we asked."""

    WAITED_S = 0.012  # a grab that blocked this long waited for a new frame (buffered ones return in ~1 ms)

    def __init__(self, source: int | str, max_flush: int = 12) -> None:
        self.source = source
        self.max_flush = max_flush
        self.cap = cv2.VideoCapture(source)
        if not self.cap.isOpened():
            raise CameraError(f"cannot open camera {source!r}; check --camera (a USB index like 0 or a URL)")
        self.cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)

    def _grab(self) -> np.ndarray:
        for _ in range(self.max_flush):
            t0 = time.perf_counter()
            if not self.cap.grab():
                raise CameraError(f"camera {self.source!r} returned no frame")
            if time.perf_counter() - t0 >= self.WAITED_S:
                break
        ok, frame = self.cap.retrieve()
        if not ok or frame is None:
            raise CameraError(f"camera {self.source!r} returned no frame")
        return frame

    def close(self) -> None:
        self.cap.release()


def open_camera(source: str | int) -> Camera:
    """`0`/`1`.. -> USB camera; `http(s)://` -> snapshot per frame, unless it is marked as a stream
    (`.mjpg`, `/stream`, `?action=stream`), which goes to VideoCapture like rtsp:// and files."""
    s = str(source).strip()
    if s.isdigit():
        return CaptureCamera(int(s))
    low = s.lower()
    if low.startswith(("http://", "https://")) and not any(t in low for t in (".mjpg", "/stream", "action=stream")):
        return SnapshotCamera(s)
    return CaptureCamera(s)
