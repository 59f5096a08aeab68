"""Item 1 of the reliability issue: a reply is the answer to the request that asked for it, or an error.

A device whose replies come later than the host's timeout answers every copy of a retried request;
those late copies must never be taken as the answer to a later request (serial: no transaction id on
the wire, so the link fences; CAN: responses are matched on servo id, address and size).
"""

from __future__ import annotations

import contextlib
import random
import time
import uuid
from collections.abc import Iterator
from contextlib import contextmanager

import can
import pytest

from firmware_proto.can_device import CanDeviceAdapter
from firmware_proto.device import ControlTableDevice
from firmware_proto.link import LinkError, open_link
from firmware_proto.profile import load_profile
from firmware_proto.pty_serve import PtyServer
from hil_sim.slcan_adapter import BusServer

PROFILE = load_profile()
FIELDS = ("min_position_limit", "max_position_limit", "present_position")


def _slow_device(delay) -> tuple[ControlTableDevice, object]:
    dev = ControlTableDevice(PROFILE)
    dev.set_internal(1, "present_position", 3072)

    def slow(data: bytes) -> bytes:
        out = dev.feed(data)
        if out:
            time.sleep(delay())
        return out

    return dev, slow


def _jitter(mean: float, jitter: float, seed: int):
    r = random.Random(seed)
    return lambda: max(0.0, mean + r.uniform(-jitter, jitter))


@pytest.mark.parametrize("mean_jitter", [(0.07, 0.0), (0.045, 0.015), (0.05, 0.05)],
                         ids=["70ms", "45ms~15ms", "0..2x timeout"])
def test_late_replies_are_never_answers_to_the_next_request(mean_jitter) -> None:
    dev, slow = _slow_device(_jitter(*mean_jitter, seed=3))
    truth = {f: dev.get(1, f) for f in FIELDS}
    assert len(set(truth.values())) == 3  # distinct values, so a mismatched reply shows
    with PtyServer(slow) as srv, open_link("serial", srv.port, timeout_s=0.05, retries=3) as link:
        for _ in range(3):
            for f in FIELDS:
                with contextlib.suppress(LinkError):  # an error is allowed; a wrong value is not
                    assert link.read_field(1, f) == truth[f], f
        assert link.read_field(200, "model_number") == PROFILE.model_number


def test_serial_late_copy_of_the_same_read_is_not_the_new_value() -> None:
    dev, slow = _slow_device(lambda: 0.07)
    with PtyServer(slow) as srv, open_link("serial", srv.port, timeout_s=0.05, retries=3) as link:
        assert link.read_field(1, "present_position") == 3072  # answered late, and its retry later still
        dev.set_internal(1, "present_position", 1000)
        assert link.read_field(1, "present_position") == 1000
        assert link.stale_replies + link.fences >= 1  # the late copy came and was not taken


# ---- CAN ---------------------------------------------------------------------------------------------------

@contextmanager
def _can_arm(wrap) -> Iterator[tuple[ControlTableDevice, str]]:
    device = ControlTableDevice(PROFILE)
    adapter = CanDeviceAdapter(device)
    name = f"cal-{uuid.uuid4().hex[:8]}"
    bus = can.Bus(interface="virtual", channel=name)
    try:
        with BusServer(bus, wrap(adapter.handle), adapter.poll):
            yield device, f"virtual:{name}"
    finally:
        bus.shutdown()


def _slow(handle):
    def h(msg):
        out = handle(msg)
        if out:
            time.sleep(0.07)
        return out
    return h


def test_can_late_copy_of_the_same_read_is_not_the_new_value() -> None:
    with _can_arm(_slow) as (dev, ch), open_link("can", ch, timeout_s=0.05, retries=3, heartbeat_s=0) as link:
        dev.set_internal(1, "present_position", 3072)
        assert link.read_field(1, "present_position") == 3072
        dev.set_internal(1, "present_position", 1000)
        assert link.read_field(1, "present_position") == 1000
        for f in FIELDS:
            assert link.read_field(1, f) == dev.get(1, f)


def _lossy(handle, rate=0.25, seed=1):
    rng = random.Random(seed)

    def h(msg):
        return [m for m in handle(msg) if rng.random() >= rate]
    return h


def test_can_confirmed_setpoint_is_retried_when_its_status_is_lost() -> None:
    """Item 5: a lost SETPOINT or STATUS frame is retried (same goals, new sequence number), not fatal."""
    with _can_arm(_lossy) as (dev, ch), open_link("can", ch, timeout_s=0.05, retries=3, heartbeat_s=0) as link:
        for i in (1, 2, 3):
            link.write_field(i, "torque_enable", 1)
        for k in range(30):
            link.stream_setpoints([(2400 + k, 2048, 2600)] * 3, period_s=0.0)
            assert int(dev.get(1, "goal_position")) == 2400 + k
        assert link.retries_used > 0
        link.send_setpoint(2000, 2048, 2600, confirm=True)
        assert int(dev.get(1, "goal_position")) == 2000
