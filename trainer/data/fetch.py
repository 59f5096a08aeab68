"""`cal-train data fetch [--full]`: download data files from their mirrors, resumable, sha256-verified.

Each file goes to ``<path>.part`` first (resumed with an HTTP Range request after an interruption),
is checked against the manifest's size and sha256, and only then renamed into place, so a data
directory never holds a file that was not verified. Standard library only (urllib).
"""

from __future__ import annotations

import http.client
import sys
import time
import urllib.error
import urllib.parse
import urllib.request
from collections.abc import Iterable
from pathlib import Path
from typing import TextIO

from firmware_proto.atomic import publish

from .manifest import FILES, DataFile, known
from .mnist import sha256_of
from .paths import DataError

CHUNK = 64 * 1024
TIMEOUT_S = 30.0


class FetchError(DataError):
    """A download failed; the message is one line saying what to do."""


def wanted(full: bool) -> list[DataFile]:
    """The shipped set (what a data directory needs), plus the training splits with ``full``."""
    return [f for f in FILES if f.shipped or full]


def _is_valid(path: Path, entry: DataFile) -> bool:
    return path.is_file() and path.stat().st_size == entry.size and sha256_of(path) == entry.sha256


def _url(entry: DataFile, mirror: str | None) -> str | None:
    if mirror is None:
        return entry.url
    return mirror.rstrip("/") + "/" + entry.path  # a mirror laid out like a data directory


class _Progress:
    """A one-line bar on a terminal; start and end lines otherwise (logs stay short)."""

    def __init__(self, out: TextIO, name: str, total: int, done: int) -> None:
        self.out, self.name, self.total, self.done = out, name, total, done
        self.tty = out.isatty()
        self.last = 0.0
        if not self.tty:
            resumed = f" (resuming at {done} bytes)" if done else ""
            print(f"fetching {name} ({total} bytes){resumed}", file=out, flush=True)

    def update(self, n: int) -> None:
        self.done += n
        now = time.monotonic()
        if self.tty and (now - self.last > 0.1 or self.done >= self.total):
            self.last = now
            frac = min(1.0, self.done / self.total) if self.total else 1.0
            bar = "#" * int(30 * frac)
            mb = f"{self.done / 1e6:.1f}/{self.total / 1e6:.1f} MB"
            self.out.write(f"\r{self.name} [{bar:<30}] {100 * frac:5.1f}% {mb}")
            self.out.flush()

    def close(self) -> None:
        if self.tty:
            self.out.write("\n")
            self.out.flush()


def _download(entry: DataFile, url: str, dest: Path, out: TextIO, timeout_s: float) -> None:
    part = dest.with_name(dest.name + ".part")
    dest.parent.mkdir(parents=True, exist_ok=True)
    have = part.stat().st_size if part.is_file() else 0
    if have > entry.size:  # longer than the real file: cannot be a prefix of it
        part.unlink()
        have = 0
    host = urllib.parse.urlsplit(url).netloc or url
    if have < entry.size:
        resp = _open(entry, url, host, have, dest, timeout_s)
        if resp is None:  # the server refuses our range: start again
            part.unlink()
            return _download(entry, url, dest, out, timeout_s)
        with resp:
            if have and resp.status != 206:
                have = 0  # the server ignored the range and sends the whole file
            _receive(resp, part, have, entry, out)
    _verify(part, entry, url, host)
    publish(part, dest)


def _open(entry: DataFile, url: str, host: str, have: int, dest: Path, timeout_s: float):
    """The response from byte `have` on; None when the server refuses that range."""
    req = urllib.request.Request(url, headers={"Range": f"bytes={have}-"} if have else {})
    try:
        return urllib.request.urlopen(req, timeout=timeout_s)
    except urllib.error.HTTPError as e:
        if e.code == 416 and have:
            return None
        raise FetchError(f"{url}: HTTP {e.code} {e.reason}; the mirror does not serve {entry.path} "
                         "(try again later or pass another --mirror)") from None
    except (urllib.error.URLError, OSError) as e:
        reason = getattr(e, "reason", e)
        raise FetchError(f"cannot reach {host} ({reason}): check the network connection or proxy, or copy "
                         f"the files by hand into {dest.parent.parent} (docs/data.md lists them)") from None


def _receive(resp, part: Path, have: int, entry: DataFile, out: TextIO) -> None:
    """Append what the response carries to `part` (from scratch when have = 0), stopping past the size."""
    bar = _Progress(out, entry.path, entry.size, have)
    try:
        with open(part, "ab" if have else "wb") as f:
            while chunk := resp.read(CHUNK):
                f.write(chunk)
                bar.update(len(chunk))
                if f.tell() > entry.size:
                    break
    except (OSError, http.client.HTTPException):  # a dropped connection: IncompleteRead, reset
        pass  # what arrived stays in .part; the size check reports it
    finally:
        bar.close()


def _verify(part: Path, entry: DataFile, url: str, host: str) -> None:
    got = part.stat().st_size
    if got < entry.size:
        raise FetchError(f"download of {entry.path} from {host} interrupted after {got} of {entry.size} bytes; "
                         "run the same command again to resume")
    sha = sha256_of(part)
    if got != entry.size or sha != entry.sha256:
        part.unlink()
        raise FetchError(f"{url} is not the expected file ({got} bytes, sha256 {sha[:12]}..., expected {entry.size} "
                         f"bytes, {entry.sha256[:12]}...); deleted it; try again later or pass another --mirror")


def fetch(target: Path, files: Iterable[DataFile], mirror: str | None = None, out: TextIO = sys.stderr,
          timeout_s: float = TIMEOUT_S) -> tuple[list[Path], list[str]]:
    """Download every file of ``files`` that ``target`` lacks or holds damaged.

    Returns (files written, files that no mirror serves); raises FetchError on the first failed download.
    """
    written: list[Path] = []
    unavailable: list[str] = []
    for entry in files:
        dest = target / entry.path
        plain = known(entry.path.removesuffix(".gz").removesuffix(".xz"))  # the readers take this form too
        if _is_valid(dest, entry) or (plain is not entry and plain is not None
                                      and _is_valid(target / plain.path, plain)):
            continue
        url = _url(entry, mirror)
        if url is None:
            unavailable.append(entry.path)
            continue
        _download(entry, url, dest, out, timeout_s)
        written.append(dest)
    return written, unavailable
