"""Shared pytest configuration: the HIL fixtures (docs/hil.md) and `data_file`."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import pytest

from trainer.data.manifest import known
from trainer.data.paths import DataMissingError, resolve_data_dir

pytest_plugins = ["hil_sim.testing"]  # HIL fixtures: hil, hil_factory, hil_module (docs/hil.md)


@pytest.fixture
def data_file() -> Callable[[str], Path]:
    """``data_file("mnist/train-labels-idx1-ubyte.gz")``: the file in the data directory, or a skip naming the
    command that fetches it (a clone carries only the shipped files, data/README.md)."""

    def get(rel: str) -> Path:
        try:
            p = resolve_data_dir() / rel
        except DataMissingError as e:
            pytest.skip(str(e))
        if not p.is_file():
            entry = known(rel)
            how = "cal-train data fetch --full" if entry is not None and not entry.shipped else "cal-train data fetch"
            pytest.skip(f"needs {rel}, which this data directory does not hold: run `{how}`")
        return p

    return get
