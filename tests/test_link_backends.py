"""The link backend name table (firmware_proto/link_backends.py): both CLIs resolve their link through it.

A new backend is one module plus one table row: the test adds `tests/pty_device_link.py` as a row and
both `cal-proto` and `cal-runtime` reach a real device over a real pty through it, with no CLI edit.
"""

from __future__ import annotations

import argparse

import pytest

from firmware_proto import link_backends as LB
from firmware_proto.link import link_class
from runtime import cli as runtime_cli
from tools.cal_proto import cli as proto_cli


def parse(*argv: str) -> argparse.Namespace:
    ap = argparse.ArgumentParser()
    LB.add_link_arguments(ap)
    return ap.parse_args(argv)


def test_the_shorthand_and_the_generic_spelling_name_the_same_link() -> None:
    assert LB.link_target(parse("--port", "/dev/ttyUSB0")) == ("serial", "/dev/ttyUSB0", {"baudrate": 1_000_000})
    assert LB.link_target(parse("--link", "serial", "--channel", "/dev/ttyUSB0")) == \
        LB.link_target(parse("--port", "/dev/ttyUSB0"))
    assert LB.link_target(parse("--can-channel", "slcan:/dev/pts/4", "--can-node", "2")) == \
        ("can", "slcan:/dev/pts/4", {"node": 2})


@pytest.mark.parametrize(("argv", "message"), [
    ((), "no link: pass --port CHANNEL (serial) or --can-channel CHANNEL (can)"),
    (("--port", "a", "--can-channel", "b"), "give one link, not both: --port a and --can-channel b"),
    (("--link", "serial"), "--link and --channel go together"),
    (("--port", "a", "--can-node", "3"), "--can-node is an option of the can link; this link is serial"),
])
def test_a_wrong_link_is_one_clear_error(argv: tuple[str, ...], message: str) -> None:
    with pytest.raises(LB.LinkArgsError, match="^" + message.replace("(", r"\(").replace(")", r"\)")):
        LB.link_target(parse(*argv))


def test_every_row_names_a_real_link_class() -> None:
    from firmware_proto.link import Link

    for name in LB.BACKENDS:
        assert issubclass(link_class(name), Link)


@pytest.fixture
def pty_device_row(monkeypatch: pytest.MonkeyPatch) -> None:
    row = LB.Backend("pty_device_link:PtyDeviceLink", "--pty-device", "device profile served on a pty here")
    monkeypatch.setitem(LB.BACKENDS, "ptydev", row)


def test_a_new_backend_row_reaches_cal_proto(pty_device_row, capsys) -> None:
    assert proto_cli.main(["ping", "--link", "ptydev", "--channel", "shipped"]) == 0
    out = capsys.readouterr().out
    assert "id 1" in out and "1060" in out  # the XL430 model number of servo 1, read through the new link
    assert proto_cli.main(["read", "--pty-device", "shipped", "200", "protocol_version"]) == 0
    assert "protocol_version" in capsys.readouterr().out


def test_a_new_backend_row_reaches_cal_runtime(pty_device_row, capsys) -> None:
    assert runtime_cli.main(["--pty-device", "shipped", "--status"]) == 0
    out = capsys.readouterr().out
    assert "model 0x0CA1" in out and "status: READY" in out  # the bridge, read through the new link


def test_the_help_of_both_clis_lists_every_row(pty_device_row, capsys) -> None:
    for main, argv in ((runtime_cli.main, ["--help"]), (proto_cli.main, ["ping", "--help"])):
        with pytest.raises(SystemExit):
            main(argv)
        text = capsys.readouterr().out
        assert all(flag in text for flag in ("--pty-device", "--port", "--can-channel", "--can-node", "--link"))
