"""The real binary in the loop: the cross-built Cortex-M0+ image in qemu-system-arm (mps2-an385) behind
`cal-hil --firmware qemu --realtime`. cal-runtime writes a digit over the image's own UART pty and the
classifier reads the same digit as through the Python device."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from firmware_proto.firmware import build
from firmware_proto.link import DeviceStatusError, open_link
from runtime import cli
from tools import hil_verdicts
from tools.demo import classify

pytestmark = [pytest.mark.hil, pytest.mark.firmware("qemu"), pytest.mark.skipif(
    not (shutil.which("qemu-system-arm") and shutil.which(build.ARM_GCC)),
    reason="qemu-system-arm or arm-none-eabi-gcc not installed (make firmware-tools installs them)")]
# QEMU shares the machine with the emulator and the host: a reply can take longer than a USB adapter's
QEMU_LINK = ["--timeout", "0.5", "--retries", "5"]


def test_qemu_image_answers_with_its_tables(hil_factory) -> None:
    h = hil_factory("--realtime", "--firmware", "qemu", "--no-camera")
    with open_link("serial", h.serial, timeout_s=0.5, retries=5) as link:
        assert link.read_field(200, "profile_name") == "scara-hobby-v1"
        link.write_field(1, "torque_enable", 1)
        with pytest.raises(DeviceStatusError, match="DATA_LIMIT"):
            link.write_field(1, "goal_position", 100)  # below the shoulder's limit: refused by the image
        assert int(link.read_field(200, "setpoints_rejected")) == 1


def test_a_digit_through_the_qemu_image_reads_as_through_python(hil_factory, tmp_path: Path) -> None:
    digit = 3
    models = hil_verdicts.ROOT / "runtime" / "models"
    # the Python device's run first: a fast-mode emulator trips its watchdog if QEMU starves this process
    want = classify(hil_verdicts.write_digit("python", digit, tmp_path / "python", models))
    h = hil_factory("--realtime", "--firmware", "qemu", "--seed", str(digit))
    rc = cli.main(["--port", h.serial, "--digit", str(digit), "--models", str(models), "--seed", str(digit),
                   "--save", str(tmp_path / "qemu"), *QEMU_LINK])
    assert rc == 0
    got = classify(tmp_path / "qemu" / f"digit{digit}_000.png")
    assert got is not None and want is not None
    assert got[0] == want[0] == digit
