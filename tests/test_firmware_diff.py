"""The C firmware (host build, ctypes) answers exactly as the Python device: the JSON vectors, fuzzed
frames (tools/fuzz_firmware.py: the project's fuzzer corpus plus aimed requests, garbage, split frames,
bad CRCs), hypothesis byte streams, the CAN side, and all of it again under ASan + UBSan.
The 10^6-frame runs are the documented commands in docs/firmware.md; these are their CI-sized slices."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from firmware_proto import packet as P
from firmware_proto.device import ControlTableDevice
from firmware_proto.firmware import build
from firmware_proto.firmware.cdevice import CFirmwareDevice
from firmware_proto.profile import load_profile
from firmware_proto.vectors import load_vectors
from tools import fuzz_firmware as fz

PROFILE = load_profile()


def _pair():
    return ControlTableDevice(PROFILE, clock=lambda: 0.00025), CFirmwareDevice(PROFILE, clock=lambda: 0.0)


def test_device_vectors_give_the_recorded_replies():
    for case in load_vectors()["device"]:
        c = CFirmwareDevice(PROFILE, clock=lambda: 0.0)
        assert c.feed(bytes.fromhex(case["request"]), now_s=0.0) == bytes.fromhex(case["reply"]), case["name"]


def test_vector_frames_as_one_stream_match_the_python_device():
    py, c = _pair()
    for case in load_vectors()["frames"]:
        frame = bytes.fromhex(case["hex"])
        assert py.feed(frame, now_s=0.00025) == c.feed(frame, now_s=0.0), case["name"]
        assert fz.py_state(py) == fz.c_state(c), case["name"]


def test_fuzzed_serial_frames_do_not_diverge():
    assert fz.run(seed=11, frames=6000) >= 6000


def test_fuzzed_can_frames_do_not_diverge():
    assert fz.run_can(seed=12, frames=4000) >= 4000


def test_a_divergence_is_reported(monkeypatch):
    real = CFirmwareDevice.feed
    monkeypatch.setattr(CFirmwareDevice, "feed", lambda self, data, now_s=None: real(self, data, now_s) + b"\x00")
    with pytest.raises(fz.Divergence, match="reply to"):
        fz.run(seed=3, frames=200)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.one_of(
    st.binary(max_size=40),
    st.sampled_from([P.encode(P.Ping(1)), P.encode(P.Write(1, 64, b"\x01")), P.encode(P.Write(200, 176, b"\x01")),
                     P.encode(P.SyncWrite(116, 4, {1: (3000).to_bytes(4, "little"), 2: (10).to_bytes(4, "little")})),
                     P.encode(P.Read(200, 180, 2)), P.HEADER, P.encode(P.Reboot(254))]),
), max_size=12), st.lists(st.integers(1, 50), min_size=1, max_size=8))
def test_any_byte_stream_in_any_chunking(pieces, cuts):
    py, c = _pair()
    data = b"".join(pieces)
    k = 0
    for i, n in enumerate(cuts * (len(data) // max(1, sum(cuts)) + 1)):
        chunk = data[k:k + n]
        k += n
        if not chunk:
            break
        assert py.feed(chunk, now_s=(i + 0.25) / 1000) == c.feed(chunk, now_s=(i + 0.25) / 1000)
        assert fz.py_state(py) == fz.c_state(c)


def test_sanitizer_build_runs_the_fuzzers_clean():
    try:
        preload = build.sanitizer_runtime()
        build.host_library(sanitize=True)
    except build.FirmwareBuildError as e:
        pytest.skip(f"no sanitizer runtime: {e}")
    env = {**os.environ, "LD_PRELOAD": " ".join(preload), "ASAN_OPTIONS": "detect_leaks=0:abort_on_error=1",
           "UBSAN_OPTIONS": "print_stacktrace=1:halt_on_error=1"}
    for extra in ([], ["--storage"], ["--can"]):
        r = subprocess.run([sys.executable, "-m", "tools.fuzz_firmware", "--frames", "3000", "--seed", "5",
                            "--sanitize", *extra], capture_output=True, text=True, env=env, timeout=600)
        assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
        assert "divergences=0" in r.stdout
        assert "runtime error" not in r.stderr and "AddressSanitizer" not in r.stderr
