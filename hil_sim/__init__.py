"""hil_sim: the hardware-in-the-loop emulator of the servo arm, brush and camera (docs/hil.md).

`Emulator` (hil_sim.emulator) is the device; `cal-hil` (hil_sim.cli) serves it on ptys and HTTP;
hil_sim.testing has the pytest fixtures; hil_sim.checker the step-contract checker. hil_sim
imports only firmware_proto.
"""
