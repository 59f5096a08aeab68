"""Direct DYNAMIXEL mode, in process: the bus without a bridge, each servo's Bus Watchdog, the model rows,
and the profile keys of the topology (no emulator process, no pty)."""

from __future__ import annotations

from pathlib import Path

import pytest

from firmware_proto.control_table import SERVO_TABLE, deg_to_ticks, model_table
from firmware_proto.device_direct import BUS_WATCHDOG_ERROR, DirectDevice
from firmware_proto.packet import BROADCAST_ID, Ping, Read, StatusError, SyncWrite, Write, encode
from firmware_proto.profile import PROFILES_DIR, ProfileError, load_profile
from firmware_proto.servo_models import COMMON_FIELDS, DXL_MODELS
from firmware_proto.stream import StreamDecoder

DIRECT = PROFILES_DIR / "xl430_direct_v1.toml"
PROFILE = load_profile(DIRECT)
F = SERVO_TABLE.by_name


class Bus:
    """A DirectDevice on a simulated clock, spoken to in frames."""

    def __init__(self, profile=PROFILE) -> None:
        self.now = 0.0
        self.goals: list[tuple[int, int]] = []
        self.dev = DirectDevice(profile, on_goal=lambda i, t: self.goals.append((i, t)), clock=lambda: self.now)

    def ask(self, pkt) -> list:
        return StreamDecoder().feed(self.dev.feed(encode(pkt), now_s=self.now))

    def write(self, sid: int, name: str, value: int) -> int:
        f = F[name]
        (st,) = self.ask(Write(sid, f.address, f.encode(value)))
        return st.error & 0x7F

    def read(self, sid: int, name: str) -> int:
        f = F[name]
        (st,) = self.ask(Read(sid, f.address, f.size))
        return int(f.decode(st.data))


def test_only_the_servo_ids_answer() -> None:
    bus = Bus()
    assert sorted(st.id for st in bus.ask(Ping(BROADCAST_ID))) == [1, 2, 3]
    assert bus.ask(Ping(PROFILE.bridge_id)) == [] and bus.ask(Read(200, 0, 2)) == []
    for sid in (1, 2, 3):
        (st,) = bus.ask(Ping(sid))
        assert st.data[0] | st.data[1] << 8 == DXL_MODELS["XL430-W250"].number


def test_bus_watchdog_stops_the_servo_and_refuses_goals_until_cleared() -> None:
    """The e-manual's Bus Watchdog: only with torque on; silence > N x 20 ms -> stop, reads -1, goals refused."""
    bus = Bus()
    assert bus.write(1, "bus_watchdog", 5) == 0  # 100 ms
    bus.now = 1.0
    bus.dev.tick()
    assert bus.read(1, "bus_watchdog") == 5, "torque off: the watchdog must not act"
    assert bus.write(1, "torque_enable", 1) == 0
    bus.dev.set_internal(1, "present_position", deg_to_ticks(42.0))
    bus.now += 0.09
    bus.dev.tick()
    assert bus.read(1, "bus_watchdog") == 5  # 90 ms of silence: not yet (the read above talked, too)
    bus.now += 0.15
    bus.dev.tick()
    assert bus.dev.get(1, "bus_watchdog") == BUS_WATCHDOG_ERROR
    assert bus.goals[-1] == (1, deg_to_ticks(42.0)), "a tripped servo stops where it is"
    assert bus.dev.get(1, "torque_enable") == 1, "a Bus Watchdog stop keeps torque on"
    assert bus.write(1, "goal_position", deg_to_ticks(50.0)) == StatusError.DATA_RANGE
    bus.ask(SyncWrite(F["goal_position"].address, 4, {1: F["goal_position"].encode(deg_to_ticks(50.0))}))
    assert bus.dev.get(1, "goal_position") == deg_to_ticks(42.0), "a SYNC WRITE goal is refused too"
    assert bus.write(1, "bus_watchdog", 0) == 0
    assert bus.write(1, "goal_position", deg_to_ticks(50.0)) == 0
    assert bus.write(1, "bus_watchdog", 255) == StatusError.DATA_RANGE, "a host cannot write the error state"


@pytest.mark.parametrize("name", list(DXL_MODELS))
def test_every_model_row_keeps_the_fields_the_host_uses(name: str) -> None:
    t = model_table(name)
    for field in COMMON_FIELDS:
        assert (t[field].address, t[field].size) == (F[field].address, F[field].size), (name, field)
    assert t["model_number"].default == DXL_MODELS[name].number


def test_xm430_row_serves_its_model_number_and_current(tmp_path: Path) -> None:
    text = DIRECT.read_text().replace('model = "XL430-W250"', 'model = "XM430-W350"')
    (tmp_path / "xm.toml").write_text(text)
    bus = Bus(load_profile(tmp_path / "xm.toml"))
    (st,) = bus.ask(Ping(2))
    assert st.data[0] | st.data[1] << 8 == 1020
    assert "present_current" in bus.dev.unit(2).table and "present_load" not in bus.dev.unit(2).table


@pytest.mark.parametrize("edit, why", [
    (('topology = "dxl-direct"', 'topology = "usb"'), "topology = 'usb'"),
    (('model = "XL430-W250"', 'model = "XL999"'), "DYNAMIXEL model 'XL999'"),
    (("watchdog_timeout_ms = 500", "watchdog_timeout_ms = 9000"), "Bus Watchdog"),
    (("min_deg = -150.0", "min_deg = -190.0"), "outside the servo's tick range"),
    (('[joints.shoulder]', '[joints.shoulder]\noffset = 3'), "unknown key 'offset' in [joints.shoulder]"),
])
def test_a_wrong_direct_profile_is_refused_in_one_line(tmp_path: Path, edit: tuple[str, str], why: str) -> None:
    text = DIRECT.read_text()
    assert edit[0] in text
    (tmp_path / "p.toml").write_text(text.replace(edit[0], edit[1], 1))
    with pytest.raises(ProfileError) as e:
        load_profile(tmp_path / "p.toml")
    assert why in str(e.value) and "\n" not in str(e.value)


def test_direct_profile_needs_no_bridge_keys() -> None:
    assert PROFILE.topology == "dxl-direct" and PROFILE.model_number == 0
    assert [j.model for j in PROFILE.joints] == ["XL430-W250"] * 3
    assert load_profile().topology == "bridge"


@pytest.mark.parametrize("extra, why", [
    (("--firmware", "c"), "--topology dxl-direct has no bridge"),
    (("--can", "slcan"), "drop --can"),
])
def test_cal_hil_refuses_bridge_options_on_a_direct_bus(capsys, extra: tuple[str, ...], why: str) -> None:
    from hil_sim import cli as hil_cli

    assert hil_cli.main(["--topology", "dxl-direct", *extra]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and why in err and len(err.splitlines()) == 1


def test_a_direct_arm_over_can_is_refused() -> None:
    from firmware_proto.link_can import CanLink
    from runtime.driver import DeviceMismatch
    from runtime.driver_direct import DirectDriver

    with pytest.raises(DeviceMismatch, match="DYNAMIXEL serial"):
        DirectDriver(CanLink("virtual:direct-test"), PROFILE)
