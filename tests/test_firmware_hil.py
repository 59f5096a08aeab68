"""Firmware in the loop: `cal-hil --firmware c` runs the C firmware (host build) behind the same pty and
slcan, and the project's end-to-end tests pass through it unchanged: cal-runtime digits over serial and
CAN, dynamixel-sdk, a fault-injection run (corruption, drops, latency) with no out-of-limit command, and
the classifier's verdict is the Python device's. The whole HIL suite on the C firmware is the documented
run `CAL_HIL_FIRMWARE=c pytest -m hil` (docs/firmware.md)."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
from dynamixel_sdk import COMM_SUCCESS, PacketHandler, PortHandler
from dynamixel_sdk import port_handler as sdk_port_handler

sys.path.insert(0, str(Path(__file__).parent))
from test_hil_dxl import test_sdk_pings_every_id_and_moves_a_servo as sdk_pings_and_moves  # noqa: E402
from test_runtime_hil import (  # noqa: E402
    check_outputs,
    device_counters,
    models,  # noqa: F401 (a fixture)
)
from test_runtime_hil import test_digits_over_can_slcan_without_torch as can_digit
from test_runtime_hil import test_every_digit_over_serial as serial_digit

from firmware_proto.control_table import XL430_MODEL_NUMBER  # noqa: E402
from runtime import cli  # noqa: E402
from tools import hil_verdicts  # noqa: E402

pytestmark = pytest.mark.hil


@pytest.fixture
def hil_c(hil_factory):
    """hil_factory, on the C firmware."""
    return lambda *args: hil_factory(*args, "--firmware", "c")


@pytest.mark.parametrize("digit", [2, 7])
def test_digit_over_serial_through_c(hil_c, models: Path, tmp_path: Path, digit: int) -> None:  # noqa: F811
    serial_digit(hil_c, models, tmp_path, digit)


def test_digit_over_can_through_c(hil_c, models: Path, tmp_path: Path) -> None:  # noqa: F811
    can_digit(hil_c, models, tmp_path, 1)


def test_dynamixel_sdk_drives_the_c_firmware(hil_c, monkeypatch) -> None:
    monkeypatch.setattr(sdk_port_handler, "LATENCY_TIMER", 100)
    h = hil_c()
    port = PortHandler(h.serial)
    assert port.openPort() and port.setBaudRate(1_000_000)
    try:
        ph = PacketHandler(2.0)
        assert ph.ping(port, 1) == (XL430_MODEL_NUMBER, COMM_SUCCESS, 0)
        sdk_pings_and_moves((port, ph), h)
        assert ph.write4ByteTxRx(port, 1, 116, 100) == (COMM_SUCCESS, 6)  # below the limit: DATA_LIMIT
    finally:
        port.closePort()


def test_fault_injection_through_c_applies_no_out_of_limit_command(hil_c, models: Path,  # noqa: F811
                                                                     tmp_path: Path) -> None:
    h = hil_c("--fast", "--serial", "pty", "--faults", "corrupt=0.002,drop_bytes=0.002,latency=2ms", "--seed", "5")
    rc = cli.main(["--port", h.serial, "--digit", "8", "--models", str(models), "--save", str(tmp_path),
                   "--retries", "10"])
    assert rc == 0
    check_outputs(tmp_path, 8)  # every streamed setpoint within the device's limits
    c = device_counters(h.serial)
    assert c["rejected"] == 0 and c["accepted"] > 0  # nothing outside the limits ever reached the firmware


def test_classifier_reads_the_same_digit_through_either_firmware(tmp_path: Path) -> None:
    rows = hil_verdicts.compare(["python", "c"], [4], tmp_path)
    assert rows[0]["same_verdict"], rows
