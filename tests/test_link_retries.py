"""Retries never starve the bridge watchdog: however many retries a request needs, the host is never
silent longer than a few timeouts (the retry pause is capped, firmware_proto/link.py `Link.backoff`).

Before the cap the pause doubled without bound: the 8th retry waited 0.64 s, longer than the bridge's
500 ms watchdog, so one read that needed 8 retries dropped torque mid-digit (the fault campaign's
serial digits 8 and 9, docs/reliability.md).
"""

from __future__ import annotations

import contextlib

import pytest

from firmware_proto.control_table import StatusWord
from firmware_proto.link import LinkError, link_class, open_link
from firmware_proto.link_backends import BACKENDS
from firmware_proto.profile import load_profile
from hil_sim.harness import emulator
from runtime.session import DEFAULT_RETRIES

WATCHDOG_S = load_profile().watchdog_timeout_ms / 1000


@pytest.mark.parametrize("backend", sorted(BACKENDS))
def test_longest_silence_between_copies_is_far_inside_the_watchdog(backend: str) -> None:
    link = link_class(backend)("unused", timeout_s=BACKENDS[backend].reply_timeout_s, retries=DEFAULT_RETRIES)
    gaps = [link.attempt_timeout(a - 1) + link.backoff(a) for a in range(1, link.retries + 1)]
    assert max(gaps) <= 3 * link.timeout_s < WATCHDOG_S / 2
    assert super(type(link), link).longest_silence_s() == max(gaps)
    give_up_s = sum(link.attempt_timeout(a) + (link.backoff(a) if a else 0) for a in range(link.retries + 1))
    assert give_up_s < 3.0  # a dead device is reported in seconds, not minutes


def _answered(call, tries: int = 4):
    """call() until the lossy line answers (each call already retries 15 times)."""
    for i in range(tries):
        try:
            return call()
        except LinkError:
            if i == tries - 1:
                raise
    return None


@pytest.mark.hil
def test_many_retries_do_not_trip_the_watchdog(hil_firmware: str) -> None:
    # 80% of replies lost: a read needs 8 or more retries about one time in six. Every copy reaches the
    # device (only replies are dropped), so only the pauses between copies can starve the watchdog.
    # the same short timeout throughout: a check made with a long one would itself starve the watchdog
    with emulator("--fast", "--faults", "drop_frames=0.8", "--seed", "5", "--firmware", hil_firmware) as h, \
            open_link("serial", h.serial, timeout_s=0.02, retries=15) as link:
        _answered(lambda: link.write_field(1, "torque_enable", 1))
        answered = 0
        for _ in range(20):
            with contextlib.suppress(LinkError):  # a read may run out of retries; the arm must not
                link.read_field(1, "present_position")
                answered += 1
        assert answered >= 10
        word = int(_answered(lambda: link.read_field(200, "status_word")))
        assert not word & StatusWord.WATCHDOG, "the watchdog dropped torque while the host was retrying"
        assert int(_answered(lambda: link.read_field(1, "torque_enable"))) == 1
