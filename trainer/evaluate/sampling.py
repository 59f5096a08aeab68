"""Write samples of a shipped model (runtime ONNX policy) through the simulated writer.

Exactly what the runtime does (h0 = h0_mean + h0_std N(0,1); Q_i = T clip(N(mean, point_std), 0, 1)),
with the trainer's simulated writer (nominal, no domain randomisation) standing in for arm + camera:
the image the GRU sees at step i is the writer's rendering of the segments so far.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from firmware_proto.profile import Pen
from runtime.policy import Policy, load_policy
from trainer.writer import BatchCanvas, WriterConfig, default_pen


@dataclass
class Written:
    digit: int
    traj: np.ndarray    # [n, k, 3] paper units
    images: np.ndarray  # [n, 28, 28] final images (1 = ink)
    frames: np.ndarray  # [n, k, 28, 28] image after each step
    contact_z: float
    through: str = "sim"


def pen_of(policy: Policy) -> Pen:
    pen = default_pen()
    p = policy.info.pen
    if p:
        pen = Pen(contact_z=float(p.get("contact_z", pen.contact_z)),
                  width_at_contact_px=float(p.get("width_at_contact_px", pen.width_at_contact_px)),
                  width_at_zero_px=float(p.get("width_at_zero_px", pen.width_at_zero_px)),
                  lift_mm_per_unit=pen.lift_mm_per_unit)
    return pen


def write_sim(policy: Policy, n: int, seed: int) -> Written:
    """``n`` samples of ``policy`` written by the simulated writer, seeded by (seed, digit)."""
    rng = np.random.default_rng([int(seed), policy.digit, 1])
    k = policy.k
    pen = pen_of(policy)
    canvas = BatchCanvas(n, WriterConfig(pen=pen))
    h = [policy.initial_hidden(rng) for _ in range(n)]
    traj = np.zeros((n, k, 3))
    frames = np.zeros((n, k, 28, 28), np.float32)
    img = np.zeros((n, 28, 28), np.float32)
    with torch.no_grad():
        for i in range(k):
            for b in range(n):
                mean, h[b] = policy.step(img[b], h[b])
                traj[b, i] = policy.sample_point(mean, rng)
            if i > 0:
                t = torch.from_numpy(traj[:, i - 1:i + 1].astype(np.float32))
                img = canvas.draw(t[:, 0], t[:, 1]).numpy().copy()
            frames[:, i] = img
    return Written(policy.digit, traj, img.copy(), frames, pen.contact_z)


def write_digit(models_dir: Path, digit: int, n: int, seed: int) -> Written:
    return write_sim(load_policy(models_dir, digit), n, seed)
