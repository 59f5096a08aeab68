"""`make demo` (python -m tools.demo): emulator + cal-runtime + classifier, torn down cleanly."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.hil
@pytest.mark.skipif(not (ROOT / "runtime" / "models" / "digit_3.onnx").exists(), reason="no shipped model yet")
def test_demo_writes_a_digit_and_reports_outputs_and_classifier(tmp_path: Path) -> None:
    out = subprocess.run([sys.executable, "-m", "tools.demo", "--digit", "3", "--save", str(tmp_path)], cwd=ROOT,
                         capture_output=True, text=True, timeout=180)
    assert out.returncode == 0, out.stderr
    for name in ("digit3_000.png", "digit3_000_board.png", "digit3_000.json", "hil/board.png"):
        assert (tmp_path / name).exists(), name
        assert str(tmp_path / name.split("/")[0]) in out.stdout
    assert "classifier" in out.stdout and ("reads " in out.stdout or "is not there" in out.stdout)
    ps = subprocess.run(["pgrep", "-f", f"hil_sim.cli.*{tmp_path}"], capture_output=True, text=True)
    assert ps.stdout.strip() == "", "the emulator was left running"
