"""cal-proto sniff and replay against firmware_proto's ControlTableDevice on a pty (the emulator runs in
test_cal_proto_hil.py): forwarding, decoding both ways, latency, retries, corruption, logs, unplugged ports."""

from __future__ import annotations

import io
import json
import threading
import time

import pytest
import serial

from firmware_proto.device import ControlTableDevice
from firmware_proto.packet import Ping, Read, encode
from firmware_proto.profile import load_profile
from firmware_proto.pty_serve import PtyServer
from tools.cal_proto.cli import main
from tools.cal_proto.ports import HostPty, open_serial
from tools.cal_proto.sniff import JsonlLog, Sniffer


@pytest.fixture
def device():
    dev = ControlTableDevice(load_profile())
    with PtyServer(dev.feed) as srv:
        yield dev, srv


class RunningSniffer:
    """A Sniffer on a thread with a real host pty and the device pty, stopped by the test."""

    def __init__(self, device_port: str, log_path=None) -> None:
        self.host = HostPty(None)
        self.dev = open_serial(device_port, 1_000_000)
        self.out = io.StringIO()
        self.log = JsonlLog(log_path, {"tool": "test", "transport": "serial"}) if log_path else None
        self.sn = Sniffer(self.host, self.dev, can_mode=False, out=self.out, jsonl=self.log)
        self.th = threading.Thread(target=self.sn.run, daemon=True)
        self.th.start()

    def stop(self) -> str:
        self.sn._stop.set()
        self.th.join(timeout=5)
        if self.log:
            self.log.close()
        self.host.close()
        self.dev.close()
        return self.out.getvalue()


def _exchange(port: serial.Serial, frame: bytes, expect: int, timeout: float = 2.0) -> bytes:
    port.write(frame)
    got = b""
    deadline = time.monotonic() + timeout
    while len(got) < expect and time.monotonic() < deadline:
        got += port.read(expect - len(got))
    return got


def test_forwards_both_ways_and_decodes_with_latency(device, tmp_path):
    dev, srv = device
    log = tmp_path / "s.jsonl"
    rs = RunningSniffer(srv.port, log)
    try:
        host = serial.Serial(rs.host.path, timeout=0.5)
        reply = _exchange(host, encode(Read(2, 132, 4)), 15)
        host.close()
    finally:
        out = rs.stop()
    assert len(reply) == 15 and reply[7] == 0x55  # the host got the device's status through the sniffer
    assert "host->dev  READ id 2 (elbow): 4 B at 132 (present_position)" in out
    assert "dev->host  STATUS id 2 (elbow): ok" in out and " ms)" in out
    s = rs.sn.summary()
    assert s["replies_paired"] == 1 and s["latency_ms"]["min"] > 0 and s["unanswered"] == 0
    recs = [json.loads(ln) for ln in log.read_text().splitlines()]
    assert recs[0]["type"] == "header"
    sent = b"".join(bytes.fromhex(r["hex"]) for r in recs if r["type"] == "bytes" and r["dir"] == "host")
    assert sent == encode(Read(2, 132, 4))


def test_retries_garbage_and_crc_errors_are_counted(device):
    _, srv = device
    rs = RunningSniffer(srv.port)
    try:
        host = serial.Serial(rs.host.path, timeout=0.05)
        silent = encode(Ping(9))  # nobody has id 9: the host's retry of it is a retry
        host.write(silent)
        time.sleep(0.2)
        host.write(silent)
        time.sleep(0.2)
        bad = bytearray(encode(Ping(1)))
        bad[-1] ^= 0xFF
        host.write(b"\x00\x42\x42" + bytes(bad))
        time.sleep(0.2)
        assert len(_exchange(host, encode(Ping(1)), 14)) == 14  # a good frame right after still works
        host.close()
    finally:
        out = rs.stop()
    s = rs.sn.summary()
    assert s["retries"] == 1 and "RETRY #1" in out
    assert s["garbage_bytes"] == 3 and "GARBAGE 3 B" in out
    assert s["crc_errors"] == 1 and "CRC BAD" in out
    assert s["replies_paired"] == 1 and s["unanswered"] == 1  # the silent id 9


def test_device_unplugged_mid_sniff_ends_with_one_line(device):
    dev, srv = device
    rs = RunningSniffer(srv.port)
    srv.stop()  # the device side closes: like pulling the USB adapter
    rs.th.join(timeout=5)
    rs.stop()
    assert rs.sn.failure and "went away" in rs.sn.failure


def test_sniff_cli_errors(capsys, tmp_path):
    base = ["sniff", "--host-side", str(tmp_path / "a"), "--device"]
    for argv, needle in (
        (["/dev/no-such-port"], "cannot open port"),
        (["x", "--log", str(tmp_path / "a.log")], ".log is a"),
        (["x", "--log", str(tmp_path / "a.txt")], "unknown log"),
    ):
        assert main(base + argv) == 1
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and needle in err


def test_replay_resends_the_host_side_and_compares_replies(device, tmp_path, capsys):
    dev, srv = device
    log = tmp_path / "bug.jsonl"
    rs = RunningSniffer(srv.port, log)
    try:
        host = serial.Serial(rs.host.path, timeout=0.5)
        from firmware_proto.packet import Write

        _exchange(host, encode(Write(2, 116, (4000).to_bytes(4, "little"))), 11)  # refused: DATA_LIMIT
        _exchange(host, encode(Write(2, 116, (2500).to_bytes(4, "little"))), 11)
        host.close()
    finally:
        rs.stop()
    dev.set_internal(2, "goal_position", 2048)
    assert main(["replay", str(log), "--port", srv.port, "--speed", "4"]) == 0
    out = capsys.readouterr().out
    assert dev.get(2, "goal_position") == 2500  # the replayed writes reached the device
    assert "the device sent 2 replies (recorded: 2)" in out
    assert "match the recording: {6: 1, 0: 1}" in out


def test_replay_to_a_silent_port_fails_with_one_line(device, tmp_path, capsys):
    dev, srv = device
    log = tmp_path / "ping.jsonl"
    rs = RunningSniffer(srv.port, log)
    try:
        host = serial.Serial(rs.host.path, timeout=0.5)
        assert len(_exchange(host, encode(Ping(1)), 14)) == 14
        host.close()
    finally:
        rs.stop()
    with PtyServer(lambda b: b"") as silent:
        assert main(["replay", str(log), "--port", silent.port, "--quiet"]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "the device sent no replies" in err


def test_replay_rejects_what_is_not_a_sniff_log(tmp_path, capsys):
    bad = tmp_path / "x.jsonl"
    bad.write_text("hello\n")
    assert main(["replay", str(bad), "--port", "loop://"]) == 1
    assert "not a cal-proto sniff record" in capsys.readouterr().err
    assert main(["replay", str(tmp_path / "none.jsonl"), "--port", "loop://"]) == 1
    assert "no such log" in capsys.readouterr().err


@pytest.mark.hil
def test_monitor_live_redraws_until_interrupted(device):
    """Live mode in a subprocess: several tables, then SIGINT ends it cleanly (exit 0)."""
    import signal
    import subprocess
    import sys

    dev, srv = device
    # started with SIGINT ignored, as a background shell (`cmd &`) starts it: Ctrl-C must still end it
    p = subprocess.Popen([sys.executable, "-m", "tools.cal_proto", "monitor", "--port", srv.port,
                          "--interval", "0.05"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
    lines = []
    while sum(1 for ln in lines if ln.startswith("bridge 200:")) < 3:
        line = p.stdout.readline()
        assert line, p.stderr.read()
        lines.append(line)
    p.send_signal(signal.SIGINT)
    out, err = p.communicate(timeout=60)  # a hang guard only: a loaded CI machine once needed > 10 s
    assert p.returncode == 0, err
    assert sum(1 for ln in lines if ln.startswith("cal-proto monitor")) >= 3
