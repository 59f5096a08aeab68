"""cal-proto decode: DYNAMIXEL documentation vectors, dynamixel-sdk as an independent encoder, corrupted input, CAN."""

from __future__ import annotations

import os
import select
import tty

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_proto import can_codec
from firmware_proto.packet import Read, Status, SyncWrite, Write, encode
from tools.cal_proto.cli import main
from tools.cal_proto.decode import decode_bytes, parse_hex

# From the ROBOTIS Protocol 2.0 e-manual: "Ping instruction to ID 1" and its status packet (XM430-W210: 1030, fw 38).
DOC_PING = "FF FF FD 00 01 03 00 01 19 4E"
DOC_PING_STATUS = "FF FF FD 00 01 07 00 55 00 06 04 26 65 5D"


def run(capsys, *argv: str) -> tuple[int, str, str]:
    rc = main(list(argv))
    out = capsys.readouterr()
    return rc, out.out, out.err


def test_documentation_vectors(capsys):
    rc, out, err = run(capsys, "decode", *DOC_PING.split(), *DOC_PING_STATUS.split())
    assert rc == 0, err
    assert "PING id 1 (shoulder)" in out
    assert "STATUS id 1 (shoulder): ok" in out
    assert "model_number 1030, firmware 38" in out  # paired with the PING before it
    assert out.count("CRC ok") == 2 and "-- 2 good, 0 bad" in out


def test_lone_status_without_its_request_still_reads_as_a_ping_reply(capsys):
    rc, out, _ = run(capsys, "decode", DOC_PING_STATUS.replace(" ", ""))
    assert rc == 0
    assert "request was not seen" in out and "if this answers a PING: model_number 1030, firmware 38" in out


def test_every_corruption_is_named_and_the_next_frame_survives(capsys):
    ping = bytearray(parse_hex([DOC_PING]))
    bad_crc = bytes(ping[:-1]) + bytes([ping[-1] ^ 0x01])
    bad_header = b"\xff\xff\xfd\x00\x01\xff\xff"  # length 65535
    stream = b"\x12\x34" + bad_crc + bad_header + bytes(ping) + bytes(ping[:6])
    rc, out, _ = run(capsys, "decode", stream.hex())
    assert rc == 1
    lines = [ln for ln in out.splitlines() if not ln.startswith(" ")]
    assert lines[0].startswith("GARBAGE 2 B")
    assert lines[1].startswith("CRC BAD: CRC mismatch: frame has 0x4F19, computed 0x4E19")
    assert lines[2].startswith("BAD HEADER: id 1, length 65535")
    assert lines[3].startswith("PING id 1")
    assert lines[4].startswith("TRUNCATED FRAME: 6 B")
    assert "-- 1 good, 4 bad" in out


def test_header_inside_a_frame_interrupts_it():
    ping = parse_hex([DOC_PING])
    read = encode(Read(1, 132, 4))
    events = decode_bytes(read[:8] + ping)  # a new header well inside the READ's announced 14 bytes
    assert [e.kind for e in events] == ["interrupted", "packet"]
    # a header that starts where only the CRC could be is not known to interrupt: the device calls the
    # candidate a CRC error, then finds the frame; the tool says what the device says
    events = decode_bytes(ping[:8] + ping)
    assert [e.kind for e in events] == ["bad_crc", "packet"]


@settings(max_examples=200, deadline=None)
@given(st.lists(st.one_of(st.binary(max_size=24), st.just(parse_hex([DOC_PING])), st.just(b"\xff\xff\xfd\x00")),
                max_size=8))
def test_fuzz_every_input_byte_lands_in_exactly_one_event(chunks):
    data = b"".join(chunks)
    events = decode_bytes(data)  # never raises
    assert b"".join(e.raw for e in events) == data
    assert all(e.headline for e in events)


def test_fields_named_with_units_for_write_read_and_sync_write(capsys):
    frames = (encode(Write(2, 116, (4000).to_bytes(4, "little"))) + encode(Status(2, 0x06))
              + encode(Read(1, 126, 10)) + encode(Status(1, 0, bytes.fromhex("3200" "0A000000" "00080000")))
              + encode(SyncWrite(116, 4, {1: (2048).to_bytes(4, "little"), 3: (3072).to_bytes(4, "little")})))
    rc, out, _ = run(capsys, "decode", frames.hex())
    assert rc == 0
    assert "WRITE id 2 (elbow): 4 B at 116" in out and "goal_position [116, 4 B] = 4000 ticks = +171.6 deg" in out
    assert "STATUS id 2 (elbow): error 0x06 DATA_LIMIT" in out
    assert "READ id 1 (shoulder): 10 B at 126 (present_load, present_velocity, present_position)" in out
    assert "present_load [126, 2 B] = 50 x 0.1 % = 5 %" in out
    assert "present_velocity [128, 4 B] = 10 x 0.229 rpm = 2.29 rpm" in out
    assert "present_position [132, 4 B] = 2048 ticks = +0.0 deg" in out
    assert "id 3 (pen):" in out and "goal_position [116, 4 B] = 3072 ticks = +90.0 deg" in out


def test_alert_bit_and_bridge_status_word_spelled_out(capsys):
    frames = encode(Read(200, 180, 2)) + encode(Status(200, 0x80, (0x0049).to_bytes(2, "little")))
    rc, out, _ = run(capsys, "decode", frames.hex())
    assert rc == 0
    assert "ALERT: the device flags a fault" in out
    assert "status_word [180, 2 B] = 0x0049 (READY, ESTOP, LIMIT_REJECT)" in out


def test_fast_sync_read_reply_is_split_per_device():
    from firmware_proto.device import ControlTableDevice
    from firmware_proto.packet import FastSyncRead
    from firmware_proto.profile import load_profile

    dev = ControlTableDevice(load_profile())
    for i, ticks in ((1, 1000), (2, 2000), (3, 3000)):
        dev.set_internal(i, "present_position", ticks)
    req = encode(FastSyncRead(132, 4, (1, 2, 3)))
    events = decode_bytes(req + dev.feed(req))  # the device's real combined reply
    assert [e.kind for e in events] == ["packet", "packet"]
    text = events[1].text()
    assert events[1].headline.startswith("STATUS (fast sync read) 3 devices, 4 B at 132")
    for i, ticks in ((1, 1000), (2, 2000), (3, 3000)):
        assert f"id {i} " in text and f"present_position [132, 4 B] = {ticks} ticks" in text


def test_dynamixel_sdk_write_decodes_to_the_field_it_meant():
    """dynamixel-sdk (the independent peer) writes goal position 2560 to id 2 over a real pty; we decode its bytes."""
    from dynamixel_sdk import PacketHandler, PortHandler

    master, slave = os.openpty()
    tty.setraw(slave)
    port = PortHandler(os.ttyname(slave))
    try:
        assert port.openPort()
        PacketHandler(2.0).write4ByteTxOnly(port, 2, 116, 2560)
        PacketHandler(2.0).readTx(port, 1, 132, 4)
        raw = b""
        while len(raw) < 30 and select.select([master], [], [], 2.0)[0]:  # 16 + 14 bytes; a pty may split them
            raw += os.read(master, 1024)
    finally:
        port.closePort()
        os.close(master)
        os.close(slave)
    events = decode_bytes(raw)
    assert [e.kind for e in events] == ["packet", "packet"]
    assert "goal_position [116, 4 B] = 2560 ticks = +45.0 deg" in events[0].text()
    assert events[1].headline.startswith("READ id 1 (shoulder): 4 B at 132 (present_position)")


def test_can_frames_through_the_dbc(capsys):
    req = can_codec.encode("REG_WRITE_REQ", {"ServoId": 2, "Address": 116, "Size": 4, "Value": 4000})
    resp = can_codec.encode("REG_WRITE_RESP", {"ServoId": 2, "Address": 116, "Size": 4, "Error": 6})
    sp = can_codec.encode("SETPOINT", {"ShoulderGoal": 3072, "ElbowGoal": 2560, "PenGoal": 2048, "Seq": 7})

    def txt(m: can.Message) -> str:
        return f"{m.arbitration_id:03X}#{bytes(m.data).hex()}"

    rc, out, _ = run(capsys, "decode", "--can", txt(req), "--can", txt(resp), "--can", txt(sp))
    assert rc == 0
    assert "REG_WRITE_REQ (node 1)" in out and "goal_position [116, 4 B] = 4000 ticks = +171.6 deg" in out
    assert "REG_WRITE_RESP" in out and "DATA_LIMIT" in out
    assert "ElbowGoal = 2560 ticks = +45.0 deg" in out and "Seq = 7" in out


def test_can_frame_not_in_the_dbc_or_wrong_length_is_reported(capsys):
    rc, out, _ = run(capsys, "decode", "--can", "7FF#00", "--can", "101#00")
    assert rc == 1
    assert "not in cal_robot.dbc" in out and "SETPOINT: 1 data bytes, expected 7" in out


def test_decode_file_hex_text_and_candump_log(tmp_path, capsys):
    txt = tmp_path / "frames.txt"
    txt.write_text(f"# a ping and its reply\n{DOC_PING}\n0x{DOC_PING_STATUS.replace(' ', ',0x')}\n")
    rc, out, _ = run(capsys, "decode", "--file", str(txt))
    assert rc == 0 and "PING id 1" in out and "model_number 1030" in out

    log = tmp_path / "bus.log"
    with can.Logger(str(log)) as w:
        m = can_codec.encode("REG_READ_REQ", {"ServoId": 1, "Address": 132, "Size": 4})
        m.timestamp = 1.5
        w.on_message_received(m)
    rc, out, _ = run(capsys, "decode", "--file", str(log))
    assert rc == 0 and "REG_READ_REQ" in out and "present_position" in out


@pytest.mark.parametrize("argv, needle", [
    (["decode", "zz"], "not hex: 'zz'"),
    (["decode", "FFF"], "odd number of hex digits"),
    (["decode"], "decode needs frames"),
    (["decode", "--can", "12345"], "is not ID#DATA"),
    (["decode", "--file", "/nonexistent/x.txt"], "no such file"),
])
def test_bad_arguments_one_line_error(capsys, argv, needle):
    rc, out, err = run(capsys, *argv)
    assert rc != 0
    assert err.count("\n") == 1 and err.startswith("error: ") and needle in err


def test_usage_error_is_one_line_and_exit_2(capsys):
    with pytest.raises(SystemExit) as e:
        main(["frobnicate"])
    err = capsys.readouterr().err
    assert e.value.code == 2 and err.count("\n") == 1
    assert err.startswith("error: cal-proto:") and "invalid choice" in err


def test_heartbeat_and_error_enums_named_or_marked_unknown_and_repeats_filtered():
    from tools.cal_proto.can_words import HeartbeatFilter, describe_can

    def hb(counter: int, state: int) -> can.Message:
        return can_codec.encode("DEVICE_HEARTBEAT", {"Counter": counter, "State": state, "StatusWord": 0,
                                                     "SeqGaps": 0, "WatchdogTimeout": 500})

    known = int(next(iter(can_codec.ArmState)))
    unknown = max(int(s) for s in can_codec.ArmState) + 1
    ev = [describe_can(m) for m in (hb(1, known), hb(2, known), hb(3, unknown))]
    assert f"state {can_codec.ArmState(known).name}," in ev[0].text()
    assert f"state unknown state {unknown}," in ev[2].text()
    flt = HeartbeatFilter()
    assert [flt.repeats(e) for e in ev] == [False, True, False]  # only the counter changed in the second
    bad_kind = max(int(k) for k in can_codec.ErrorKind) + 1
    err = describe_can(can_codec.encode("ERROR", {"Kind": bad_kind, "ServoId": 2, "ErrorBits": 6, "Seq": 9}))
    assert f"unknown kind {bad_kind} on" in err.text() and err.can_frame().name == "ERROR"


def test_replay_counts_status_errors_of_replies_only():
    """An unsolicited ERROR frame (e.g. the watchdog firing after the host left) is not a reply: the
    error-number tally and the reply count of a replay cover the same frames."""
    from tools.cal_proto.can_words import describe_can
    from tools.cal_proto.replay import _error_replies
    from tools.cal_proto.sniff import can_reply_key

    read = describe_can(can_codec.encode("REG_READ_RESP", {"ServoId": 1, "Address": 0, "Size": 2, "Error": 0,
                                                           "Value": 1060}))
    refused = describe_can(can_codec.encode("REG_WRITE_RESP", {"ServoId": 2, "Address": 116, "Size": 4, "Error": 6}))
    watchdog = describe_can(can_codec.encode("ERROR", {"Kind": int(can_codec.ErrorKind.WATCHDOG), "ServoId": 0,
                                                       "ErrorBits": 0, "Seq": 0}))
    refused_setpoint = describe_can(can_codec.encode("ERROR", {"Kind": int(can_codec.ErrorKind.SETPOINT_REFUSED),
                                                               "ServoId": 2, "ErrorBits": 6, "Seq": 9}))
    got = _error_replies([read, refused, watchdog, refused_setpoint], can_reply_key)
    assert dict(got) == {0: 1, 6: 2}
