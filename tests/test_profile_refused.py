"""A wrong profile is refused, never ignored: missing file, unknown key, limits outside the servo's range,
a box the arm cannot reach, and a profile the device disagrees with (model number, link lengths, stored
servo limits). One line each, before torque goes on; against the emulator nothing moves."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from firmware_proto.control_table import deg_to_ticks
from firmware_proto.link import open_link
from firmware_proto.profile import DEFAULT_PROFILE, ProfileError, load_profile
from runtime import cli

SHIPPED = DEFAULT_PROFILE.read_text()


def moved(tmp_path: Path, center: str) -> Path:
    """The shipped profile with its writing box and the page it lies on both centred at `center`."""
    text, n = re.subn(r"^center_mm = \[0.0, 130.0\]", f"center_mm = {center}", SHIPPED, flags=re.M)
    assert n == 2
    p = tmp_path / "arm.toml"
    p.write_text(text)
    return p


def variant(tmp_path: Path, old: str, new: str, name: str = "arm.toml") -> Path:
    """The shipped profile with one line changed (the change must apply)."""
    text, n = re.subn(old, new, SHIPPED, count=1, flags=re.M)
    assert n == 1, old
    p = tmp_path / name
    p.write_text(text)
    return p


def one_error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: "), err
    return err[0]


@pytest.mark.parametrize("old, new, says", [
    (r"^upper_mm = 100.0", "upper_mm = 100.0\nupper_lenght_mm = 3", "unknown key 'upper_lenght_mm' in [links]"),
    (r"^\[bridge\]", "[brige]", "unknown key top-level table [brige]"),
    (r"^kd = 0.12", "kd = 0.12\nki = 1", "unknown key 'ki' in [servos.MG996R]"),
    (r"^home_deg = 90.0", "home_deg = 90.0\nhome = 1", "unknown key 'home' in [joints.shoulder]"),
    (r"^fore_mm = 100.0.*\n", "", "missing key 'fore_mm'"),
    (r"^max_deg = 179.0", "max_deg = 200.0", "outside the servo's tick range"),
    (r"^upper_mm = 100.0", 'upper_mm = "long"', "wrong type"),
])
def test_load_profile_refuses(tmp_path: Path, old: str, new: str, says: str) -> None:
    with pytest.raises(ProfileError, match=re.escape(says)):
        load_profile(variant(tmp_path, old, new))


def test_the_shipped_profile_loads() -> None:
    assert load_profile().name == "scara-hobby-v1"


@pytest.mark.parametrize("case, says", [
    ("missing", "device profile not found"),
    ("unknown", "unknown key 'pen_offset' in [pen]"),
    ("unreachable", "does not fit the arm"),
])
def test_runtime_refuses_before_opening_the_link(tmp_path: Path, capsys, case: str, says: str) -> None:
    """loop:// answers nothing: the refusal must come from the profile alone, for a real run and a dry run."""
    path = {"missing": lambda: tmp_path / "nonexistent.toml",
            "unknown": lambda: variant(tmp_path, r"^contact_z = 4.0", "contact_z = 4.0\npen_offset = 1"),
            "unreachable": lambda: moved(tmp_path, "[0.0, 230.0]"),
            }[case]()
    for extra in ([], ["--dry-run"]):
        rc = cli.main(["--port", "loop://", "--profile", str(path), "--digit", "3", *extra])
        line = one_error_line(capsys)
        assert rc == 1 and says in line, line


def torque_and_counters(port: str) -> tuple[list[int], int]:
    with open_link("serial", port, timeout_s=0.05, retries=8) as link:
        torque = [int(link.read_field(sid, "torque_enable")) for sid in (1, 2, 3)]
        return torque, int(link.read_field(200, "setpoints_accepted")) + int(link.read_field(200, "setpoints_rejected"))


@pytest.mark.hil
@pytest.mark.parametrize("old, new, says", [
    (r"^model_number = 0x0CA1", "model_number = 0x0CA2", "bridge model_number is 3233, the profile says 3234"),
    (r"^upper_mm = 100.0", "upper_mm = 102.0", "bridge upper_link is 1000, the profile says 1020"),
    (r"^elbow_branch = \"right\"", 'elbow_branch = "left"', "bridge elbow_branch"),
    (r"^id = 2$", "id = 4", "bridge elbow_id is 2, the profile says 4"),
])
def test_runtime_refuses_a_profile_the_device_disagrees_with(hil_factory, tmp_path: Path, capsys, old: str,
                                                             new: str, says: str) -> None:
    h = hil_factory("--fast", "--serial", "pty", "--no-camera")
    prof = variant(tmp_path, old, new)
    for args in (["--digit", "3"], ["--home"]):
        rc = cli.main(["--port", h.serial, "--profile", str(prof), *args])
        line = one_error_line(capsys)
        assert rc == 1 and says in line and "disagrees with the device" in line, line
    torque, setpoints = torque_and_counters(h.serial)
    assert torque == [0, 0, 0] and setpoints == 0


@pytest.mark.hil
def test_runtime_refuses_when_a_servo_stores_other_limits(hil_factory, tmp_path: Path, capsys) -> None:
    """The bridge agrees, but the shoulder servo's stored min_position_limit is not the profile's."""
    h = hil_factory("--fast", "--serial", "pty", "--no-camera")
    with open_link("serial", h.serial, timeout_s=0.05, retries=8) as link:
        link.write_field(1, "min_position_limit", deg_to_ticks(-5.0))
    rc = cli.main(["--port", h.serial, "--profile", str(DEFAULT_PROFILE), "--home"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 1 and err[-1].startswith("error: ")
    assert f"servo 1 (shoulder): its stored min_position_limit is {deg_to_ticks(-5.0)} ticks" in err[-1], err
    torque, setpoints = torque_and_counters(h.serial)
    assert torque == [0, 0, 0] and setpoints == 0


@pytest.mark.hil
def test_the_right_profile_is_accepted(hil_factory, capsys) -> None:
    h = hil_factory("--fast", "--serial", "pty", "--no-camera")
    rc = cli.main(["--port", h.serial, "--profile", str(DEFAULT_PROFILE), "--home"])
    out = capsys.readouterr()
    assert rc == 0 and "home" in out.out, out.err


def test_an_optional_gcode_table_is_left_to_its_reader(tmp_path: Path) -> None:
    p = tmp_path / "plotter.toml"
    p.write_text(SHIPPED + '\n[gcode]\npen = "m3"\n')
    assert load_profile(p).name == "scara-hobby-v1"
