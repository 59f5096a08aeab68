"""pytest fixtures for testing host code against the emulator: `cal-hil` as a real subprocess on real ptys.

Installed with the package and registered through the `pytest11` entry point (`cal_hil`), so any
project that has cal-robot installed gets them; pytest is imported here only, when pytest loads the
plugin. The launcher itself is hil_sim.harness (no pytest).

Fixtures
- `hil`: one emulator per test, defaults (fast mode, serial pty, camera). A `HilProcess` with
  `.serial`, `.can_slcan`, `.slcan_channel`, `.camera`, `.stream` (None when not served) and `.args`.
- `hil_factory`: `hil_factory("--faults", "corrupt=0.01", "--can", "slcan")` starts one with extra
  `cal-hil` arguments; every process it started is stopped at the end of the test.
- `hil_module`: one default emulator shared by a whole test module (cheaper; tests must not
  depend on each other's state).

Teardown stops each emulator (SIGTERM, kill after 5 s) and fails the test if it exited non-zero or
wrote `error:` / a traceback to stderr (e.g. the emulator failed on host data it was fed).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator

import pytest

from .harness import HilProcess


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line("markers", "hil: end-to-end tests that start the emulator (cal-hil) as a subprocess")


@pytest.fixture
def hil_factory() -> Iterator[Callable[..., HilProcess]]:
    started: list[HilProcess] = []

    def start(*args: str) -> HilProcess:
        h = HilProcess.start(*args)
        started.append(h)
        return h

    yield start
    for h in started:
        h.stop()
    bad = [p for p in (h.problems() for h in started) if p]
    assert not bad, "; ".join(bad)


@pytest.fixture
def hil(hil_factory: Callable[..., HilProcess]) -> HilProcess:
    return hil_factory()


@pytest.fixture(scope="module")
def hil_module() -> Iterator[HilProcess]:
    h = HilProcess.start()
    yield h
    h.stop()
    problem = h.problems()
    assert problem is None, problem
