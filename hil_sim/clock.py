"""When simulated time moves: the rules of the two clock modes, written once for every host path.

realtime: a thread keeps the physics in pace with the wall clock, and every host request is
answered at the current simulated instant (the physics is caught up first).
fast: simulated time moves only when the host could observe it: a setpoint (a request that writes
goal positions) is SETPOINT_PERIOD_S of motion, a poll of `moving` (or of the bridge status word)
while the arm moves runs the physics until it settles (at most POLL_ADVANCE_MAX_S per poll), any
other request costs TRANSACTION_S, and when the host says nothing for IDLE_GRACE_S of wall time
the clock runs at wall speed (so the watchdog fires as on hardware); before the host's first
request nobody is watching and the clock stands still. This idle clock belongs to `start()`: an
emulator that was not started is a pure function of its input. Nothing moves time backwards.

A serial SYNC WRITE names the servos it sets, so a setpoint is complete once all three goals
arrived (or when the next request that is not part of it does); a CAN SETPOINT / PEN frame is one
whole setpoint.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

from .arm import DT
from .requests import Request

MODES = ("fast", "realtime")
SETPOINT_PERIOD_S = 0.010  # one stream period of motion per setpoint (fast mode)
TRANSACTION_S = 0.001  # any other host request costs one control tick (fast mode)
POLL_ADVANCE_MAX_S = 0.050  # a `moving` poll runs the physics at most this far (fast mode; keeps replies prompt)
IDLE_GRACE_S = 0.100  # wall-clock host silence after which fast mode's clock runs at wall speed
REALTIME_SLIP_STEPS = 200  # more than 0.2 s behind the wall clock: slip rather than spiral


class Clock:
    """Moves the simulation (through `advance(steps)` / `settle(max_s)`) by the rules of `mode`."""

    def __init__(self, mode: str, steps: Callable[[], int], advance: Callable[[int], None],
                 settle: Callable[[float], bool], moving: Callable[[], bool]) -> None:
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        self.mode = mode
        self._steps, self._advance, self._settle, self._moving = steps, advance, settle, moving
        self._pending: set[int] = set()  # servos of a serial setpoint whose goals have arrived
        self._setpoint_steps = int(round(SETPOINT_PERIOD_S / DT))
        self._transaction_steps = int(round(TRANSACTION_S / DT))
        self._rt_wall0 = time.monotonic()
        self._rt_step0 = 0
        self._last_host_wall = time.monotonic()
        self._host_seen = False  # fast mode's idle clock starts with the host's first request
        self._idle_mark = 0.0  # wall time up to which host silence has been turned into simulated time
        self._idle_clock = False  # fast mode with start(): quiet host time runs at wall speed
        self.host_waiting: Callable[[], bool] = lambda: False  # unread host bytes on a transport (serve.py)

    # ---- the per-request rule (both host paths)
    def host_arrives(self) -> None:
        """A host request arrived: account the idle time before it."""
        now = time.monotonic()
        self._idle_catch_up(now)
        self._last_host_wall = now
        self._host_seen = True

    def reply_delayed(self, seconds: float) -> None:
        """The latency fault holds a reply back for `seconds` of wall time. Frames the host sends meanwhile
        wait on the wire, so that wait is no host silence to fast mode's idle clock (else the watchdog would
        trip on the emulator's own delay). Realtime mode keeps wall time and has no such exemption."""
        self._last_host_wall = max(self._last_host_wall, time.monotonic() + seconds)

    def before(self, req: Request) -> None:
        """Move time to the instant the firmware answers `req`."""
        if self.mode == "realtime":
            self.catch_up()
            return
        if self._pending and (not req.goal_ids or req.goal_ids & self._pending):
            self._close_setpoint()
        if not req.goal_ids:
            if req.reads_moving and self._moving():
                self._settle(POLL_ADVANCE_MAX_S)
            else:
                self._advance(self._transaction_steps)

    def after(self, req: Request) -> None:
        """The firmware took `req`: a completed setpoint is one stream period of motion."""
        if req.goal_ids and self.mode == "fast":
            self._pending |= req.goal_ids
            if len(self._pending) >= 3:
                self._close_setpoint()

    def _close_setpoint(self) -> None:
        self._pending.clear()
        self._advance(self._setpoint_steps)

    # ---- wall time
    def catch_up(self) -> None:
        """Realtime: run the physics up to the wall clock (bounded, so an overloaded CPU slips)."""
        target = int((time.monotonic() - self._rt_wall0) / DT) + self._rt_step0
        behind = target - self._steps()
        if behind > REALTIME_SLIP_STEPS:
            self._rt_step0 -= behind - REALTIME_SLIP_STEPS
            behind = REALTIME_SLIP_STEPS
        if behind > 0:
            self._advance(behind)

    def _idle_catch_up(self, now: float) -> None:
        """Fast mode: run the physics for the wall time the host has been quiet beyond IDLE_GRACE_S
        (accounted exactly, whether the idle thread or the host's next request gets here first)."""
        if not self._idle_clock or not self._host_seen:
            return
        if self.host_waiting():  # the host has spoken; its bytes wait for a busy serving thread
            self._last_host_wall = max(self._last_host_wall, now)
            return
        start = max(self._last_host_wall + IDLE_GRACE_S, self._idle_mark)
        n = int((now - start) / DT)
        if n > 0:
            self._idle_mark = start + n * DT
            self._advance(n)

    def start(self) -> None:
        """Wall time starts to count (call with the emulator's lock held)."""
        self._rt_wall0 = time.monotonic()
        self._rt_step0 = self._steps()
        self._idle_clock = self.mode == "fast"

    def run(self, stop: threading.Event, lock: threading.RLock) -> None:
        """The clock thread: realtime pacing, or fast mode's idle clock."""
        period = 0.002 if self.mode == "realtime" else 0.010
        while not stop.wait(period):
            with lock:
                if self.mode == "realtime":
                    self.catch_up()
                else:
                    self._idle_catch_up(time.monotonic())
