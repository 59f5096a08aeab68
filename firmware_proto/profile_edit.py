"""Write calibration results into a profile TOML: only the named keys change, comments and layout stay.

A calibration command hands `save_profile` the (table, key) -> value pairs it measured. The new text is
checked by `load_profile` (the one schema, `profile._KEYS`) before it replaces the file, the old file is
kept beside it as `<name>.<UTC time>.bak`, and both writes go through the one atomic write
(firmware_proto/atomic.py), so a crash leaves the old profile or the new one, never half of either.
Only numbers and flat lists of numbers are written (what calibrations produce); a key whose current
value spans several lines is refused rather than guessed at.
"""

from __future__ import annotations

import re
import time
from collections.abc import Mapping, Sequence
from pathlib import Path

from firmware_proto.atomic import atomic_path, atomic_write_text
from firmware_proto.profile import DeviceProfile, ProfileError, load_profile

Value = float | int | Sequence[float]
_HEADER = re.compile(r"^\s*\[([^\[\]]+)\]\s*(#.*)?$")
# a key line whose value is one scalar or a one-line list of scalars, then an optional comment
_KEYLINE = re.compile(r"^(?P<lead>\s*(?P<key>[A-Za-z0-9_-]+)\s*=\s*)(?P<value>\[[^\]#]*\]|[^\s#\[]+)"
                      r"(?P<tail>\s*(#.*)?)$")


def format_value(v: Value) -> str:
    """A TOML literal for a number or a list of numbers (floats keep 6 decimals: far below any tolerance)."""
    if isinstance(v, bool):
        raise ProfileError("a calibration value must be a number, not a boolean")
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if v != v or v in (float("inf"), float("-inf")):
            raise ProfileError(f"a calibration produced {v}; nothing was saved")
        s = f"{v:.6f}".rstrip("0")
        return s + "0" if s.endswith(".") else s
    return "[" + ", ".join(format_value(float(x)) for x in v) + "]"


def _tables(lines: list[str]) -> dict[str, tuple[int, int]]:
    """Each table's [header line, end line) in the text."""
    spans: dict[str, tuple[int, int]] = {}
    current, start = None, 0
    for i, line in enumerate(lines):
        m = _HEADER.match(line)
        if m:
            if current is not None:
                spans[current] = (start, i)
            current, start = m.group(1).strip(), i
    if current is not None:
        spans[current] = (start, len(lines))
    return spans


def set_keys(text: str, updates: Mapping[tuple[str, str], Value]) -> str:
    """`text` with each (table, key) set to its value: replaced in place (its comment kept), else added at
    the end of its table, else in a new table at the end of the file."""
    lines = text.splitlines()
    for (table, key), value in updates.items():
        lit = format_value(value)
        spans = _tables(lines)
        if table not in spans:
            if lines and lines[-1].strip():
                lines.append("")
            lines += [f"[{table}]", f"{key} = {lit}"]
            continue
        start, end = spans[table]
        last_key = start
        for i in range(start + 1, end):
            stripped = lines[i].split("#", 1)[0]
            if not stripped.strip():
                continue
            m = _KEYLINE.match(lines[i])
            name = stripped.split("=", 1)[0].strip()
            if name == key:
                if m is None:
                    raise ProfileError(f"profile key {key} in [{table}] spans lines or is not a number; "
                                       "edit it by hand to one line, then calibrate again")
                lines[i] = m.group("lead") + lit + m.group("tail")
                break
            last_key = i
        else:
            lines.insert(last_key + 1, f"{key} = {lit}")
    return "\n".join(lines) + "\n"


def save_profile(path: str | Path, updates: Mapping[tuple[str, str], Value]) -> tuple[DeviceProfile, Path]:
    """Write `updates` into the profile at `path` atomically, after a backup of the old file.

    Returns the reloaded profile and the backup's path. Raises ProfileError (nothing written) when the
    file is not a valid profile, or the result would not be one."""
    path = Path(path)
    load_profile(path)  # refuse to edit a file that is not a valid profile in the first place
    old = path.read_text()
    new = set_keys(old, updates)
    with atomic_path(path, suffix=".toml") as tmp:
        tmp.write_text(new)
        try:
            load_profile(tmp)
        except ProfileError as e:
            raise ProfileError(f"calibration not saved: the updated profile would be refused ({e})") from None
        stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime())
        backup = path.with_name(f"{path.name}.{stamp}.bak")
        n = 1
        while backup.exists():  # two calibrations in one second: keep both old files
            backup, n = path.with_name(f"{path.name}.{stamp}-{n}.bak"), n + 1
        atomic_write_text(backup, old)
    return load_profile(path), backup
