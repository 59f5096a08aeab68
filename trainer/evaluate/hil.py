"""`--through hil`: write samples on the emulated arm (cal-hil subprocess) with the real runtime loop.

Each sample gets a fresh emulator (a clean whiteboard): `python -m hil_sim.cli --fast --serial pty`
runs as a separate process (the trainer never imports hil_sim), and `runtime.cli.main` writes one
sample over the pty, camera and vision included, saving digitD_000.{png,json} (docs/outputs.md).
"""

from __future__ import annotations

import json
import os
import select
import signal
import subprocess
import sys
import tempfile
import time
from contextlib import redirect_stderr, redirect_stdout
from io import StringIO
from pathlib import Path

import cv2
import numpy as np

from runtime.policy import load_policy

from .sampling import Written, pen_of

START_TIMEOUT_S = 60.0


class HilError(RuntimeError):
    """The emulator did not start or a sample could not be written."""


def _start_emulator(seed: int) -> tuple[subprocess.Popen, dict[str, str]]:
    cmd = [sys.executable, "-m", "hil_sim.cli", "--fast", "--serial", "pty", "--seed", str(seed)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, bufsize=0)
    buf, deadline = b"", time.monotonic() + START_TIMEOUT_S
    while b"ready\n" not in buf:
        left = deadline - time.monotonic()
        if left <= 0:
            _stop(proc)
            raise HilError(f"cal-hil printed no 'ready' within {START_TIMEOUT_S:.0f} s")
        r, _, _ = select.select([proc.stdout], [], [], left)
        if r:
            chunk = os.read(proc.stdout.fileno(), 4096)
            if not chunk:
                err = proc.stderr.read().decode(errors="replace").strip().splitlines()[-1:]
                _stop(proc)
                raise HilError(f"cal-hil exited before it was ready: {err}")
            buf += chunk
    endpoints = {}
    for line in buf.decode().splitlines():
        key, sep, value = line.strip().partition(": ")
        if sep:
            endpoints[key] = value
    return proc, endpoints


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    for f in (proc.stdout, proc.stderr):
        if f is not None:
            f.close()


def write_hil(models_dir: Path, digit: int, n: int, seed: int) -> Written:
    """``n`` samples of ``digit`` written on fresh emulators; seeds seed*1000 + i (runtime's own sampling)."""
    from runtime import cli as runtime_cli

    pol = load_policy(models_dir, digit)
    k = pol.k
    traj = np.zeros((n, k, 3))
    images = np.zeros((n, 28, 28), np.float32)
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(n):
            proc, ep = _start_emulator(seed + i)
            try:
                port = ep.get("serial")
                if not port:
                    raise HilError(f"cal-hil reported no serial endpoint ({sorted(ep)})")
                out = Path(tmp) / f"s{i}"
                log = StringIO()
                with redirect_stdout(log), redirect_stderr(log):
                    rc = runtime_cli.main(["--port", port, "--digit", str(digit), "--models", str(models_dir),
                                           "--count", "1", "--seed", str(seed * 1000 + i), "--save", str(out)])
                if rc != 0:
                    raise HilError(f"cal-runtime failed on digit {digit} sample {i}: "
                                   f"{log.getvalue().strip().splitlines()[-1:]}")
            finally:
                _stop(proc)
            doc = json.loads((out / f"digit{digit}_000.json").read_text())
            traj[i] = np.asarray(doc["points"], float).reshape(k, 3)
            img = cv2.imread(str(out / f"digit{digit}_000.png"), cv2.IMREAD_GRAYSCALE)
            images[i] = img.astype(np.float32) / 255.0
    frames = np.zeros((n, k, 28, 28), np.float32)
    frames[:, -1] = images
    return Written(digit, traj, images, frames, pen_of(pol).contact_z, through="hil")
