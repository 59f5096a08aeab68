"""Data-directory resolution, cache location and the missing-data messages (library and CLI)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from trainer import cli
from trainer.data import paths
from trainer.data.paths import DataMissingError, cache_dir, resolve_data_dir


def test_resolution_order(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    explicit, env, repo = tmp_path / "explicit", tmp_path / "env", tmp_path / "repo"
    user = tmp_path / "xdg-data" / "cal-robot" / "data"
    for d in (explicit, env, repo / "data", user):
        (d / "mnist").mkdir(parents=True)
    (repo / "pyproject.toml").write_text("")
    monkeypatch.setattr(paths, "REPO_ROOT", repo)
    monkeypatch.setenv("XDG_DATA_HOME", str(tmp_path / "xdg-data"))
    monkeypatch.setenv("CAL_DATA_DIR", str(env))
    assert resolve_data_dir(explicit) == explicit
    assert resolve_data_dir() == env
    monkeypatch.delenv("CAL_DATA_DIR")
    assert resolve_data_dir() == repo / "data" and paths.fetch_target() == repo / "data"
    (repo / "data" / "mnist").rmdir()  # an empty data/ (e.g. only a cache) does not hide the user's copy
    assert resolve_data_dir() == user
    (repo / "pyproject.toml").unlink()  # an installed package (no checkout around it) fetches into the user dir
    assert paths.fetch_target() == user and paths.fetch_target(explicit) == explicit


def test_the_checkout_finds_its_own_data_without_env_or_home(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("CAL_DATA_DIR", raising=False)
    monkeypatch.setenv("HOME", str(tmp_path))
    monkeypatch.delenv("XDG_DATA_HOME", raising=False)
    monkeypatch.chdir(tmp_path)
    assert resolve_data_dir() == paths.REPO_ROOT / "data"


def test_missing_directories_give_one_line_messages(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    with pytest.raises(DataMissingError, match="from --data-dir"):
        resolve_data_dir(tmp_path / "nope")
    monkeypatch.setenv("CAL_DATA_DIR", str(tmp_path / "also-nope"))
    with pytest.raises(DataMissingError, match=r"from \$CAL_DATA_DIR"):
        resolve_data_dir()
    monkeypatch.delenv("CAL_DATA_DIR")
    monkeypatch.setenv("XDG_DATA_HOME", str(tmp_path / "empty"))
    monkeypatch.setattr(paths, "REPO_ROOT", tmp_path / "a" / "repo")  # nothing found anywhere
    with pytest.raises(DataMissingError) as ei:
        resolve_data_dir()
    msg = str(ei.value)
    assert "no data directory found" in msg and "cal-train data fetch" in msg and "docs/data.md" in msg
    assert "\n" not in msg and "shared" not in msg


def test_cache_dir_falls_back_when_the_data_dir_is_read_only(tmp_path: Path,
                                                             monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    writable = tmp_path / "rw"
    (writable / "pendigits").mkdir(parents=True)
    assert cache_dir(writable) == writable / "cache" and (writable / "cache").is_dir()
    read_only = tmp_path / "ro"
    (read_only / "pendigits").mkdir(parents=True)
    os.chmod(read_only, 0o555)
    try:
        assert cache_dir(read_only) == tmp_path / "xdg" / "cal-robot"
        assert not (read_only / "cache").exists()
    finally:
        os.chmod(read_only, 0o755)


def test_cli_reports_missing_data(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "pendigits").mkdir()
    rc = cli.main(["data", "--digit", "3", "--out", str(tmp_path / "x.png"), "--data-dir", str(tmp_path)])
    err = capsys.readouterr().err
    assert rc == 1 and err.startswith("error: missing pen-digits file") and err.count("\n") == 1
    assert not (tmp_path / "x.png").exists()


def test_cli_draws_a_png(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "d7.png"
    assert cli.main(["data", "--digit", "7", "--out", str(out)]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 10_000


def test_data_layer_does_not_import_torch() -> None:
    import subprocess
    import sys

    code = ("import sys, trainer.data.labels, trainer.data.mnist, trainer.data.strokes_mnist, trainer.data.cli; "
            "sys.exit(1 if 'torch' in sys.modules else 0)")
    assert subprocess.run([sys.executable, "-c", code], timeout=60).returncode == 0
