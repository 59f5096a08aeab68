"""The shipped test-vector file (firmware_proto/vectors.json) and the packet <-> JSON mapping it uses.

A packet is stored as {"type": <dataclass name>, <field>: value...}; bytes are space-separated hex,
SyncWrite data is {"<id>": hex}, BulkRead items are [id, address, length], BulkWrite items are
[id, address, hex].
"""

from __future__ import annotations

import json
from dataclasses import fields
from pathlib import Path
from typing import Any

from firmware_proto import packet as P

VECTORS_PATH = Path(__file__).parent / "vectors.json"

_TYPES: dict[str, type] = {c.__name__: c for c in (
    P.Ping, P.Read, P.Write, P.RegWrite, P.Action, P.FactoryReset, P.Reboot, P.SyncRead, P.FastSyncRead,
    P.SyncWrite, P.BulkRead, P.BulkWrite, P.Status, P.UnknownInstruction)}


def _hex(b: bytes) -> str:
    return bytes(b).hex(" ").upper()


def packet_to_dict(p: P.Packet) -> dict[str, Any]:
    out: dict[str, Any] = {"type": type(p).__name__}
    for f in fields(p):
        v = getattr(p, f.name)
        if isinstance(v, bytes):
            v = _hex(v)
        elif f.name == "data" and isinstance(v, dict):
            v = {str(k): _hex(d) for k, d in v.items()}
        elif f.name == "items":
            v = [[i, a, _hex(x) if isinstance(x, bytes) else x] for i, a, x in v]
        elif isinstance(v, tuple):
            v = list(v)
        out[f.name] = v
    return out


def packet_from_dict(d: dict[str, Any]) -> P.Packet:
    cls = _TYPES[d["type"]]
    kw: dict[str, Any] = {}
    for f in fields(cls):
        if f.name not in d:
            continue
        v = d[f.name]
        if cls is P.SyncWrite and f.name == "data":
            v = {int(k): bytes.fromhex(x) for k, x in v.items()}
        elif f.name == "items":
            v = tuple((i, a, bytes.fromhex(x) if isinstance(x, str) else x) for i, a, x in v)
        elif f.name == "ids":
            v = tuple(v)
        elif isinstance(v, str) and f.name in ("data", "raw_params"):
            v = bytes.fromhex(v)
        kw[f.name] = v
    return cls(**kw)


def load_vectors(path: str | Path = VECTORS_PATH) -> dict[str, Any]:
    return json.loads(Path(path).read_text())
