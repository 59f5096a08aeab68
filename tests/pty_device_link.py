"""A link backend added the way docs/contracts.md says (one module + one row in firmware_proto/link_backends.py).

The arm's device state machine served on a real pseudo-terminal in this process, reached through
SerialLink. Channel: a device profile name or path ("shipped" = the shipped profile).
tests/test_link_backends.py registers it and drives both CLIs through it.
"""

from __future__ import annotations

from firmware_proto.device import ControlTableDevice
from firmware_proto.link_serial import SerialLink
from firmware_proto.profile import load_profile
from firmware_proto.pty_serve import PtyServer


class PtyDeviceLink(SerialLink):
    def __init__(self, channel: str, **options) -> None:
        super().__init__(channel, **options)
        self.profile_name = channel
        self._server: PtyServer | None = None

    def open(self) -> None:
        if self.is_open:
            return
        device = ControlTableDevice(load_profile(None if self.profile_name == "shipped" else self.profile_name))
        self._server = PtyServer(device.feed).start()
        self.channel = self._server.port
        super().open()

    def close(self) -> None:
        try:
            super().close()
        finally:
            if self._server is not None:
                self._server.stop()
                self._server = None
