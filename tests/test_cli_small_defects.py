"""Small defects of the command lines, a test each: a closed pipe, file modes, the decode example, the
CAN interface default."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from runtime import cli as runtime_cli
from tools.cal_proto import cli as proto_cli

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).parent))
from test_runtime_hil import models  # noqa: E402,F401  (the models fixture)


def test_dry_run_into_a_closed_pipe_exits_quietly(models: Path) -> None:  # noqa: F811
    """`cal-runtime --dry-run | head -1`: no BrokenPipeError traceback, the shell's 141 (128 + SIGPIPE)."""
    p = subprocess.Popen([sys.executable, "-m", "runtime.cli", "--digit", "3", "--models", str(models), "--dry-run",
                          "--count", "50"], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    assert p.stdout.readline().startswith(b"dry-run:")
    p.stdout.close()  # what head does after its first line
    err = p.stderr.read().decode()
    assert p.wait(timeout=120) == 141
    assert err == "", err


def test_saved_files_follow_the_umask_like_any_file(models: Path, tmp_path: Path) -> None:  # noqa: F811
    """A temp file is born 0600 (mkstemp); a saved one must be 0644 under the usual umask 022."""
    old = os.umask(0o022)
    try:
        assert runtime_cli.main(["--digit", "1", "--models", str(models), "--preview", "--save", str(tmp_path)]) == 0
    finally:
        os.umask(old)
    files = sorted(tmp_path.iterdir())
    assert len(files) == 3
    assert all((f.stat().st_mode & 0o777) == 0o644 for f in files), [oct(f.stat().st_mode) for f in files]


def test_decode_help_example_is_a_good_frame_and_a_no_field_access_is_bad(capsys) -> None:
    with pytest.raises(SystemExit):
        proto_cli.main(["decode", "--help"])
    example = re.search(r"e\.g\. ([0-9A-F]{3}#[0-9A-F]+)", capsys.readouterr().out).group(1)
    assert proto_cli.main(["decode", "--can", example]) == 0
    out = capsys.readouterr().out
    assert "present_position" in out and "1 good, 0 bad" in out
    for frame, why in (("601#020074", "address 1024 (no field)"), ("601#028400", "size 0 outside 1..4")):
        assert proto_cli.main(["decode", "--can", frame]) == 1
        out = capsys.readouterr().out
        assert why in out and "0 good, 1 bad" in out


def test_can_interface_default_is_the_same_in_cal_proto_and_cal_runtime() -> None:
    """Both build the link options from one table (link_backends.add_link_arguments): the interface
    defaults to 'from the channel' in both, so the same flags work in both."""
    ch = ["--can-channel", "/dev/ttyACM0@1000000"]
    rt = runtime_cli.build_parser().parse_args([*ch, "--digit", "3"])
    cp = proto_cli.build_parser().parse_args(["ping", *ch])
    assert rt.can_interface == cp.can_interface is None
