"""The fault campaign (tools/fault_campaign.py) in the suite: two digits per link under 1% byte corruption,
5% frame drops and reply latency up to twice the timeout, with the runtime's default options, and one run
forced to abort on the same faulty line. All ten digits on both links: `python -m tools.fault_campaign`
(figures in docs/reliability.md)."""

from __future__ import annotations

from pathlib import Path

import pytest

from runtime.policy import DEFAULT_MODELS_DIR
from tools.fault_campaign import faults_for, run_one

pytestmark = pytest.mark.hil


# serial 8 and CAN 0 are the digits that failed before the retry pause was capped (docs/reliability.md)
@pytest.mark.parametrize("backend, digit", [("serial", 4), ("serial", 8), ("can", 0), ("can", 1)])
def test_digit_completes_on_a_faulty_line_with_the_defaults(tmp_path: Path, backend: str, digit: int) -> None:
    r = run_one(backend, digit, 10 + digit, faults_for(backend, 0.01, 0.05), DEFAULT_MODELS_DIR, tmp_path, probes=30)
    assert r.complete, r.error
    assert r.wrong == 0 and r.probes > 20  # no reply taken for another request's
    assert r.outside == 0  # no goal outside the limits sent, none refused by the device
    assert r.retries > 0  # the faults did bite


@pytest.mark.parametrize("backend", ["serial", "can"])
def test_an_aborted_run_on_a_faulty_line_leaves_the_pen_up_and_names_the_error(tmp_path: Path, backend: str) -> None:
    # the elbow jams 1 s into the digit: the run must abort, and the campaign's safety check must see it
    faults = faults_for(backend, 0.01, 0.05) + ",stall=elbow@1.0s"
    r = run_one(backend, 3, 7, faults, DEFAULT_MODELS_DIR, tmp_path, probes=0)
    assert not r.complete and r.error and "elbow" in r.error
    assert not r.unsafe  # pen up, partial JSON with complete: false and the error
    assert r.outside == 0
