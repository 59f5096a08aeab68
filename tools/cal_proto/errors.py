"""The one error type cal-proto's own code raises; main() prints it as a single `error: ...` line."""

from __future__ import annotations


class ToolError(Exception):
    """A user-facing problem (bad argument, missing port, refused command) with what to do about it."""
