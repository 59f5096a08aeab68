"""The "Where a change goes" table of docs/contracts.md is true: its files exist, and each change works
when made through exactly the places it names (the link backend case is tests/test_link_backends.py).
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOC = (ROOT / "docs" / "contracts.md").read_text()
SECTION = DOC.split("## Where a change goes", 1)[1].split("\n## ", 1)[0]
ROWS = {m.group(1): m.group(2) for m in re.finditer(r"^\| (a [^|]+?) \| (.+) \|$", SECTION, re.M)}


def test_the_table_has_the_changes_a_newcomer_makes() -> None:
    assert {"a fault kind", "a link backend", "a fitness term or function", "a servo model",
            "a control-table field"} <= set(ROWS)


@pytest.mark.parametrize("change", sorted(ROWS))
def test_every_file_the_table_names_exists(change: str) -> None:
    paths = [p for p in re.findall(r"`([^`\s]+)`", ROWS[change]) if "/" in p and "." in p.rsplit("/", 1)[-1]]
    assert paths, f"the row for {change} names no file"
    missing = [p for p in paths if "NAME" not in p and not (ROOT / p).exists()]
    assert not missing, f"{change}: docs/contracts.md names files that do not exist: {missing}"


def test_a_fault_kind_is_one_class_and_one_row(monkeypatch: pytest.MonkeyPatch) -> None:
    from firmware_proto.control_table import HardwareError
    from hil_sim import faults
    from hil_sim.emulator import Emulator

    class Seize(faults.TimedJointFault):  # a newcomer's fault: the joint jams and trips at once
        name, help = "seize", "jam a joint and trip its overload at a simulated time"

        def fire(self, target: faults.FaultTarget) -> None:
            target.stall(self.joint)
            target.overload(self.joint)

    monkeypatch.setitem(faults.FAULTS, Seize.name, Seize)
    with Emulator(faults="seize=elbow@0.05s") as emu:
        emu.advance(0.02)
        assert not emu.servos[1].hw_error
        emu.advance(0.05)
        assert emu.servos[1].hw_error & HardwareError.OVERLOAD and not emu.servos[0].hw_error


def test_a_servo_model_is_one_profile_table(tmp_path: Path) -> None:
    from firmware_proto.profile import load_profile
    from hil_sim.emulator import Emulator
    from hil_sim.servo_model import rise_and_overshoot, step_response

    shipped = (ROOT / "firmware_proto" / "profiles" / "scara_hobby_v1.toml").read_text()
    assert '[joints.pen]\nid = 3\nservo = "SG90"' in shipped
    text = shipped.replace('[joints.pen]\nid = 3\nservo = "SG90"', '[joints.pen]\nid = 3\nservo = "SLOW9G"')
    text += ("\n[servos.SLOW9G]\nspeed_dps = 200.0\nstall_torque_nm = 0.12\ndeadband_deg = 0.5\n"
             "backlash_deg = 0.5\nkp = 2.0\nkd = 0.05\n")
    path = tmp_path / "slow_pen.toml"
    path.write_text(text)
    prof = load_profile(path)
    assert prof.pen_joint.servo.name == "SLOW9G" and prof.pen_joint.servo.speed_dps == 200.0
    fast = step_response(load_profile().pen_joint, 1e-5, 0.0, 20.0)
    slow = step_response(prof.pen_joint, 1e-5, 0.0, 20.0)
    assert rise_and_overshoot(slow, 20.0)[0] > rise_and_overshoot(fast, 20.0)[0]  # the slower servo rises later
    with Emulator(prof) as emu:  # the emulator runs it with no code change
        emu.advance(0.05)


def test_a_fitness_field_is_a_recipe_key_with_no_loader_edit() -> None:
    from dataclasses import fields

    from trainer.fitness import FITNESS_FUNCTIONS, FITNESS_NAMES, FitnessConfig
    from trainer.recipe import load_recipe

    assert set(FITNESS_NAMES) == set(FITNESS_FUNCTIONS)  # the two places a new fitness function is named
    cfg = load_recipe("paper", 3, [f"fitness.{f.name}={getattr(FitnessConfig(), f.name)}"
                                   for f in fields(FitnessConfig) if f.type in ("float", "int")])
    assert cfg.fitness == FitnessConfig()
