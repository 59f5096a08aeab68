"""cal-proto and cal-runtime start where there is no tty/termios/pty (Windows), and cal-hil serves serial on
TCP for such hosts: cal-runtime writes a digit against `cal-hil --serial tcp` through a socket:// URL."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from hil_sim.harness import emulator

ROOT = Path(__file__).resolve().parents[1]
POSIX_ONLY = ("tty", "termios", "pty", "fcntl")
OURS = ("firmware_proto", "runtime", "tools", "hil_sim", "trainer")
# Loaded by every interpreter started with it on PYTHONPATH: any import of a POSIX-only module by a module
# of ours fails, as on Windows (also when the module is already loaded). Third-party code is left alone:
# pyserial, for one, imports termios in its POSIX backend and serialwin32 instead on Windows.
BLOCKER = f"""
import builtins
_real = builtins.__import__
def _import(name, globals=None, locals=None, fromlist=(), level=0):
    importer = (globals or {{}}).get("__name__", "")
    if level == 0 and name.split(".")[0] in {POSIX_ONLY!r} and importer.split(".")[0] in {OURS!r}:
        raise ModuleNotFoundError(f"No module named {{name!r}} (blocked for {{importer}}: as on Windows)")
    return _real(name, globals, locals, fromlist, level)
builtins.__import__ = _import
"""


@pytest.fixture
def no_posix_env(tmp_path: Path) -> dict[str, str]:
    (tmp_path / "sitecustomize.py").write_text(BLOCKER)
    return {**os.environ, "PYTHONPATH": f"{tmp_path}{os.pathsep}{ROOT}"}


def run(env: dict[str, str], *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, *args], env=env, capture_output=True, text=True, timeout=120, cwd=ROOT)


def run_main(env: dict[str, str], module: str, *args: str) -> subprocess.CompletedProcess:
    """`module.main(args)`, imported as itself (not as __main__, which the blocker would not see as ours)."""
    return run(env, "-c", f"import sys, {module} as m; sys.exit(m.main(sys.argv[1:]))", *args)


def test_the_blocker_blocks(no_posix_env: dict[str, str]) -> None:
    for mod in POSIX_ONLY:
        r = run(no_posix_env, "-c", f"exec('import {mod}', {{'__name__': 'runtime.probe'}})")
        assert r.returncode != 0 and "blocked for runtime.probe" in r.stderr, mod
    r = run(no_posix_env, "-c", "import firmware_proto.pty_serve as p; p.Pty()")  # the one place that needs tty
    assert r.returncode != 0 and "No module named 'tty'" in r.stderr, r.stderr


def test_parsers_build_and_help_without_posix_modules(no_posix_env: dict[str, str]) -> None:
    probe = ("import sys\n"
             "import tools.cal_proto.cli as p, runtime.cli as r, firmware_proto.link, firmware_proto.pty_serve\n"
             "p.build_parser(); r.build_parser()\n")
    r = run(no_posix_env, "-c", probe)
    assert r.returncode == 0, r.stderr
    for module in ("tools.cal_proto.cli", "runtime.cli"):
        r = run_main(no_posix_env, module, "--help")
        assert r.returncode == 0 and "usage:" in r.stdout, r.stderr
    r = run_main(no_posix_env, "tools.cal_proto.cli", "decode", "FF FF FD 00 01 03 00 01 19 4E")  # a ping frame
    assert r.returncode == 0 and "PING" in r.stdout.upper(), r.stdout + r.stderr


def test_dry_run_and_a_port_error_without_posix_modules(no_posix_env: dict[str, str]) -> None:
    r = run_main(no_posix_env, "runtime.cli", "--digit", "3", "--dry-run")
    assert r.returncode == 0 and "all within limits" in r.stdout, r.stderr
    # opening a port that is not there is the one-line error, not an ImportError of termios
    r = run_main(no_posix_env, "runtime.cli", "--port", "/nonexistent/ttyUSB9", "--status")
    assert r.returncode == 1 and r.stderr.startswith("error:") and "termios" not in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


@pytest.mark.hil
def test_runtime_writes_a_digit_against_cal_hil_serial_tcp(no_posix_env: dict[str, str], tmp_path: Path,
                                                           hil_firmware: str) -> None:
    with emulator("--fast", "--serial", "tcp", "--firmware", hil_firmware) as hil:
        assert hil.serial.startswith("socket://127.0.0.1:")
        out = tmp_path / "out"
        r = run_main(no_posix_env, "runtime.cli", "--port", hil.serial, "--digit", "3", "--save", str(out))
        assert r.returncode == 0, r.stderr
        assert "sample 0 seed 0:" in r.stdout and (out / "digit3_000.png").exists()
        from firmware_proto.link import open_link

        with open_link("serial", hil.serial, timeout_s=0.05, retries=8) as link:  # a second client, in turn
            accepted = int(link.read_field(200, "setpoints_accepted"))
            rejected = int(link.read_field(200, "setpoints_rejected"))
        assert accepted > 0 and rejected == 0
    assert hil.returncode == 0 and "error" not in hil.stderr.lower(), hil.stderr
