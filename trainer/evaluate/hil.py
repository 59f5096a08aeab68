"""`--through hil`: write samples on the emulated arm (cal-hil subprocess) with the real runtime loop.

One emulator per digit (`python -m hil_sim.cli --fast --serial pty`, a separate process started by
hil_sim.harness, which imports no physics), its whiteboard wiped between samples (`POST /wipe`), so a
sample starts on a clean box without paying for a new emulator; the runtime's library API
(`runtime.session.Session`) writes each sample over the pty, camera and vision included; the trajectory
and the 28x28 result come back as objects, nothing is re-read from files. A sample whose bridge
watchdog tripped (a starved host on a loaded machine) is written again once on a fresh emulator.
"""

from __future__ import annotations

import contextlib
from pathlib import Path

import numpy as np

from hil_sim.harness import HilStartError, emulator
from runtime.policy import load_policy

from .sampling import Written, pen_of

START_TIMEOUT_S = 60.0


class HilError(RuntimeError):
    """The emulator did not start or a sample could not be written."""


def write_hil(models_dir: Path, digit: int, n: int, seed: int) -> Written:
    """``n`` samples of ``digit`` written on one emulator wiped between them; seeds seed*1000 + i (runtime's
    own sampling)."""
    from runtime.cli import TYPED_ERRORS as RUNTIME_ERRORS
    from runtime.outputs import canvas_to_png
    from runtime.session import Session

    pol = load_policy(models_dir, digit)
    k = pol.k
    traj = np.zeros((n, k, 3))
    images = np.zeros((n, 28, 28), np.float32)
    retried = 0
    with contextlib.ExitStack() as stack:
        h = None
        for i in range(n):
            for attempt in range(1 + WATCHDOG_RETRIES):
                try:
                    if h is None:
                        h = stack.enter_context(emulator("--fast", "--serial", "pty", "--seed", str(seed),
                                                         timeout_s=START_TIMEOUT_S))
                        if not h.serial or not h.camera:
                            raise HilError(f"cal-hil reported no serial/camera endpoint ({sorted(h.endpoints)})")
                    else:
                        h.wipe()  # a clean whiteboard for the next sample, same emulator
                    with Session.open("serial", h.serial, warn=lambda _msg: None) as s:
                        res = s.write(pol, seed * 1000 + i, sample=0)
                        s.home()
                    break
                except HilStartError as e:
                    raise HilError(str(e)) from None
                except RUNTIME_ERRORS as e:
                    # a starved host (a loaded machine) lets the bridge watchdog drop torque: the same sample
                    # again on a fresh emulator, counted in the results; any other fault is the result
                    if _watchdog_trip(e) and attempt < WATCHDOG_RETRIES:
                        retried += 1
                        h.stop()
                        h = None
                        continue
                    raise HilError(f"cal-runtime failed on digit {digit} sample {i}: {e}") from None
            traj[i] = np.round(res.record.points, 4).reshape(k, 3)  # as the saved JSON carries them
            # the saved PNG's 8-bit quantisation, so numbers match what cal-runtime --save writes
            images[i] = canvas_to_png(res.image).astype(np.float32) / 255.0
    frames = np.zeros((n, k, 28, 28), np.float32)
    frames[:, -1] = images
    return Written(digit, traj, images, frames, pen_of(pol).contact_z, through="hil", curve=pol.info.curve,
                   retried=retried)


WATCHDOG_RETRIES = 1


def _watchdog_trip(e: BaseException) -> bool:
    from firmware_proto.control_table import StatusWord
    from runtime.arm import DeviceFault

    if not isinstance(e, DeviceFault):
        return False
    word = e.status.get("status_word", e.status.get("bridge", {}).get("status_word")) if e.status else None
    return bool(word & StatusWord.WATCHDOG) if isinstance(word, int) else "watchdog" in str(e)
