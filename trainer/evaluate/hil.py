"""`--through hil`: write samples on the emulated arm (cal-hil subprocess) with the real runtime loop.

Each sample gets a fresh emulator (a clean whiteboard): `python -m hil_sim.cli --fast --serial pty`
runs as a separate process (started by hil_sim.harness, which imports no physics), and `runtime.cli.main` writes one
sample over the pty, camera and vision included, saving digitD_000.{png,json} (docs/outputs.md).
"""

from __future__ import annotations

import json
import tempfile
from contextlib import redirect_stderr, redirect_stdout
from io import StringIO
from pathlib import Path

import cv2
import numpy as np

from hil_sim.harness import HilStartError, emulator
from runtime.policy import load_policy

from .sampling import Written, pen_of

START_TIMEOUT_S = 60.0


class HilError(RuntimeError):
    """The emulator did not start or a sample could not be written."""


def write_hil(models_dir: Path, digit: int, n: int, seed: int) -> Written:
    """``n`` samples of ``digit`` written on fresh emulators; seeds seed*1000 + i (runtime's own sampling)."""
    from runtime import cli as runtime_cli

    pol = load_policy(models_dir, digit)
    k = pol.k
    traj = np.zeros((n, k, 3))
    images = np.zeros((n, 28, 28), np.float32)
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(n):
            try:
                with emulator("--fast", "--serial", "pty", "--seed", str(seed + i), timeout_s=START_TIMEOUT_S) as h:
                    if not h.serial:
                        raise HilError(f"cal-hil reported no serial endpoint ({sorted(h.endpoints)})")
                    out = Path(tmp) / f"s{i}"
                    log = StringIO()
                    with redirect_stdout(log), redirect_stderr(log):
                        rc = runtime_cli.main(["--port", h.serial, "--digit", str(digit), "--models",
                                               str(models_dir), "--count", "1", "--seed", str(seed * 1000 + i),
                                               "--save", str(out)])
            except HilStartError as e:
                raise HilError(str(e)) from None
            if rc != 0:
                raise HilError(f"cal-runtime failed on digit {digit} sample {i}: "
                               f"{log.getvalue().strip().splitlines()[-1:]}")
            doc = json.loads((out / f"digit{digit}_000.json").read_text())
            traj[i] = np.asarray(doc["points"], float).reshape(k, 3)
            img = cv2.imread(str(out / f"digit{digit}_000.png"), cv2.IMREAD_GRAYSCALE)
            images[i] = img.astype(np.float32) / 255.0
    frames = np.zeros((n, k, 28, 28), np.float32)
    frames[:, -1] = images
    return Written(digit, traj, images, frames, pen_of(pol).contact_z, through="hil")
