"""Every fault of hil_sim.faults.FAULTS, injected through `cal-hil --faults SPEC`, and what the host sees.

The host is the project's own SerialLink (firmware_proto.link) on the emulator's pty. Times in a
spec are simulated seconds; in fast mode every host request costs 1 ms, so the tests walk the clock
forward by polling the servo's realtime tick.
"""

from __future__ import annotations

import time
import urllib.error
import urllib.request

import pytest

from firmware_proto.control_table import HardwareError, StatusWord, deg_to_ticks, ticks_to_deg
from firmware_proto.link import CorruptFrame, LinkError, LinkTimeout, open_link
from firmware_proto.profile import load_profile
from hil_sim.faults import FAULTS, FaultError, FaultSet, parse_faults

pytestmark = pytest.mark.hil
PROFILE = load_profile()


def _ok_reads(link, n: int) -> tuple[int, list[type]]:
    """n reads of servo 1's model number: (successes, exception types seen); values must be right."""
    ok, errors = 0, []
    for _ in range(n):
        try:
            assert link.read_field(1, "model_number") == 1060  # a corrupted reply never passes as data
            ok += 1
        except LinkError as e:
            errors.append(type(e))
    return ok, errors


def _walk_clock_to(link, t_s: float) -> None:
    """Poll until the simulated clock (servo 1's realtime tick, ms) passes t_s."""
    for _ in range(20000):
        if int(link.read_field(1, "realtime_tick")) >= t_s * 1000:
            return
    raise AssertionError("the simulated clock did not advance")


def _torque_on(link) -> None:
    for sid in (1, 2, 3):
        link.write_field(sid, "torque_enable", 1)


def test_spec_parsing_and_name_table() -> None:
    faults = parse_faults("corrupt=0.01,latency=5ms~2ms,stall=elbow@2.0s,brownout=@2.5s,camera_drop=0.2")
    assert [f.name for f in faults] == ["corrupt", "latency", "stall", "brownout", "camera_drop"]
    assert faults[1].mean_s == pytest.approx(0.005) and faults[1].jitter_s == pytest.approx(0.002)
    assert faults[2].joint == 1 and faults[2].at_s == pytest.approx(2.0)
    assert set(FAULTS) == {"corrupt", "drop_bytes", "drop_frames", "latency", "stall", "overload", "overheat",
                           "brownout", "camera_drop", "camera_freeze"}
    for bad, why in (("nosuch=1", "unknown fault"), ("corrupt=2", "outside"), ("latency=fast", "not a duration"),
                     ("stall=knee@1s", "unknown joint"), ("stall=elbow", "needs a time"), ("corrupt", "needs a value")):
        with pytest.raises(FaultError, match=why):
            parse_faults(bad)
    fs = FaultSet.from_spec("drop_bytes=0.5", seed=1)
    data = bytes(range(200))
    assert len(fs.mangle(data)) < 150 and fs.stats.bytes_dropped > 50


def test_cli_rejects_a_bad_spec_in_one_line(hil_factory) -> None:
    from hil_sim.harness import HilStartError

    with pytest.raises(HilStartError, match=r"exited early \(2\): error: unknown fault 'bogus'"):
        hil_factory("--faults", "bogus=1")


@pytest.mark.slow
def test_corrupt_bytes_host_sees_corrupt_frames_and_timeouts_that_retries_absorb(hil_factory) -> None:
    h = hil_factory("--faults", "corrupt=0.03", "--seed", "3")
    with open_link("serial", h.serial, timeout_s=0.02, retries=0) as bare:
        ok, errors = _ok_reads(bare, 80)
    # ~15-byte request + reply: about a third of the exchanges break, and with no retries the read after a
    # broken one must first wait out its possible late reply (a fence, which may break too)
    assert errors and ok > 10
    assert CorruptFrame in errors or LinkTimeout in errors
    # a patient host also waits longer: on a loaded machine a 20 ms wait times out on a healthy exchange
    with open_link("serial", h.serial, timeout_s=0.1, retries=4) as patient:
        ok, errors = _ok_reads(patient, 40)
    # ~27 bytes an exchange at 3%: 56% of attempts break, 0.56^5 = 5.5% of reads fail all five (expect 37.8 +- 1.4)
    assert ok >= 35


def test_dropped_bytes_host_sees_timeouts(hil_factory) -> None:
    h = hil_factory("--faults", "drop_bytes=0.02", "--seed", "4")
    with open_link("serial", h.serial, timeout_s=0.02, retries=0) as link:
        ok, errors = _ok_reads(link, 80)
    assert errors and ok > 25
    assert set(errors) <= {LinkTimeout, CorruptFrame}


def test_dropped_frames_host_sees_timeouts_that_retries_absorb(hil_factory) -> None:
    h = hil_factory("--faults", "drop_frames=0.3", "--seed", "5")
    with open_link("serial", h.serial, timeout_s=0.02, retries=0) as link:
        ok, errors = _ok_reads(link, 80)
    assert 8 <= len(errors) <= 48 and set(errors) == {LinkTimeout}
    with open_link("serial", h.serial, timeout_s=0.02, retries=5) as link:
        ok, errors = _ok_reads(link, 40)
    assert ok == 40


def test_latency_host_with_a_short_timeout_times_out(hil_factory) -> None:
    h = hil_factory("--faults", "latency=300ms~20ms")
    with open_link("serial", h.serial, timeout_s=0.02, retries=0) as link, pytest.raises(LinkTimeout):
        link.read_field(1, "model_number")
    with open_link("serial", h.serial, timeout_s=2.0, retries=0) as link:
        assert link.read_field(1, "model_number") == 1060


def test_stalled_elbow_host_sees_no_progress_full_load_then_overload(hil_factory) -> None:
    h = hil_factory("--faults", "stall=elbow@0.3s")
    with open_link("serial", h.serial, timeout_s=0.5) as link:
        _torque_on(link)
        _walk_clock_to(link, 0.35)
        start = ticks_to_deg(int(link.read_field(2, "present_position")))
        link.write_field(2, "goal_position", deg_to_ticks(start + 30.0))
        loads, hw = [], 0
        for k in range(3000):
            if k % 50 == 10:
                loads.append(abs(int(link.read_field(2, "present_load"))))
            hw = int(link.read_field(2, "hardware_error_status"))
            if hw:
                break
        assert abs(ticks_to_deg(int(link.read_field(2, "present_position"))) - start) < 1.0  # it did not move
        assert max(loads) >= 950  # pushing at stall torque (0.1 % units)
        assert hw & HardwareError.OVERLOAD
        assert link.read_field(2, "torque_enable") == 0  # the servo shut down
        assert link.alerts[2]  # and its status packets carry the alert bit
        assert link.read_field(1, "torque_enable") == 1  # the others carry on


def test_overload_on_the_pen_host_sees_error_bit_and_torque_that_will_not_stay_on(hil_factory) -> None:
    h = hil_factory("--faults", "overload=pen@0.2s")
    with open_link("serial", h.serial, timeout_s=0.5) as link:
        _torque_on(link)
        _walk_clock_to(link, 0.25)
        assert int(link.read_field(3, "hardware_error_status")) & HardwareError.OVERLOAD
        assert link.read_field(3, "torque_enable") == 0
        link.write_field(3, "torque_enable", 1)
        assert link.read_field(3, "torque_enable") == 0  # shut down until rebooted
        assert link.read_field(PROFILE.bridge_id, "status_word") & StatusWord.HW_ERROR
        link.reboot(3)
        assert int(link.read_field(3, "hardware_error_status")) == 0
        link.write_field(3, "torque_enable", 1)
        assert link.read_field(3, "torque_enable") == 1


def test_overheat_host_sees_temperature_climb_past_the_limit(hil_factory) -> None:
    h = hil_factory("--faults", "overheat=shoulder@0.3s")
    with open_link("serial", h.serial, timeout_s=0.5) as link:
        _torque_on(link)
        limit = int(link.read_field(1, "temperature_limit"))
        temps = [int(link.read_field(1, "present_temperature"))]  # before the fault: room temperature
        for _ in range(20):
            _walk_clock_to(link, 0.3 + 0.1 * len(temps))
            temps.append(int(link.read_field(1, "present_temperature")))
            if int(link.read_field(1, "hardware_error_status")):
                break
        assert temps[0] < limit <= temps[-1] + 1 and temps == sorted(temps)
        assert int(link.read_field(1, "hardware_error_status")) & HardwareError.OVERHEATING
        assert link.read_field(1, "torque_enable") == 0


def test_brownout_host_sees_low_voltage_then_silence_then_a_rebooted_arm(hil_factory) -> None:
    h = hil_factory("--faults", "brownout=@0.4s")
    with open_link("serial", h.serial, timeout_s=0.05, retries=0) as link:
        link.timeout_s = 0.25  # answered phase: generous, so CPU contention is not mistaken for the reboot
        _torque_on(link)
        link.send_setpoint(2100, 2900, 3000)
        assert int(link.read_field(PROFILE.bridge_id, "setpoints_accepted")) == 3
        assert int(link.read_field(1, "present_input_voltage")) >= 55
        volts = 60
        for _ in range(2000):  # each read is 1 ms: walk into the 200 ms sag before the reboot
            volts = int(link.read_field(1, "present_input_voltage"))
            if volts < 50:
                break
        assert volts < 50 and int(link.read_field(1, "hardware_error_status")) & HardwareError.INPUT_VOLTAGE
        silent = 0
        link.timeout_s = 0.05  # silent phase: short waits, so the ~300 ms reboot spans several of them
        for _ in range(1000):  # 1 ms per answered read: through the rest of the sag, then the reboot
            try:
                link.read_field(1, "torque_enable")
                if silent:
                    break
            except LinkTimeout:
                silent += 1
                time.sleep(0.2)  # a quiet host: past 100 ms the fast-mode clock runs at wall speed
        assert silent >= 2  # ~300 ms of reboot: nobody answers
        assert [link.read_field(i, "torque_enable") for i in (1, 2, 3)] == [0, 0, 0]
        assert int(link.read_field(PROFILE.bridge_id, "setpoints_accepted")) == 0
        assert int(link.read_field(1, "present_input_voltage")) >= 55
        assert int(link.read_field(1, "hardware_error_status")) == 0


def _snapshot(url: str) -> bytes | int:
    try:
        with urllib.request.urlopen(url, timeout=5) as r:
            return r.read()
    except urllib.error.HTTPError as e:
        return e.code


def test_camera_drop_host_sees_http_503_for_some_frames(hil_factory) -> None:
    h = hil_factory("--faults", "camera_drop=0.5", "--seed", "2")
    got = [_snapshot(h.camera) for _ in range(24)]
    codes = [g for g in got if isinstance(g, int)]
    frames = [g for g in got if isinstance(g, bytes)]
    assert codes and set(codes) == {503} and frames and all(f[:2] == b"\xff\xd8" for f in frames)


def test_camera_freeze_host_sees_the_same_stale_frame(hil_factory) -> None:
    h = hil_factory("--faults", "camera_freeze=@0.2s")
    a, b = _snapshot(h.camera), _snapshot(h.camera)
    assert a != b  # live: sensor noise differs frame to frame
    with open_link("serial", h.serial, timeout_s=0.5) as link:
        _walk_clock_to(link, 0.25)
        frozen = _snapshot(h.camera)
        _torque_on(link)
        link.stream_setpoints([(2300, 3000, 2300)] * 50, 0.0)  # move and ink
    assert _snapshot(h.camera) == frozen == _snapshot(h.camera)
