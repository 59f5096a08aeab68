"""The step-contract checker passes on the emulator and catches an emulator that breaks the contract."""

from __future__ import annotations

import dataclasses

import pytest

from hil_sim.backend import BACKENDS
from hil_sim.backend_python import PythonBackend
from hil_sim.board import Whiteboard
from hil_sim.checker import ContractViolation, assert_contract, check_emulator
from hil_sim.emulator import Emulator


@pytest.mark.parametrize("seed", [1, 2])
def test_emulator_keeps_the_step_contract(seed: int) -> None:
    rep = assert_contract(Emulator(seed=seed), actions=150, seed=seed)
    assert rep.actions == 150 and rep.checks == 151 and rep.sim_s > 4.0


class _DrawsInTheAir(Whiteboard):
    """A broken brush model: it inks even when the brush is above the board."""

    def sample(self, x_mm: float, y_mm: float, z: float) -> None:
        super().sample(x_mm, y_mm, min(z, self._contact - 0.5))
        self.max_inked_z = max(self.max_inked_z, z)


class _NeverLetsGo(PythonBackend):
    """A broken firmware: torque-off writes are acknowledged but the servos keep driving."""

    def _on_torque(self, dev_id: int, enabled: bool) -> None:
        if enabled:
            super()._on_torque(dev_id, enabled)


def test_checker_catches_ink_above_contact() -> None:
    emu = Emulator(seed=1)
    emu.board = _DrawsInTheAir(emu.profile)
    # and the arm reports every step as touching (a brush model that thinks contact is at z = 5)
    pen = dataclasses.replace(emu.profile.pen, contact_z=5.0)
    emu.arm.profile = dataclasses.replace(emu.profile, pen=pen)
    with pytest.raises(ContractViolation, match="ink laid at z"):
        assert_contract(emu, actions=60, seed=3)


def test_checker_catches_motion_with_torque_off(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(BACKENDS, "never-lets-go", _NeverLetsGo)  # a firmware backend is one table row
    rep = check_emulator(Emulator(seed=1, firmware="never-lets-go"), actions=150, seed=3)
    assert not rep.ok and any("with torque off" in v for v in rep.violations), rep.violations[:3]
