"""trainer/atomic.py: the trainer's one tmp + os.replace writer (checkpoints, ONNX export, data caches)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from trainer.atomic import atomic_open, atomic_write_bytes, atomic_write_text


def test_write_replaces_whole_file_with_normal_permissions(tmp_path: Path) -> None:
    p = tmp_path / "sub" / "f.bin"
    atomic_write_bytes(p, b"one")
    atomic_write_text(p, "two", fsync=True)
    assert p.read_text() == "two"
    umask = os.umask(0)
    os.umask(umask)
    assert p.stat().st_mode & 0o777 == 0o666 & ~umask
    assert sorted(x.name for x in p.parent.iterdir()) == ["f.bin"]


def test_failed_write_keeps_the_old_file_and_leaves_no_temp(tmp_path: Path) -> None:
    p = tmp_path / "f.txt"
    p.write_text("old")
    with pytest.raises(RuntimeError, match="boom"), atomic_open(p, "w") as f:
        f.write("half")
        raise RuntimeError("boom")
    assert p.read_text() == "old"
    assert sorted(x.name for x in tmp_path.iterdir()) == ["f.txt"]
