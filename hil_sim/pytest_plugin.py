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

Every test that starts its emulator through these fixtures runs once per firmware backend named by
`--firmware`, else `$CAL_HIL_FIRMWARE`, else the ini option `hil_firmware`, else `python`; with
more than one its test ids get a `[python]` / `[c]` part. cal-robot's own suite sets
`hil_firmware = "python,c"` (pyproject.toml), so every end-to-end test talks to both the Python
device and the C firmware; a user project gets the Python device unless it asks.
`@pytest.mark.firmware("python")` pins a test (or a module, via `pytestmark`) to the backends it
names: for tests of the emulator's own parts, which no firmware takes part in, and for tests that
start a backend of their own choosing (`"qemu"`). `hil_firmware` is the backend name.

Teardown stops each emulator (SIGTERM, kill after 5 s) and fails the test if it exited non-zero or
wrote `error:` / a traceback to stderr (e.g. the emulator failed on host data it was fed).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator

import pytest

from .harness import HilProcess


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption("--firmware", default=None, metavar="NAMES",
                     help="firmware backends the HIL tests run against, comma separated, e.g. python,c "
                          "(default: $CAL_HIL_FIRMWARE, else the ini option hil_firmware, else python)")
    parser.addini("hil_firmware", "firmware backends the HIL tests run against (comma separated)", default="python")


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line("markers", "hil: end-to-end tests that start the emulator (cal-hil) as a subprocess")
    config.addinivalue_line("markers", "firmware(*names): run this test's emulators on these backends only")
    firmwares(config)  # a bad --firmware is a usage error before anything is collected


def firmwares(config: pytest.Config) -> list[str]:
    """The backends of --firmware / $CAL_HIL_FIRMWARE / hil_firmware; an unknown name is a usage error naming the
    known ones."""
    from .backend import BACKENDS

    text = config.getoption("--firmware") or os.environ.get("CAL_HIL_FIRMWARE") or config.getini("hil_firmware")
    names = [n.strip() for n in text.split(",") if n.strip()]
    bad = [n for n in names if n not in BACKENDS]
    if bad or not names:
        raise pytest.UsageError(f"--firmware {text!r}: unknown backend {', '.join(bad) or '(none)'}; "
                                f"known: {', '.join(BACKENDS)}")
    return names


def pytest_generate_tests(metafunc: pytest.Metafunc) -> None:
    if "hil_firmware" not in metafunc.fixturenames:
        return
    mark = metafunc.definition.get_closest_marker("firmware")
    names = list(mark.args) if mark else firmwares(metafunc.config)
    metafunc.parametrize("hil_firmware", names, scope="module")


def _with_firmware(args: tuple[str, ...], firmware: str) -> tuple[str, ...]:
    return args if "--firmware" in args else (*args, "--firmware", firmware)


@pytest.fixture
def hil_factory(hil_firmware: str) -> Iterator[Callable[..., HilProcess]]:
    started: list[HilProcess] = []

    def start(*args: str) -> HilProcess:
        h = HilProcess.start(*_with_firmware(args, hil_firmware))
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
def hil_module(hil_firmware: str) -> Iterator[HilProcess]:
    h = HilProcess.start(*_with_firmware((), hil_firmware))
    yield h
    h.stop()
    problem = h.problems()
    assert problem is None, problem
