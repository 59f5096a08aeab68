"""cal-proto one-shot commands over a real pty against firmware_proto's ControlTableDevice (no physics here;
the emulator runs in test_cal_proto_hil.py)."""

from __future__ import annotations

import pytest

from firmware_proto.control_table import deg_to_ticks
from firmware_proto.device import ControlTableDevice
from firmware_proto.profile import load_profile
from firmware_proto.pty_serve import PtyServer
from tools.cal_proto.cli import main


@pytest.fixture
def device():
    dev = ControlTableDevice(load_profile())
    with PtyServer(dev.feed) as srv:
        yield dev, srv.port


def run(capsys, *argv: str) -> tuple[int, str, str]:
    rc = main(list(argv))
    out = capsys.readouterr()
    return rc, out.out, out.err


def test_ping_all_default_ids(device, capsys):
    dev, port = device
    rc, out, _ = run(capsys, "ping", "--port", port)
    assert rc == 0
    for i in dev.ids:
        assert f"id {i} " in out
    assert out.count("model 1060 (XL430-W250)") == 3 and f"model {dev.profile.model_number}" in out


def test_ping_missing_id_is_reported_and_fails(device, capsys):
    _, port = device
    rc, out, _ = run(capsys, "ping", "--port", port, "--id", "7", "--timeout", "0.02", "--retries", "0")
    assert rc == 1 and "id 7: no reply" in out


def test_scan_finds_exactly_the_device_ids(device, capsys):
    dev, port = device
    rc, out, _ = run(capsys, "scan", "--port", port, "--bauds", "57600,1000000")
    assert rc == 0
    found = sorted({int(ln.split("id ")[1].split()[0]) for ln in out.splitlines() if ": id " in ln})
    assert found == list(dev.ids)
    assert "at 57600 baud" in out and f"-- {2 * len(dev.ids)} found" in out


def test_read_by_name_and_by_address(device, capsys):
    dev, port = device
    dev.set_internal(2, "present_position", 3000)
    rc, out, _ = run(capsys, "read", "2", "present_position", "--port", port)
    assert rc == 0 and "present_position [132, 4 B] = 3000 ticks = +83.7 deg" in out
    rc, out, _ = run(capsys, "read", "2", "0x84", "--port", port)
    assert rc == 0 and "= 3000 ticks" in out
    rc, out, _ = run(capsys, "read", "200", "176", "--size", "6", "--port", port)
    assert rc == 0 and "estop [176, 1 B] = 0" in out and "watchdog_timeout [178, 2 B] = 500 ms" in out


def test_write_applies_and_limit_refusal_names_the_limit(device, capsys):
    dev, port = device
    rc, out, _ = run(capsys, "write", "2", "goal_position", "2560", "--port", port)
    assert rc == 0 and dev.get(2, "goal_position") == 2560
    rc, out, err = run(capsys, "write", "2", "goal_position", "4000", "--port", port)
    lo, hi = deg_to_ticks(dev.profile.elbow.min_deg), deg_to_ticks(dev.profile.elbow.max_deg)
    assert rc == 1 and err.count("\n") == 1
    assert "DATA_LIMIT" in err and f"accepts {lo}..{hi} ticks" in err
    assert dev.get(2, "goal_position") == 2560


def test_write_eeprom_with_torque_on_is_an_access_error(device, capsys):
    dev, port = device
    assert run(capsys, "torque", "on", "--port", port)[0] == 0
    assert all(dev.get(i, "torque_enable") == 1 for i in (1, 2, 3))
    rc, _, err = run(capsys, "write", "1", "max_position_limit", "3000", "--port", port)
    assert rc == 1 and "ACCESS" in err and "turn torque off first" in err


def test_broadcast_write_is_read_back_from_every_servo(device, capsys):
    """Item 11: nobody answers a broadcast, so "wrote" is printed only when every servo holds the value."""
    dev, port = device
    before = [dev.get(i, "goal_position") for i in (1, 2, 3)]
    rc, out, err = run(capsys, "write", "254", "goal_position", "4095", "--port", port)
    assert rc == 1 and "wrote" not in out and "servo(s) 1, 2, 3 did not take it" in err and err.count("\n") == 1
    assert [dev.get(i, "goal_position") for i in (1, 2, 3)] == before
    rc, out, _ = run(capsys, "write", "254", "led", "1", "--port", port)
    assert rc == 0 and "wrote" in out and all(dev.get(i, "led") == 1 for i in (1, 2, 3))


def test_renumbering_onto_a_taken_id_says_so(device, capsys):
    """id 2 is within 0..252: "id accepts 0 .. 252" alone sent the user looking for a range problem."""
    dev, port = device
    rc, _, err = run(capsys, "write", "1", "id", "2", "--port", port)
    assert rc == 1 and "DATA_RANGE" in err and "another device already has" in err and err.count("\n") == 1
    assert dev.get(1, "id") == 1


def test_move_refuses_outside_limits_and_sends_nothing(device, capsys):
    dev, port = device
    before = dev.packets_handled
    rc, _, err = run(capsys, "move", "--joint", "elbow", "--deg", "170", "--port", port)
    assert rc == 1 and "outside the device's limits -150.0..+150.0 deg; nothing was sent" in err
    assert dev.get(2, "goal_position") == deg_to_ticks(dev.profile.elbow.home_deg)
    assert dev.packets_handled > before  # it read the limits ...
    rc, out, _ = run(capsys, "move", "--joint", "elbow", "--deg", "45", "--port", port)
    assert rc == 0 and dev.get(2, "goal_position") == deg_to_ticks(45)  # ... and a legal move goes through
    assert "turned it on for this move" in out and dev.get(2, "torque_enable") == 1


def test_move_limits_come_from_the_device_not_the_profile(device, capsys):
    dev, port = device
    dev.set_internal(2, "max_position_limit", deg_to_ticks(30))  # a servo whose EEPROM limit is tighter
    rc, _, err = run(capsys, "move", "--joint", "2", "--deg", "45", "--port", port)
    assert rc == 1 and "-150.0..+30.0 deg" in err


def test_pen_up_and_down_set_the_pen_servo(device, capsys):
    dev, port = device
    p = dev.profile
    assert run(capsys, "pen", "down", "--port", port)[0] == 0
    assert dev.get(3, "goal_position") == deg_to_ticks(p.pen_z_to_deg(min(2.0, p.pen.contact_z / 2)))
    assert run(capsys, "pen", "up", "--port", port)[0] == 0
    assert dev.get(3, "goal_position") == deg_to_ticks(p.pen_joint.max_deg)


def test_estop_latches_and_torque_on_is_then_refused(device, capsys):
    dev, port = device
    run(capsys, "torque", "on", "--port", port)
    rc, out, _ = run(capsys, "estop", "--port", port)
    assert rc == 0 and dev.estop_latched and "ESTOP" in out
    assert all(dev.get(i, "torque_enable") == 0 for i in (1, 2, 3))
    rc, _, err = run(capsys, "torque", "on", "--port", port)
    assert rc == 1 and "RESULT_FAIL" in err and "estop 0" in err


def test_reboot_clears_the_bridge_estop(device, capsys):
    dev, port = device
    run(capsys, "estop", "--port", port)
    rc, out, _ = run(capsys, "reboot", "--port", port)
    assert rc == 0 and "rebooted" in out and not dev.estop_latched


def test_table_dumps_every_field_with_values(device, capsys):
    dev, port = device
    rc, out, _ = run(capsys, "table", "--id", "2", "--id", "200", "--port", port)
    assert rc == 0
    for i in (2, 200):
        for f in dev.unit(i).table.fields:
            assert f" {f.name} " in out
    assert "profile_name             'scara-hobby-v1'" in out
    assert "max_position_limit       3755 ticks = +150.0 deg" in out


@pytest.mark.parametrize("argv, needle", [
    (["ping"], "no link: pass --port"),
    (["ping", "--port", "/dev/does-not-exist"], "cannot open serial port '/dev/does-not-exist'"),
    (["ping", "--port", "x", "--can-channel", "y"], "not both"),
    (["read", "2", "bogus_field", "--port", "PORT"], "no field 'bogus_field'"),
    (["read", "2", "133", "--port", "PORT"], "does not start a field"),
    (["write", "2", "goal_position", "abc", "--port", "PORT"], "not an integer"),
    (["move", "--joint", "wrist", "--deg", "1", "--port", "PORT"], "use shoulder, elbow, pen"),
    (["scan", "--ids", "1-999", "--port", "PORT"], "ids must be 0..252"),
])
def test_bad_arguments_and_missing_ports_one_line_errors(device, capsys, argv, needle):
    _, port = device
    rc, _, err = run(capsys, *[port if a == "PORT" else a for a in argv])
    assert rc != 0
    assert err.count("\n") == 1 and err.startswith("error: ") and needle in err


def test_silent_port_times_out_with_one_line(capsys):
    with PtyServer(lambda b: b"") as srv:  # a port with nothing answering: an unplugged arm
        rc, _, err = run(capsys, "read", "1", "id", "--port", srv.port, "--timeout", "0.02", "--retries", "1")
    assert rc == 1 and err.count("\n") == 1 and "no reply from id(s) [1]" in err


def test_usage_errors_exit_2(capsys):
    for argv in (["torque", "sideways", "--port", "p"], ["move", "--joint", "elbow", "--port", "p"]):
        with pytest.raises(SystemExit) as e:
            main(argv)
        assert e.value.code == 2
        assert capsys.readouterr().err.count("\n") == 1


def test_check_finds_a_servo_limit_narrower_than_the_bridge_and_its_fix_works(device, capsys):
    dev, port = device
    rc, out, _ = run(capsys, "check", "--port", port)
    assert rc == 0 and "-- 0 problem(s)" in out
    dev.set_internal(2, "max_position_limit", deg_to_ticks(74.9))  # a servo configured for another arm
    rc, out, _ = run(capsys, "check", "--port", port)
    assert rc == 1
    problem = [ln for ln in out.splitlines() if ln.startswith("PROBLEM  elbow (id 2)")]
    assert len(problem) == 1 and "DATA_LIMIT" in problem[0]
    fix = problem[0].split("Fix: ")[1].split("; ")
    want = deg_to_ticks(dev.profile.elbow.max_deg)
    assert fix == ["cal-proto torque off --id 2", f"cal-proto write 2 max_position_limit {want}"]
    for cmd in fix:  # the advice, run as printed, repairs it
        assert main(cmd.split()[1:] + ["--port", port]) == 0
    capsys.readouterr()
    rc, out, _ = run(capsys, "check", "--port", port)
    assert rc == 0 and dev.get(2, "max_position_limit") == want


def test_any_pyserial_url_works_and_a_spy_log_decodes(device, capsys, tmp_path):
    """pyserial's spy:// wraps the port and hexdumps both directions; decode reads that log back."""
    dev, port = device
    dev.set_internal(1, "present_position", 1234)
    spy = tmp_path / "spy.txt"
    rc, out, _ = run(capsys, "read", "1", "present_position", "--port", f"spy://{port}?file={spy}")
    assert rc == 0 and "= 1234 ticks" in out
    rc, out, _ = run(capsys, "decode", "--file", str(spy))
    assert rc == 0
    assert "host->dev READ id 1 (shoulder): 4 B at 132 (present_position)" in out
    assert "present_position [132, 4 B] = 1234 ticks" in out and "-- 2 good, 0 bad" in out
