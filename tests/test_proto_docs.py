"""docs/protocol.md stays true: its tables are the code's, and every frame it shows is valid."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from firmware_proto import packet as P
from firmware_proto.control_table import SERVO_TABLE, bridge_table, markdown_joint_limits, markdown_table
from firmware_proto.profile import load_profile

DOC = (Path(__file__).resolve().parent.parent / "docs" / "protocol.md").read_text()
PROFILE = load_profile()


@pytest.mark.parametrize("name, text", [
    ("servo_table", markdown_table(SERVO_TABLE)),
    ("joint_limits", markdown_joint_limits(PROFILE)),
    ("bridge_table", markdown_table(bridge_table(PROFILE))),
])
def test_generated_tables_match_code(name: str, text: str) -> None:
    m = re.search(rf"<!-- generated:{name} -->\n(.*?)\n<!-- /generated:{name} -->", DOC, re.S)
    assert m, f"docs/protocol.md lost its {name} block"
    assert m.group(1) == text, f"docs/protocol.md {name} is stale; regenerate it from control_table.markdown_*"


def test_every_frame_in_the_doc_is_valid() -> None:
    frames = re.findall(r"FF FF FD 00(?: [0-9A-F]{2}){6,}", DOC)
    assert len(frames) >= 25
    for hx in frames:
        P.decode_frame(bytes.fromhex(hx))  # raises on a bad CRC, length or stuffing


def test_doc_names_every_instruction_and_error() -> None:
    for ins in P.Instruction:
        assert f"0x{ins.value:02X}" in DOC, ins.name
    for err in P.StatusError:
        if err:
            assert err.name in DOC
