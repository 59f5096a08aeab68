"""The sniff logs: `.jsonl` (replayable; `JsonlLog` writes it, `jsonl_records` reads it for decode and
replay) and python-can logs by extension (`CanLog`). Both are written beside the target and renamed
into place when the sniff ends (firmware_proto.atomic.publish).

A `.jsonl` log is one JSON object per line: a `header` (tool, transport serial|slcan, ports, start
time), `bytes` records (`t` seconds since start, `dir` host|device, `transport`, `hex`) and a `summary`.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import can

from firmware_proto.atomic import publish

from .errors import ToolError

LOG_VERSION = 1


def jsonl_records(path: Path, what: str) -> Iterator[tuple[int, dict]]:
    """(line number, record) of every non-empty line; ToolError naming the line when one is not a record."""
    for n, line in enumerate(path.read_text(errors="replace").splitlines(), 1):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            rec = None
        if not isinstance(rec, dict):
            raise ToolError(f"{what}{path}:{n} is not a cal-proto sniff record (one JSON object per line)")
        yield n, rec


class JsonlLog:
    """Replayable JSON-lines log, written to FILE.part and renamed into place when the sniff ends."""

    def __init__(self, path: Path, header: dict) -> None:
        self.path = path
        self._tmp = path.with_name(path.name + ".part")  # a fixed name: one can follow it while sniffing
        try:
            self._f = self._tmp.open("w")
        except OSError as e:
            raise ToolError(f"cannot write --log {path}: {e.strerror}") from None
        self.write({"type": "header", "version": LOG_VERSION, **header})

    def write(self, rec: dict) -> None:
        self._f.write(json.dumps(rec, separators=(",", ":")) + "\n")
        self._f.flush()

    def close(self) -> None:
        self._f.close()
        publish(self._tmp, self.path)


class CanLog:
    """python-can writer chosen by extension (.log candump, .asc, .blf), renamed into place at the end."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._tmp = path.with_name(f".{path.stem}.part{path.suffix}")  # the suffix picks the python-can writer
        try:
            self._w = can.Logger(str(self._tmp))
        except (OSError, ValueError) as e:
            raise ToolError(f"cannot write --log {path}: {e}") from None

    def write(self, msg: can.Message) -> None:
        self._w.on_message_received(msg)

    def close(self) -> None:
        self._w.stop()
        publish(self._tmp, self.path)
