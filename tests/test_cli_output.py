"""Command-line behaviour makers expect (issue 19 item 3): one table of exit codes in every --help, --json for
cal-runtime --dry-run / --status, -q / -v, and a quiet exit when stdout's reader goes away."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from firmware_proto.cli_common import EXIT_CODES
from runtime import cli

CLIS = [["runtime.cli"], ["tools.cal_proto"], ["hil_sim.cli"], ["trainer.cli"], ["trainer.evaluate.cli"]]


@pytest.mark.parametrize("mod", CLIS, ids=lambda m: m[0])
def test_every_help_lists_the_exit_codes(mod: list[str]) -> None:
    out = subprocess.run([sys.executable, "-m", *mod, "--help"], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "exit codes:" in out.stdout
    for code, text in EXIT_CODES:
        assert f"{code:>3}  {text}" in out.stdout


def test_dry_run_json_is_one_document_per_sample(capsys) -> None:
    assert cli.main(["--digit", "3", "--dry-run", "--count", "2", "--json"]) == 0
    lines = capsys.readouterr().out.splitlines()
    docs = [json.loads(ln) for ln in lines]  # nothing but JSON on stdout
    assert [d["sample"] for d in docs] == [0, 1] and all(d["digit"] == 3 and d["within_limits"] for d in docs)
    assert all(len(d["trajectory"]) == d["points"] and d["setpoints"] > 0 for d in docs)


def test_quiet_and_verbose(capsys) -> None:
    assert cli.main(["--digit", "1", "--dry-run", "-q"]) == 0
    assert capsys.readouterr().out == ""
    assert cli.main(["--digit", "1", "--dry-run"]) == 0
    assert "sample 0" in capsys.readouterr().out
    with pytest.raises(SystemExit) as e:  # one or the other
        cli.main(["--digit", "1", "--dry-run", "-q", "-v"])
    assert e.value.code == 2


def test_a_closed_pipe_is_a_quiet_exit() -> None:
    p = subprocess.Popen([sys.executable, "-m", "runtime.cli", "--digit", "3", "--dry-run", "--count", "40"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    p.stdout.readline()
    p.stdout.close()  # the reader goes away, as `| head -1` does
    err = p.stderr.read().decode()
    assert p.wait(timeout=120) == 141 and "Traceback" not in err and "BrokenPipe" not in err, err


@pytest.mark.hil
def test_status_json(hil, capsys) -> None:
    assert cli.main(["--port", hil.serial, "--status", "--json"]) == 0
    out = capsys.readouterr().out.splitlines()
    doc = json.loads(out[-1])
    assert "READY" in doc["flags"] and sorted(doc["servos"]) == ["1", "2", "3"]
