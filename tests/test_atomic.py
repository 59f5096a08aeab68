"""firmware_proto/atomic.py: the one temp + fsync + rename writer every part uses (checkpoints, models, logs)."""

from __future__ import annotations

import os
import re
from pathlib import Path

import pytest

from firmware_proto.atomic import atomic_open, atomic_path, atomic_write_bytes, atomic_write_text

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def umask_022():
    old = os.umask(0o022)
    yield
    os.umask(old)


def test_write_replaces_whole_file_with_mode_0644(tmp_path: Path, umask_022) -> None:
    p = tmp_path / "sub" / "f.bin"
    atomic_write_bytes(p, b"one")
    atomic_write_text(p, "two")
    assert p.read_text() == "two"
    assert p.stat().st_mode & 0o777 == 0o644
    assert sorted(x.name for x in p.parent.iterdir()) == ["f.bin"]


def test_a_writer_by_name_keeps_its_suffix_and_the_result_is_0644(tmp_path: Path, umask_022) -> None:
    p = tmp_path / "plot.png"
    with atomic_path(p, ".png") as tmp:
        assert tmp.parent == tmp_path and tmp.name.endswith(".tmp.png") and tmp.name.startswith("plot.png.")
        tmp.write_bytes(b"\x89PNG")
        assert not p.exists()  # nobody sees the file before it is complete
    assert p.read_bytes() == b"\x89PNG" and p.stat().st_mode & 0o777 == 0o644
    assert [x.name for x in tmp_path.iterdir()] == ["plot.png"]


def test_a_program_stays_executable(tmp_path: Path, umask_022) -> None:
    p = tmp_path / "prog"
    with atomic_path(p, executable=True) as tmp:
        tmp.write_text("#!/bin/sh\necho hi\n")
    assert p.stat().st_mode & 0o777 == 0o755


def test_failed_write_keeps_the_old_file_and_leaves_no_temp(tmp_path: Path) -> None:
    p = tmp_path / "f.txt"
    p.write_text("old")
    with pytest.raises(RuntimeError, match="boom"), atomic_open(p, "w") as f:
        f.write("half")
        raise RuntimeError("boom")
    assert p.read_text() == "old"
    assert sorted(x.name for x in tmp_path.iterdir()) == ["f.txt"]


def test_no_other_module_renames_files_into_place() -> None:
    # one definition: a rename-into-place anywhere else is a copy of this module's logic
    allowed = {ROOT / "firmware_proto" / "atomic.py",
               ROOT / "tools" / "cal_proto" / "ports.py"}  # swaps a symlink (the host-side port), not file data
    pattern = re.compile(r"os\.replace\(|os\.rename\(|\.rename\(|shutil\.move\(|\.replace\((tmp|path|p|lib)\)")
    offenders = [f"{p.relative_to(ROOT)}:{n}" for pkg in ("firmware_proto", "hil_sim", "runtime", "trainer", "tools")
                 for p in sorted((ROOT / pkg).rglob("*.py")) if p not in allowed
                 for n, line in enumerate(p.read_text().splitlines(), 1) if pattern.search(line)]
    assert not offenders, "use firmware_proto.atomic instead: " + ", ".join(offenders)
