"""Fault injection: a name table of fault kinds, like python-can's backends.

`FAULTS[name]` is a Fault subclass; `parse_faults("corrupt=0.01,latency=5ms,stall=elbow@2.0s")`
turns a CLI spec into instances; `FaultSet` holds them and is what the emulator asks ("mangle
these host bytes", "how long to delay this reply", "what happens at t = 2.0 s"). A fault that acts
at a simulated time does so through its own `fire(target)`, on the small `FaultTarget` interface
the emulator implements, so a new one is one class plus one row of the table. Every fault is
deterministic for the emulator's seed: all randomness comes from one numpy Generator.

Value syntax (docs/hil.md):
- a rate:      `corrupt=0.01` (probability per byte / frame / request), 0 < rate <= 1
- a duration:  `latency=5ms` or `latency=5ms~2ms` (mean ~ uniform jitter), units us, ms, s
- a joint at a simulated time: `stall=elbow@2.0s`, `overload=pen@1.5s`, `overheat=shoulder@0.5s`
  (joint = shoulder, elbow, pen, or a servo id)
- a time:      `brownout=@2.5s`, `camera_freeze=@1s`
- camera_drop takes a rate (fraction of frames that fail).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Protocol

import numpy as np

JOINTS = ("shoulder", "elbow", "pen")


class FaultError(ValueError):
    """A fault spec that cannot be parsed or names an unknown fault."""


_UNITS = {"us": 1e-6, "ms": 1e-3, "s": 1.0, "": 1.0}


def parse_duration(text: str, what: str) -> float:
    m = re.fullmatch(r"\s*([0-9]*\.?[0-9]+(?:[eE][-+]?[0-9]+)?)\s*(us|ms|s)?\s*", text)
    if not m:
        raise FaultError(f"{what}: '{text}' is not a duration; write e.g. 5ms, 0.2s, 300us")
    return float(m.group(1)) * _UNITS[m.group(2) or ""]


def parse_rate(text: str, what: str) -> float:
    try:
        r = float(text)
    except ValueError:
        raise FaultError(f"{what}: '{text}' is not a rate; write a probability like 0.01") from None
    if not 0.0 < r <= 1.0:
        raise FaultError(f"{what}: rate {r} outside (0, 1]")
    return r


def parse_joint_at(text: str, what: str, need_joint: bool = True) -> tuple[int | None, float]:
    """'elbow@2.0s' -> (1, 2.0); '@2.5s' -> (None, 2.5). Joint index 0..2."""
    if "@" not in text:
        raise FaultError(f"{what}: '{text}' needs a time, e.g. {'elbow@2.0s' if need_joint else '@2.0s'}")
    joint, at = text.split("@", 1)
    joint = joint.strip().lower()
    idx: int | None = None
    if joint:
        if joint in JOINTS:
            idx = JOINTS.index(joint)
        elif joint.isdigit() and 1 <= int(joint) <= 3:
            idx = int(joint) - 1
        else:
            raise FaultError(f"{what}: unknown joint '{joint}'; use shoulder, elbow, pen or 1..3")
    elif need_joint:
        raise FaultError(f"{what}: '{text}' names no joint; write e.g. elbow@2.0s")
    return idx, parse_duration(at, what)


class FaultTarget(Protocol):
    """What a timed fault can do to the emulated arm (joint = 0 shoulder, 1 elbow, 2 pen)."""

    def stall(self, joint: int) -> None: ...
    def overload(self, joint: int) -> None: ...
    def heat(self, joint: int, watts: float) -> None: ...
    def brownout(self) -> None: ...


class Fault:
    """Base: a fault is parsed from its spec value; a timed one (`at_s` set) fires once at that time."""

    name = ""
    help = ""
    at_s: float | None = None  # simulated time at which `fire` is called; None = not a timed fault

    def __init__(self, value: str) -> None:
        self.value = value

    def fire(self, target: FaultTarget) -> None:
        """Act at `at_s` (transport and camera faults act through FaultSet's queries instead)."""

    def __repr__(self) -> str:
        return f"{self.name}={self.value}"


class RateFault(Fault):
    def __init__(self, value: str) -> None:
        super().__init__(value)
        self.rate = parse_rate(value, self.name)


class TimedJointFault(Fault):
    def __init__(self, value: str) -> None:
        super().__init__(value)
        self.joint, self.at_s = parse_joint_at(value, self.name)


class TimedFault(Fault):
    def __init__(self, value: str) -> None:
        super().__init__(value)
        _, self.at_s = parse_joint_at(value, self.name, need_joint=False)


class Corrupt(RateFault):
    name, help = "corrupt", "flip one random bit of a byte, per byte, both directions (CAN: the frame is lost)"


class DropBytes(RateFault):
    name, help = "drop_bytes", "lose single bytes, per byte, both directions (CAN: the frame is lost)"


class DropFrames(RateFault):
    name, help = "drop_frames", "lose a whole reply packet / CAN frame, per reply"


class Latency(Fault):
    name, help = "latency", "delay every reply by a mean ~ jitter (wall clock), e.g. 5ms~2ms"

    def __init__(self, value: str) -> None:
        super().__init__(value)
        mean, _, jit = value.partition("~")
        self.mean_s = parse_duration(mean, self.name)
        self.jitter_s = parse_duration(jit, self.name) if jit else 0.0


class Stall(TimedJointFault):
    name, help = "stall", "jam a joint at a simulated time: it stops, load saturates, overload trips after 1 s"

    def fire(self, target: FaultTarget) -> None:
        target.stall(self.joint)


class Overload(TimedJointFault):
    name, help = "overload", "raise the overload hardware error (bit 5) at a time: that servo's torque drops"

    def fire(self, target: FaultTarget) -> None:
        target.overload(self.joint)


class Overheat(TimedJointFault):
    name, help = "overheat", "heat a servo from a time until it passes its temperature limit (bit 2)"
    HEATER_W = 160.0  # ~80 K/s: past the 72 degC limit about 0.6 s later

    def fire(self, target: FaultTarget) -> None:
        target.heat(self.joint, self.HEATER_W)


class Brownout(TimedFault):
    name, help = "brownout", "supply sags at a time: voltage error, then the bridge and servos reboot (silent 300 ms)"

    def fire(self, target: FaultTarget) -> None:
        target.brownout()


class CameraDrop(RateFault):
    name, help = "camera_drop", "fraction of camera frames that fail (snapshot HTTP 503, stream skips)"


class CameraFreeze(TimedFault):
    name, help = "camera_freeze", "from a simulated time on, the camera keeps serving the same old frame"


FAULTS: dict[str, type[Fault]] = {c.name: c for c in (
    Corrupt, DropBytes, DropFrames, Latency, Stall, Overload, Overheat, Brownout, CameraDrop, CameraFreeze)}


def parse_faults(spec: str | None) -> list[Fault]:
    """'corrupt=0.01,latency=5ms' -> [Corrupt, Latency]. Empty or None -> []."""
    out: list[Fault] = []
    if not spec:
        return out
    for item in spec.split(","):
        item = item.strip()
        if not item:
            continue
        name, sep, value = item.partition("=")
        name = name.strip()
        if name not in FAULTS:
            raise FaultError(f"unknown fault '{name}'; known: {', '.join(FAULTS)}")
        if not sep:
            raise FaultError(f"fault '{name}' needs a value, e.g. {name}=...; see docs/hil.md")
        if any(f.name == name for f in out):
            raise FaultError(f"fault '{name}' is given twice; give each fault once (e.g. {name}=...)")
        out.append(FAULTS[name](value.strip()))
    return out


@dataclass
class TransportStats:
    bytes_corrupted: int = 0
    bytes_dropped: int = 0
    frames_dropped: int = 0


class FaultSet:
    """The active faults and the one random stream they draw from."""

    def __init__(self, faults: list[Fault] | None = None, seed: int = 0) -> None:
        self.faults = list(faults or [])
        self.rng = np.random.default_rng(seed + 31337)
        self.stats = TransportStats()
        first: dict[str, Fault] = {}
        for f in self.faults:
            first.setdefault(f.name, f)
        self.corrupt: Corrupt | None = first.get(Corrupt.name)  # type: ignore[assignment]
        self.drop_bytes: DropBytes | None = first.get(DropBytes.name)  # type: ignore[assignment]
        self.drop_frames: DropFrames | None = first.get(DropFrames.name)  # type: ignore[assignment]
        self.latency: Latency | None = first.get(Latency.name)  # type: ignore[assignment]
        self.camera_drop: CameraDrop | None = first.get(CameraDrop.name)  # type: ignore[assignment]
        self.camera_freeze: CameraFreeze | None = first.get(CameraFreeze.name)  # type: ignore[assignment]
        self.mangles_bytes = self.corrupt is not None or self.drop_bytes is not None
        self.drops_replies = self.drop_frames is not None
        self.timed = sorted((f for f in self.faults if f.at_s is not None), key=lambda f: f.at_s)

    @classmethod
    def from_spec(cls, spec: str | None, seed: int = 0) -> FaultSet:
        return cls(parse_faults(spec), seed)

    def __bool__(self) -> bool:
        return bool(self.faults)

    def mangle(self, data: bytes) -> bytes:
        """Apply byte corruption and byte drops to a chunk travelling either way."""
        if not data or not self.mangles_bytes:
            return data
        arr = np.frombuffer(data, np.uint8).copy()
        if self.corrupt is not None:
            hit = self.rng.random(arr.size) < self.corrupt.rate
            k = int(hit.sum())
            if k:
                arr[hit] ^= (1 << self.rng.integers(0, 8, k)).astype(np.uint8)
                self.stats.bytes_corrupted += k
        if self.drop_bytes is not None:
            keep = self.rng.random(arr.size) >= self.drop_bytes.rate
            self.stats.bytes_dropped += int(arr.size - keep.sum())
            arr = arr[keep]
        return arr.tobytes()

    def frame_lost(self) -> bool:
        """CAN: a frame is lost to corruption (the bus CRC discards it), a byte drop, or a frame drop."""
        p = 1.0
        for f in (self.corrupt, self.drop_bytes):
            if f is not None:
                p *= (1.0 - f.rate) ** 8  # ~8 payload bytes a frame
        if self.drop_frames is not None:
            p *= 1.0 - self.drop_frames.rate
        if p < 1.0 and self.rng.random() >= p:
            self.stats.frames_dropped += 1
            return True
        return False

    def reply_dropped(self) -> bool:
        if self.drop_frames is not None and self.rng.random() < self.drop_frames.rate:
            self.stats.frames_dropped += 1
            return True
        return False

    def delay_s(self) -> float:
        lat = self.latency
        if lat is None:
            return 0.0
        return max(0.0, lat.mean_s + (self.rng.uniform(-1, 1) * lat.jitter_s if lat.jitter_s else 0.0))

    def camera_frame_dropped(self) -> bool:
        return self.camera_drop is not None and self.rng.random() < self.camera_drop.rate
