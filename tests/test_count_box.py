"""--count N on one board never piles samples into one box: each sample gets its own box on the page
(tests/test_page.py), and a box that is not clean is refused (one line, pen up, before torque) unless
--overwrite."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

from runtime import cli

sys.path.insert(0, str(Path(__file__).parent))
from test_runtime_hil import assert_commands_within_limits, device_counters, models  # noqa: E402,F401

pytestmark = pytest.mark.hil


def test_count_on_one_board_refuses_the_inked_box(hil_factory, models: Path, tmp_path: Path, capsys) -> None:  # noqa: F811
    h = hil_factory("--fast", "--serial", "pty")
    run = ["--port", h.serial, "--digit", "3", "--models", str(models), "--count", "3"]
    assert cli.main([*run, "--save", str(tmp_path / "a")]) == 0  # three boxes on the page
    boxes = {tuple(json.loads((tmp_path / "a" / f"digit3_{i:03d}.json").read_text())["box"]["center_mm"])
             for i in range(3)}
    assert len(boxes) == 3
    capsys.readouterr()
    rc = cli.main([*run, "--save", str(tmp_path / "b")])  # the same page again, unwiped
    err = capsys.readouterr().err
    assert rc == 1
    lines = [ln for ln in err.splitlines() if ln.startswith("error:")]
    assert len(lines) == 1 and "already" in lines[0] and "--overwrite" in lines[0], err
    first = json.loads((tmp_path / "b" / "digit3_000.json").read_text())
    assert not first["complete"] and "--overwrite" in first["error"]
    assert first["setpoints_sent"] == 0 and first["points"] == []  # refused before anything moved
    assert not (tmp_path / "b" / "digit3_001.json").exists()
    assert device_counters(h.serial)["pen_deg"] > 60  # pen up (contact is at 72 deg, lifted 90)
    # said so, the same board is written over (and warned about)
    rc = cli.main(["--port", h.serial, "--digit", "3", "--models", str(models), "--overwrite", "--seed", "1",
                   "--save", str(tmp_path / "over")])
    assert rc == 0 and "already" in capsys.readouterr().err
    doc = json.loads((tmp_path / "over" / "digit3_000.json").read_text())
    assert doc["complete"] and doc["baseline_ink"] > 0.002
    assert_commands_within_limits(doc)
