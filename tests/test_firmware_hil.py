"""Firmware in the loop: every HIL end-to-end test runs against both the Python device and the C firmware
(the `hil_firmware` parametrisation of the pytest plugin: their ids end in `[python]` / `[c]`). Here,
what is the C firmware's own: all ten digits read by the classifier the same through it as through
the Python device, dynamixel-sdk driving it, and a fault-injection run (corruption, drops, latency)
through it that finishes with no out-of-limit command applied."""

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

from firmware_proto.control_table import XL430_MODEL_NUMBER  # noqa: E402
from runtime import cli  # noqa: E402
from tools import hil_verdicts  # noqa: E402

pytestmark = [pytest.mark.hil, pytest.mark.firmware("c")]


def test_dynamixel_sdk_drives_the_c_firmware(hil_factory, monkeypatch) -> None:
    monkeypatch.setattr(sdk_port_handler, "LATENCY_TIMER", 100)
    h = hil_factory()
    assert "--firmware" in h.args and "c" in h.args
    port = PortHandler(h.serial)
    assert port.openPort() and port.setBaudRate(1_000_000)
    try:
        ph = PacketHandler(2.0)
        assert ph.ping(port, 1) == (XL430_MODEL_NUMBER, COMM_SUCCESS, 0)
        sdk_pings_and_moves((port, ph), h)
        assert ph.write4ByteTxRx(port, 1, 116, 100) == (COMM_SUCCESS, 6)  # below the limit: DATA_LIMIT
    finally:
        port.closePort()


def test_fault_injection_through_c_applies_no_out_of_limit_command(hil_factory, models: Path,  # noqa: F811
                                                                     tmp_path: Path) -> None:
    h = hil_factory("--fast", "--serial", "pty", "--faults", "corrupt=0.002,drop_bytes=0.002,latency=2ms",
                    "--seed", "5")
    rc = cli.main(["--port", h.serial, "--digit", "8", "--models", str(models), "--save", str(tmp_path),
                   "--retries", "10"])
    assert rc == 0
    check_outputs(tmp_path, 8)  # every streamed setpoint within the device's limits
    c = device_counters(h.serial)
    assert c["rejected"] == 0 and c["accepted"] > 0  # nothing outside the limits ever reached the firmware


def test_all_ten_digits_read_the_same_through_c_as_through_python(tmp_path: Path) -> None:
    rows = hil_verdicts.compare(["python", "c"], list(range(10)), tmp_path)
    assert [r["digit"] for r in rows] == list(range(10))
    assert all(r["same_verdict"] and r["c"] is not None for r in rows), rows
