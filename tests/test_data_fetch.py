"""`cal-train data fetch` against a real HTTP server in a thread, and the shipped data against its manifest."""

from __future__ import annotations

import hashlib
import http.server
import re
import shutil
import socket
import subprocess
import threading
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from trainer import cli
from trainer.data import fetch as F
from trainer.data.manifest import FILES, RAW, DataFile
from trainer.data.paths import REPO_ROOT

SHIPPED = [f for f in FILES if f.shipped]


@dataclass
class Mirror:
    """What the server should do, and what it saw."""

    root: Path
    url: str = ""
    corrupt: set[str] = field(default_factory=set)  # paths served with one byte flipped
    drop_after: dict[str, int] = field(default_factory=dict)  # paths whose connection dies after N bytes
    requests: list[tuple[str, str | None]] = field(default_factory=list)  # (path, Range header)
    sent: int = 0


def _handler(m: Mirror) -> type[http.server.BaseHTTPRequestHandler]:
    class H(http.server.BaseHTTPRequestHandler):
        protocol_version = "HTTP/1.1"

        def log_message(self, *a: object) -> None:
            pass

        def do_GET(self) -> None:  # noqa: N802 - http.server's name
            rel = self.path.lstrip("/")
            rng = self.headers.get("Range")
            m.requests.append((rel, rng))
            p = m.root / rel
            if not p.is_file():
                self.send_error(404)
                return
            data = bytearray(p.read_bytes())
            if rel in m.corrupt:
                data[len(data) // 2] ^= 0xFF
            start = int(re.fullmatch(r"bytes=(\d+)-", rng).group(1)) if rng else 0
            body = bytes(data[start:])
            self.send_response(206 if rng else 200)
            self.send_header("Content-Length", str(len(body)))
            if rng:
                self.send_header("Content-Range", f"bytes {start}-{len(data) - 1}/{len(data)}")
            self.end_headers()
            cut = m.drop_after.pop(rel, None)
            payload = body if cut is None else body[:cut]
            self.wfile.write(payload)
            m.sent += len(payload)
            if cut is not None:
                self.close_connection = True

    return H


@pytest.fixture
def mirror(tmp_path: Path) -> Iterator[Mirror]:
    root = tmp_path / "mirror"
    for f in SHIPPED:
        (root / f.path).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(REPO_ROOT / "data" / f.path, root / f.path)
    m = Mirror(root)
    srv = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _handler(m))
    t = threading.Thread(target=srv.serve_forever, daemon=True)
    t.start()
    m.url = f"http://127.0.0.1:{srv.server_address[1]}"
    yield m
    srv.shutdown()
    srv.server_close()


def test_fetch_fills_an_empty_data_dir_and_then_has_nothing_to_do(tmp_path: Path, mirror: Mirror,
                                                                   capsys: pytest.CaptureFixture[str]) -> None:
    target = tmp_path / "data"
    assert cli.main(["data", "fetch", "--data-dir", str(target), "--mirror", mirror.url]) == 0
    for f in SHIPPED:
        assert hashlib.sha256((target / f.path).read_bytes()).hexdigest() == f.sha256
    assert not list(target.rglob("*.part"))
    n = len(mirror.requests)
    assert n == len(SHIPPED)
    assert cli.main(["data", "fetch", "--data-dir", str(target), "--mirror", mirror.url]) == 0
    assert len(mirror.requests) == n and "all present" in capsys.readouterr().out  # verified, not re-fetched


def test_an_interrupted_download_resumes_with_a_range_request(tmp_path: Path, mirror: Mirror) -> None:
    entry = next(f for f in SHIPPED if f.path == "mnist/t10k-images-idx3-ubyte.gz")
    mirror.drop_after[entry.path] = 600_000
    with pytest.raises(F.FetchError, match=r"interrupted after 600000 of 1648877 bytes.*run the same command again"):
        F.fetch(tmp_path, [entry], mirror=mirror.url)
    part = tmp_path / (entry.path + ".part")
    assert part.stat().st_size == 600_000 and not (tmp_path / entry.path).exists()
    mirror.sent = 0
    written, _ = F.fetch(tmp_path, [entry], mirror=mirror.url)
    assert written == [tmp_path / entry.path] and not part.exists()
    assert mirror.requests[-1] == (entry.path, "bytes=600000-") and mirror.sent == entry.size - 600_000
    assert hashlib.sha256(written[0].read_bytes()).hexdigest() == entry.sha256


def test_a_sha_mismatch_deletes_the_download_and_says_so(tmp_path: Path, mirror: Mirror) -> None:
    entry = next(f for f in SHIPPED if f.path.endswith("test-labels.tar.gz"))
    mirror.corrupt.add(entry.path)
    with pytest.raises(F.FetchError) as ei:
        F.fetch(tmp_path, [entry], mirror=mirror.url)
    msg = str(ei.value)
    assert "is not the expected file" in msg and "deleted it" in msg and "\n" not in msg
    assert not (tmp_path / entry.path).exists() and not (tmp_path / (entry.path + ".part")).exists()


def test_a_damaged_file_in_place_is_replaced(tmp_path: Path, mirror: Mirror) -> None:
    entry = next(f for f in SHIPPED if f.path.endswith("t10k-labels-idx1-ubyte.gz"))
    (tmp_path / entry.path).parent.mkdir(parents=True)
    (tmp_path / entry.path).write_bytes(b"not mnist")
    assert F.fetch(tmp_path, [entry], mirror=mirror.url)[0] == [tmp_path / entry.path]
    assert (tmp_path / entry.path).stat().st_size == entry.size


def test_a_file_the_mirror_lacks_is_a_one_line_http_error(tmp_path: Path, mirror: Mirror) -> None:
    ghost = DataFile("mnist/ghost.gz", 10, "0" * 64, False, None)
    with pytest.raises(F.FetchError, match=r"HTTP 404 .*does not serve mnist/ghost.gz"):
        F.fetch(tmp_path, [ghost], mirror=mirror.url)


def test_offline_is_one_line_and_exit_1(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    rc = cli.main(["data", "fetch", "--full", "--data-dir", str(tmp_path), "--mirror", f"http://127.0.0.1:{port}"])
    err = capsys.readouterr().err
    assert rc == 1 and err.count("\n") == 1
    assert err.startswith(f"error: cannot reach 127.0.0.1:{port}") and "copy the files by hand" in err
    assert not [p for p in tmp_path.rglob("*") if p.is_file()]


def test_files_without_a_canonical_mirror_are_named(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    no_url = [f for f in SHIPPED if f.url is None]
    assert {f.path for f in no_url} == {"pendigits/pendigits-orig.tra.xz",
                                        "mnist-stroke-sequences/test-sequences-sample.tar.gz"}
    written, unavailable = F.fetch(tmp_path, no_url)
    assert written == [] and unavailable == [f.path for f in no_url]


def test_a_plain_decompressed_copy_counts_as_present(tmp_path: Path) -> None:
    import lzma

    entry = next(f for f in SHIPPED if f.path == "pendigits/pendigits-orig.tra.xz")
    (tmp_path / "pendigits").mkdir()
    (tmp_path / "pendigits" / "pendigits-orig.tra").write_bytes(lzma.decompress((REPO_ROOT / "data" / entry.path)
                                                                                .read_bytes()))
    assert F.fetch(tmp_path, [entry]) == ([], [])  # nothing to fetch, nothing reported missing


def test_full_adds_the_training_splits_only() -> None:
    assert F.wanted(False) == SHIPPED
    extra = {f.path for f in F.wanted(True)} - {f.path for f in SHIPPED}
    assert extra == {"mnist/train-images-idx3-ubyte.gz", "mnist/train-labels-idx1-ubyte.gz",
                     "mnist-stroke-sequences/train-padded-leading.tar.gz",
                     "mnist-stroke-sequences/train-labels.tar.gz"}
    assert all(f.url and f.url.startswith("https://") for f in F.wanted(True) if not f.shipped)


def test_a_checkout_has_everything_it_ships(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["data", "fetch", "--data-dir", str(REPO_ROOT / "data")]) == 0
    assert "all present" in capsys.readouterr().out


def test_shipped_files_docs_and_manifest_agree() -> None:
    data = REPO_ROOT / "data"
    on_disk = {p.relative_to(data).as_posix() for p in data.rglob("*") if p.is_file()
               and "cache" not in p.parts and p.name != "README.md" and not p.name.endswith(".part")}
    fetched = {f.path for f in FILES if not f.shipped}
    assert on_disk - fetched == {f.path for f in SHIPPED}
    readme = (data / "README.md").read_text()
    docs = (REPO_ROOT / "docs" / "data.md").read_text()
    for f in SHIPPED:
        assert f"| `{f.path}` | {f.size} | `{f.sha256}` |" in readme, f.path
        assert hashlib.sha256((data / f.path).read_bytes()).hexdigest() == f.sha256
    for f in FILES + RAW:
        assert f"| `{f.path}` | {f.size} | `{f.sha256}` |" in docs, f.path
    assert sum(f.size for f in SHIPPED) < 4_000_000  # a few MB in all


def test_no_test_writers_in_the_repository() -> None:
    files = subprocess.run(["git", "ls-files"], cwd=REPO_ROOT, capture_output=True, text=True, check=True).stdout
    assert not [f for f in files.splitlines() if ".tes" in f.rsplit("/", 1)[-1]]
