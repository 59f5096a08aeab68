"""hil_sim package."""
