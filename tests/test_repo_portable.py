"""A clone is self-contained: committed data carries no machine paths, and nothing points at notes or
files outside the repository (issue 13, section 4)."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
# Built from parts so this file does not match itself.
OUTSIDE = ["../" + "shared", "/work/" + "shared", "PAPER" + "-NOTES", "SPIKE" + "-NOTES", "DESIGN" + ".md"]
ABSOLUTE = re.compile(r'"/(?:home|tmp|work|root|Users|mnt|var|opt)/[^"]*"')  # a JSON string holding a machine path


def tracked(*patterns: str) -> list[Path]:
    try:
        out = subprocess.run(["git", "ls-files", "-z", *patterns], cwd=REPO, capture_output=True, text=True, check=True)
    except (OSError, subprocess.CalledProcessError):
        pytest.skip("not a git checkout")
    return [REPO / p for p in out.stdout.split("\0") if p]


def test_committed_json_holds_no_machine_paths():
    bad = {str(p.relative_to(REPO)): ABSOLUTE.findall(p.read_text())[:2] for p in tracked("*.json")}
    assert not {k: v for k, v in bad.items() if v}


def test_nothing_points_at_files_outside_the_repository():
    hits = []
    for p in tracked():
        try:
            text = p.read_text()
        except (UnicodeDecodeError, IsADirectoryError, FileNotFoundError):
            continue  # binary files, and submodule-like entries
        hits += [f"{p.relative_to(REPO)}: {needle}" for needle in OUTSIDE if needle in text]
    assert not hits
