"""Persistent EEPROM fields in the C firmware (store.c) on the host build: a power cycle is a new instance
on the same storage image. Written on change only, read at boot, and a torn write (power lost while a
slot is erased or programmed) falls back to the previous record, or to the defaults when there is none."""

from __future__ import annotations

import pytest

from firmware_proto import packet as P
from firmware_proto.firmware.cdevice import CFirmwareDevice, new_storage
from firmware_proto.profile import load_profile

PROFILE = load_profile()
MAX_LIMIT = 48  # max_position_limit, 4 bytes
RECORD = 10 + 3 * 64


def board(storage: bytearray) -> CFirmwareDevice:
    return CFirmwareDevice(PROFILE, clock=lambda: 0.0, storage=storage)


def write(dev: CFirmwareDevice, dev_id: int, addr: int, value: int, size: int) -> int:
    """WRITE and the status error it got back."""
    reply = dev.feed(P.encode(P.Write(dev_id, addr, value.to_bytes(size, "little", signed=True))), now_s=0.0)
    return P.decode_frame(reply).code


def default_max(dev_id: int = 1) -> int:
    return int(CFirmwareDevice(PROFILE, clock=lambda: 0.0).get(dev_id, "max_position_limit"))


def test_an_eeprom_write_survives_a_power_cycle():
    img = new_storage(PROFILE)
    dev = board(img)
    new_max = default_max() - 100
    assert write(dev, 1, MAX_LIMIT, new_max, 4) == 0
    assert write(dev, 2, 7, 12, 1) == 0  # servo 2 renumbered to 12
    again = board(img)
    assert again.get(1, "max_position_limit") == new_max
    assert 12 in again.ids and 2 not in again.ids
    assert again.get(12, "goal_position") <= new_max  # the power-on goal within the stored limits
    assert again.get(1, "torque_enable") == 0  # RAM fields are not stored


def test_only_a_change_is_written_and_the_ok_comes_after_it():
    img = new_storage(PROFILE)
    dev = board(img)
    value = default_max() - 10
    assert write(dev, 1, MAX_LIMIT, value, 4) == 0
    assert dev.storage_writes == 1 and board(img).get(1, "max_position_limit") == value  # stored by the reply
    assert write(dev, 1, MAX_LIMIT, value, 4) == 0  # the same bytes: nothing to write
    assert write(dev, 1, 65, 1, 1) == 0  # led is RAM
    assert dev.storage_writes == 1
    assert write(dev, 1, MAX_LIMIT, value + 1, 4) == 0
    assert dev.storage_writes == 2


def test_a_refused_write_stores_nothing():
    img = new_storage(PROFILE)
    dev = board(img)
    assert write(dev, 1, 64, 1, 1) == 0  # torque on: EEPROM is locked
    assert write(dev, 1, MAX_LIMIT, default_max() - 5, 4) == P.StatusError.ACCESS
    assert dev.storage_writes == 0 and img == new_storage(PROFILE)


@pytest.mark.parametrize("after", [0, 1, 4, 100, RECORD - 1])
def test_a_torn_write_falls_back_to_the_previous_record(after: int):
    img = new_storage(PROFILE)
    dev = board(img)
    first = default_max() - 50
    assert write(dev, 1, MAX_LIMIT, first, 4) == 0
    dev.tear_next_write(after)
    assert write(dev, 1, MAX_LIMIT, first - 50, 4) == 0  # power lost while this one was being stored
    again = board(img)
    assert again.get(1, "max_position_limit") == first
    # and the next write goes to the torn slot again, leaving the good one alone until it is replaced
    assert write(again, 1, MAX_LIMIT, first - 70, 4) == 0
    assert board(img).get(1, "max_position_limit") == first - 70


def test_a_torn_first_write_boots_the_defaults():
    img = new_storage(PROFILE)
    dev = board(img)
    dev.tear_next_write(30)
    assert write(dev, 2, 7, 12, 1) == 0
    again = board(img)
    assert again.ids == CFirmwareDevice(PROFILE, clock=lambda: 0.0).ids
    assert again.get(1, "max_position_limit") == default_max()


def _forge(img: bytearray, slot: int, edit) -> None:
    """Re-sign slot `slot` after `edit(record)`: a record with a valid CRC but other contents."""
    rec = bytearray(img[slot * RECORD:(slot + 1) * RECORD])
    edit(rec)
    rec[-2:] = P.crc16(bytes(rec[:-2])).to_bytes(2, "little")
    img[slot * RECORD:(slot + 1) * RECORD] = rec


def test_a_record_with_a_field_out_of_its_range_is_not_applied():
    img = new_storage(PROFILE)
    dev = board(img)
    assert write(dev, 1, MAX_LIMIT, default_max() - 20, 4) == 0  # the first record goes to slot 0
    servo1 = 8  # record offset of servo 1's area
    _forge(img, 0, lambda r: r.__setitem__(slice(servo1 + MAX_LIMIT, servo1 + MAX_LIMIT + 4),
                                            (100_000).to_bytes(4, "little")))
    assert board(img).get(1, "max_position_limit") == default_max()
    _forge(img, 0, lambda r: r.__setitem__(servo1 + 0, r[servo1 + 0] ^ 1))  # model_number is read-only
    assert board(img).get(1, "max_position_limit") == default_max()


def test_a_bit_flip_in_the_record_boots_the_defaults():
    img = new_storage(PROFILE)
    dev = board(img)
    assert write(dev, 1, MAX_LIMIT, default_max() - 20, 4) == 0
    img[40] ^= 0x10
    assert board(img).get(1, "max_position_limit") == default_max()


def test_a_factory_reset_is_stored():
    img = new_storage(PROFILE)
    dev = board(img)
    assert write(dev, 2, 7, 12, 1) == 0
    assert write(dev, 12, MAX_LIMIT, default_max(2) - 30, 4) == 0
    reply = dev.feed(P.encode(P.FactoryReset(12, 0x02)), now_s=0.0)  # everything but id and baud rate
    assert P.decode_frame(reply).code == 0
    again = board(img)
    assert 12 in again.ids and again.get(12, "max_position_limit") == default_max(2)


def test_a_storage_image_of_the_wrong_size_is_refused():
    with pytest.raises(ValueError, match="storage image of 10 bytes"):
        CFirmwareDevice(PROFILE, storage=bytearray(10))


def test_with_storage_the_firmware_still_answers_as_the_python_device():
    from tools import fuzz_firmware as fz

    assert fz.run(seed=21, frames=3000, storage=True) >= 3000
