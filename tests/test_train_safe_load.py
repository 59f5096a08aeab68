"""Reliability item 6: a crafted checkpoint.pt / result.pt must not run code; it is refused unread."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch

from trainer import checkpoint as ckpt
from trainer.export import ExportError, load_result
from trainer.fit import run_dir


class _Evil:
    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_crafted_checkpoint_is_refused_without_running_it(tmp_path: Path) -> None:
    marker = tmp_path / "pwned"
    path = tmp_path / "checkpoint.pt"
    torch.save({"format": ckpt.CHECKPOINT_FORMAT, "version": "x", "config": {}, "state": _Evil(marker)}, path)
    with pytest.raises(ckpt.CheckpointError, match="objects other than tensors and plain data"):
        ckpt.load(path, {}, "x")
    assert not marker.exists()


def test_crafted_result_is_refused_without_running_it(tmp_path: Path) -> None:
    marker = tmp_path / "pwned"
    rd = run_dir(tmp_path, 3)
    rd.mkdir(parents=True)
    torch.save({"trainer_version": "x", "particle": _Evil(marker)}, rd / "result.pt")
    with pytest.raises(ExportError, match="objects other than tensors and plain data"):
        load_result(tmp_path, 3)
    assert not marker.exists()


def test_plain_data_round_trips_and_anything_else_is_not_saved(tmp_path: Path) -> None:
    blob = {"t": torch.arange(3.0), "nested": {"l": [1, 2.5, "s", None, True], "tu": (1, 2)}}
    ckpt.atomic_torch_save(blob, tmp_path / "ok.pt")
    back = ckpt.safe_torch_load(tmp_path / "ok.pt")
    assert torch.equal(back["t"], blob["t"]) and back["nested"]["l"] == blob["nested"]["l"]
    with pytest.raises(TypeError, match=r"result.bad is a _Evil"):
        ckpt.atomic_torch_save({"bad": _Evil(tmp_path / "m")}, tmp_path / "no.pt")
    assert not (tmp_path / "no.pt").exists()


def test_nothing_in_the_repository_unpickles_code() -> None:
    """The shipped code reads every torch file through safe_torch_load (weights_only=True) and unpickles
    nothing (tests may read back files they wrote themselves)."""
    root = Path(__file__).resolve().parents[1]
    parts = ("firmware_proto", "hil_sim", "runtime", "trainer", "tools")
    files = [p for part in parts for p in (root / part).rglob("*.py")]
    bad = [f"{p.relative_to(root)}:{i}" for p in files
           for i, ln in enumerate(p.read_text(errors="replace").splitlines(), 1)
           if "weights_only=False" in ln.replace(" ", "") or "pickle.load" in ln or "allow_pickle=True" in ln]
    assert not bad, bad
