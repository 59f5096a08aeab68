"""Direct DYNAMIXEL mode end to end: `cal-hil --topology dxl-direct` (servo ids only, no bridge) on a real pty.

The official dynamixel-sdk drives it as a user's own script would; cal-runtime writes all ten digits
through it with the closed loop and the classifier reads them as the bridge path's writes are read; a
wrong profile is refused in one line before torque, with no servo moved.
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
from dynamixel_sdk import COMM_SUCCESS, GroupSyncRead, GroupSyncWrite, PacketHandler, PortHandler
from dynamixel_sdk import port_handler as sdk_port_handler

from firmware_proto.control_table import SERVO_TABLE, deg_to_ticks, ticks_to_deg
from firmware_proto.device_direct import BUS_WATCHDOG_ERROR
from firmware_proto.link import open_link
from firmware_proto.profile import PROFILES_DIR, load_profile
from firmware_proto.servo_models import DXL_MODELS
from runtime import cli

# the servos alone on the bus: no bridge, so no bridge firmware to choose (cal-hil serves dxl-direct)
pytestmark = [pytest.mark.hil, pytest.mark.firmware("python")]

DIRECT = PROFILES_DIR / "xl430_direct_v1.toml"
PROFILE = load_profile(DIRECT)
F = SERVO_TABLE.by_name
MODELS = Path(__file__).resolve().parents[1] / "runtime" / "models"


def start(hil_factory, *args: str):
    return hil_factory("--fast", "--serial", "pty", "--profile", str(DIRECT), "--topology", "dxl-direct", *args)


def servo_state(port: str) -> dict[int, dict[str, int]]:
    with open_link("serial", port, timeout_s=0.05, retries=8, bridge_id=-1) as link:
        link.fence_id = 1
        return {i: {n: int(link.read_field(i, n)) for n in ("torque_enable", "goal_position", "bus_watchdog")}
                for i in (1, 2, 3)}


@pytest.fixture(autouse=True)
def _patient_sdk(monkeypatch):
    monkeypatch.setattr(sdk_port_handler, "LATENCY_TIMER", 100)  # a loaded CI machine is a slow adapter


def _ok(result: int, error: int) -> None:
    assert result == COMM_SUCCESS and error == 0, (result, error)


def test_dynamixel_sdk_drives_the_direct_bus_as_a_users_script_would(hil_factory) -> None:
    h = start(hil_factory)
    port, ph = PortHandler(h.serial), PacketHandler(2.0)
    assert port.openPort() and port.setBaudRate(1_000_000)
    try:
        for sid in (1, 2, 3):
            model, r, e = ph.ping(port, sid)
            _ok(r, e)
            assert model == DXL_MODELS["XL430-W250"].number
            number, r, e = ph.read2ByteTxRx(port, sid, F["model_number"].address)
            _ok(r, e)
            assert number == model
        _, r, _ = ph.ping(port, 200)
        assert r != COMM_SUCCESS, "no bridge on a direct bus"
        for sid in (1, 2, 3):
            _ok(*ph.write1ByteTxRx(port, sid, F["torque_enable"].address, 1))
        _ok(*ph.write4ByteTxRx(port, 1, F["goal_position"].address, deg_to_ticks(80.0)))
        gsw = GroupSyncWrite(port, ph, F["goal_position"].address, 4)
        goals = {2: deg_to_ticks(100.0), 3: deg_to_ticks(70.0)}
        for sid, t in goals.items():
            assert gsw.addParam(sid, list(int(t).to_bytes(4, "little")))
        assert gsw.txPacket() == COMM_SUCCESS
        goals[1] = deg_to_ticks(80.0)
        for _ in range(400):  # poll `moving` like any DYNAMIXEL program
            if not any(ph.read1ByteTxRx(port, sid, F["moving"].address)[0] for sid in (1, 2, 3)):
                break
        gsr = GroupSyncRead(port, ph, F["present_position"].address, 4)
        for sid in (1, 2, 3):
            assert gsr.addParam(sid)
        assert gsr.txRxPacket() == COMM_SUCCESS
        for sid, goal in goals.items():
            present = gsr.getData(sid, F["present_position"].address, 4)
            assert abs(ticks_to_deg(present) - ticks_to_deg(goal)) < 1.5, (sid, present, goal)
        pos, r, e = ph.read4ByteTxRx(port, 1, F["present_position"].address)
        _ok(r, e)
        assert abs(ticks_to_deg(pos) - 80.0) < 1.5
    finally:
        port.closePort()


@pytest.mark.parametrize("digit", range(10))
def test_every_digit_direct_reads_as_the_bridge_path_does(tmp_path: Path, digit: int) -> None:
    """Each digit through the bridge (hobby arm) and through three XL430s with no bridge: same verdict."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from tools.hil_verdicts import compare

    (row,) = compare(["python", "dxl-direct"], [digit], tmp_path, MODELS)
    assert row["dxl-direct"] is not None and row["same_verdict"], row
    doc = (tmp_path / "dxl-direct" / f"digit{digit}_000.json").read_text()
    assert '"topology": "dxl-direct"' in doc and '"complete": true' in doc


def _refused(capsys, port: str, *extra: str, profile: Path | None = DIRECT) -> str:
    args = ["--port", port, "--digit", "1", "--models", str(MODELS), *extra]
    if profile is not None:
        args += ["--profile", str(profile)]
    rc = cli.main(args)
    err = capsys.readouterr().err.strip()
    assert rc != 0 and err.startswith("error: ") and len(err.splitlines()) == 1, err
    return err


def _edited(tmp_path: Path, old: str, new: str) -> Path:
    text = DIRECT.read_text()
    assert old in text
    p = tmp_path / f"arm{len(list(tmp_path.glob('arm*.toml')))}.toml"
    p.write_text(text.replace(old, new, 1))
    return p


def test_wrong_profiles_are_refused_before_torque_and_nothing_moves(hil_factory, tmp_path: Path, capsys) -> None:
    h = start(hil_factory)
    before = servo_state(h.serial)
    assert not any(s["torque_enable"] for s in before.values())
    cases = [
        ((), None, "a DYNAMIXEL arm without a bridge"),  # no profile: the runtime looks for a bridge
        ((), tmp_path / "missing.toml", "not found"),
        ((), _edited(tmp_path, "[links]", "[links]\nlength = 3"), "unknown key 'length' in [links]"),
        ((), _edited(tmp_path, "max_deg = 179.0", "max_deg = 185.0"), "outside the servo's tick range"),
        ((), _edited(tmp_path, "center_mm = [0.0, 130.0]", "center_mm = [0.0, 230.0]"), "reach"),
        ((), _edited(tmp_path, 'id = 2\nmodel = "XL430-W250"', 'id = 2\nmodel = "XM430-W350"'),
         "reports XL430-W250 (1060)"),
        ((), _edited(tmp_path, "max_deg = 150.0", "max_deg = 140.0"), "disagrees with servo 2 (elbow)"),
        ((), _edited(tmp_path, "id = 3\n", "id = 7\n"), "servo id 7 (pen) does not answer"),
    ]
    for extra, profile, why in cases:
        err = _refused(capsys, h.serial, *extra, profile=profile)
        assert why in err, (why, err)
    assert servo_state(h.serial) == before, "a refused profile moved a servo or turned torque on"


def test_stored_limits_narrowed_on_a_servo_are_refused(hil_factory, capsys) -> None:
    h = start(hil_factory)
    with open_link("serial", h.serial, timeout_s=0.05, retries=8, bridge_id=-1) as link:
        link.fence_id = 1
        link.write_field(1, "max_position_limit", deg_to_ticks(120.0))
    before = servo_state(h.serial)
    err = _refused(capsys, h.serial, "--camera", h.camera)
    assert "disagrees with servo 1 (shoulder)" in err and "max_position_limit" in err
    assert servo_state(h.serial) == before


def test_bus_watchdog_left_by_a_silent_host_is_cleared_by_the_next(hil_factory, tmp_path: Path, capsys) -> None:
    """A run arms each servo's Bus Watchdog; after it exits the bus goes quiet and the servos stop, holding
    torque, goals refused. The next run clears the error (reported) and writes."""
    import time

    h = start(hil_factory)
    args = ["--port", h.serial, "--digit", "1", "--models", str(MODELS), "--profile", str(DIRECT),
            "--camera", h.camera, "--overwrite"]
    assert cli.main([*args, "--save", str(tmp_path / "a")]) == 0
    deadline = time.monotonic() + 10
    while not all(s["bus_watchdog"] == BUS_WATCHDOG_ERROR for s in servo_state(h.serial).values()):
        assert time.monotonic() < deadline, "the Bus Watchdog never tripped after the host went silent"
        time.sleep(1.0)
    assert all(s["torque_enable"] for s in servo_state(h.serial).values())
    assert cli.main([*args, "--save", str(tmp_path / "b")]) == 0
    out = capsys.readouterr()
    assert "re-enabling torque" in out.out
    assert '"complete": true' in (tmp_path / "b" / "digit1_000.json").read_text()


def test_arm_commands_in_direct_mode(hil_factory, capsys) -> None:
    """--status, --home, --pen, --estop and --clear-estop drive the servos' own tables (no bridge)."""
    h = start(hil_factory)
    with open_link("serial", h.serial, timeout_s=0.05, retries=8, bridge_id=-1) as link:
        link.fence_id = 1
        link.write_field(2, "profile_velocity", 50)  # a servo-side profile left by another program
    base = ["--port", h.serial, "--profile", str(DIRECT)]
    assert cli.main([*base, "--status"]) == 0
    with open_link("serial", h.serial, timeout_s=0.05, retries=8, bridge_id=-1) as link:
        link.fence_id = 1
        assert int(link.read_field(2, "profile_velocity")) == 0, "connect clears the servo-side profile"
    out = capsys.readouterr().out
    assert "dxl-direct: shoulder id 1 XL430-W250" in out and "id 3:" in out and "faults: none" in out
    assert cli.main([*base, "--home"]) == 0 and cli.main([*base, "--pen", "down"]) == 0
    st = servo_state(h.serial)
    assert all(s["torque_enable"] for s in st.values())
    pen = PROFILE.pen_joint
    assert ticks_to_deg(st[3]["goal_position"]) < pen.max_deg - 5, "the pen went down"
    # armed (or, on a slow machine, already tripped by the silence since that run ended)
    assert all(s["bus_watchdog"] in (PROFILE.watchdog_timeout_ms // 20, BUS_WATCHDOG_ERROR) for s in st.values())
    capsys.readouterr()
    assert cli.main([*base, "--estop"]) == 0
    assert "torque off on every servo" in capsys.readouterr().out
    assert not any(s["torque_enable"] for s in servo_state(h.serial).values())
    assert cli.main([*base, "--clear-estop"]) == 0
    assert all(s["bus_watchdog"] == 0 for s in servo_state(h.serial).values())


@pytest.mark.parametrize("fault, expect", [
    ("overload=elbow@1.2s", "servo 2: overload"),
    ("brownout=@1.2s", "brownout"),
])
def test_fault_mid_digit_in_direct_mode_lifts_the_pen(hil_factory, tmp_path: Path, capsys, fault: str,
                                                      expect: str) -> None:
    """The pen-up-on-error rule without a bridge: a servo fault mid-digit is one error line, the partial record
    is saved, and the pen (still powered) ends above the board."""
    import json

    h = start(hil_factory, "--faults", fault)
    rc = cli.main(["--port", h.serial, "--digit", "8", "--models", str(MODELS), "--profile", str(DIRECT),
                   "--camera", h.camera, "--save", str(tmp_path)])
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("error:")]
    assert rc == 1 and len(err) == 1 and expect in err[0], err
    doc = json.loads((tmp_path / "digit8_000.json").read_text())
    assert doc["complete"] is False and expect in "error: " + doc["error"]
    with open_link("serial", h.serial, timeout_s=0.05, retries=8, bridge_id=-1) as link:
        link.fence_id = 1
        pen_deg = ticks_to_deg(int(link.read_field(3, "present_position")))
    assert pen_deg > PROFILE.pen_z_to_deg(PROFILE.pen.contact_z), "the pen was left on the board"
