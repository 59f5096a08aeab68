"""Feed hold, as a CNC sender has it: Ctrl-Z (SIGTSTP) while writing lifts the pen before the next move and
holds the arm there with torque on, talking to the device so its watchdog stays fed; SIGCONT (or Ctrl-Z
again) lowers the pen where it was and carries on with that move. The session's executor calls
`hold_here` before each move while a hold is asked for."""

from __future__ import annotations

import contextlib
import signal
import threading
import time
from collections.abc import Iterator

import numpy as np

from runtime.planner import PEN_UP_Z


class FeedHold:
    """Feed hold, as a CNC sender has it: `hold()` (SIGTSTP, Ctrl-Z) lifts the pen before the next move and
    holds the arm there with torque on, talking to the device so its watchdog stays fed; `resume()`
    (SIGCONT, or Ctrl-Z again) lowers the pen where it was and carries on with that move."""

    def __init__(self) -> None:
        self._held = threading.Event()

    @property
    def held(self) -> bool:
        return self._held.is_set()

    def hold(self) -> None:
        self._held.set()

    def resume(self) -> None:
        self._held.clear()

    def toggle(self) -> None:
        self.resume() if self.held else self.hold()


@contextlib.contextmanager
def hold_signals(hold: FeedHold) -> Iterator[None]:
    """Within the block SIGTSTP toggles `hold` and SIGCONT resumes it (main thread, POSIX; else a no-op)."""
    tstp, cont = getattr(signal, "SIGTSTP", None), getattr(signal, "SIGCONT", None)
    if threading.current_thread() is not threading.main_thread() or tstp is None or cont is None:
        yield
        return
    old = signal.signal(tstp, lambda *_: hold.toggle()), signal.signal(cont, lambda *_: hold.resume())
    try:
        yield
    finally:
        signal.signal(tstp, old[0])
        signal.signal(cont, old[1])


def hold_here(ex, motion) -> None:
    """Pen up where the last move ended, hold (watchdog fed) until resumed, pen back down, then `motion`."""
    planner, cur = ex.planner, ex.arm.joints()
    z_was = planner.geom_z(float(cur[2]))
    ex.arm.execute(planner.pen_move(cur, np.array([np.nan, np.nan, z_was]), PEN_UP_Z, motion.point_index))
    ex.holds += 1
    ex.warn("feed hold: pen up, holding position; SIGCONT (kill -CONT PID) or Ctrl-Z again resumes")
    while ex.feed_hold.held:
        time.sleep(ex.KEEPALIVE_S)
        ex._keepalive()
    ex.warn("resumed")
    cur = ex.arm.joints()
    ex.arm.execute(planner.pen_move(cur, np.array([np.nan, np.nan, PEN_UP_Z]), z_was, motion.point_index))
