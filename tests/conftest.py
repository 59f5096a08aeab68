"""Shared pytest configuration: the HIL fixtures (docs/hil.md) and `data_file`."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import pytest

from trainer.data.manifest import known
from trainer.data.paths import DataMissingError, resolve_data_dir


def pytest_configure(config: pytest.Config) -> None:
    # The HIL fixtures come from the installed package's pytest11 entry point (cal_hil); a venv installed
    # before that entry point existed gets the same module here (`pip install -e .` registers it).
    if config.pluginmanager.get_plugin("cal_hil") is None:
        config.pluginmanager.import_plugin("hil_sim.pytest_plugin")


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
