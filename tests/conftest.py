"""Shared pytest configuration."""

pytest_plugins = ["hil_sim.testing"]  # HIL fixtures: hil, hil_factory, hil_module (docs/hil.md)
