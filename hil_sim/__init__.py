"""hil_sim: the hardware-in-the-loop emulator of the servo arm, brush and camera (docs/hil.md).

`Emulator` (hil_sim.emulator) is the device; `cal-hil` (hil_sim.cli) serves it on ptys and HTTP;
hil_sim.harness starts it as a subprocess (the one launcher); hil_sim.pytest_plugin has the pytest
fixtures; hil_sim.checker the step-contract checker. hil_sim imports only firmware_proto.
"""
