"""cal-train's parser and its `data` subcommand do not import torch (fit/export load it when they run)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

# Run cal-train's main in a fresh interpreter, then report whether torch got imported.
PROBE = """
import sys
from trainer.cli import main
try:
    main(sys.argv[1:])
except SystemExit:
    pass
print("TORCH", "torch" in sys.modules)
"""


@pytest.mark.hil
@pytest.mark.parametrize("argv", [["--help"], ["data", "--help"], ["fit", "--digit", "12"]])
def test_parser_and_data_do_not_import_torch(argv: list[str]) -> None:
    p = subprocess.run([sys.executable, "-c", PROBE, *argv], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert "TORCH False" in p.stdout, (p.stdout, p.stderr)


@pytest.mark.hil
def test_fit_still_loads_torch_when_it_runs() -> None:
    """The probe can see torch: a bad fitness name is checked by trainer.fitness (which imports it)."""
    p = subprocess.run([sys.executable, "-c", PROBE, "fit", "--digit", "3", "--set", "fitness.name=eq99"], cwd=REPO,
                       capture_output=True, text=True, timeout=120)
    assert "fitness.name must be one of" in p.stderr and "TORCH True" in p.stdout, (p.stdout, p.stderr)
