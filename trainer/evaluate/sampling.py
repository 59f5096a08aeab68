"""Write samples of a shipped model (runtime ONNX policy) through the simulated writer.

Exactly what the runtime does (h0 = h0_mean + h0_std N(0,1); Q_i = T clip(N(mean, point_std), 0, 1)),
with the trainer's simulated writer (nominal, no domain randomisation) standing in for arm + camera:
the image the GRU sees at step i is the writer's rendering of the segments so far along the model's
curve. With a style (runtime/style.py) the GRU works in its canonical frame (what the runtime's
camera mapping gives it) and the result is the styled trajectory, drawn along the same curve.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from firmware_proto.profile import Pen
from runtime.curve import POLYLINE, Curve, inked_mask
from runtime.planner import clip_to_box
from runtime.policy import Policy, load_policy
from runtime.style import StyleDistribution
from trainer.writer import BatchCanvas, WriterConfig, default_pen, render_batch, segments_due


@dataclass
class Written:
    digit: int
    traj: np.ndarray    # [n, k, 3] paper units
    images: np.ndarray  # [n, 28, 28] final images (1 = ink)
    frames: np.ndarray  # [n, k, 28, 28] image after each step
    contact_z: float
    through: str = "sim"
    canonical: np.ndarray | None = None  # [n, k, 3] the GRU's own points when a style moved them
    curve: Curve = POLYLINE  # the pen's path through traj (runtime/curve.py)
    retried: int = 0  # HIL samples written again after a watchdog trip of a starved host (trainer/evaluate/hil.py)


def pen_of(policy: Policy) -> Pen:
    pen = default_pen()
    p = policy.info.pen
    if p:
        pen = Pen(contact_z=float(p.get("contact_z", pen.contact_z)),
                  width_at_contact_px=float(p.get("width_at_contact_px", pen.width_at_contact_px)),
                  width_at_zero_px=float(p.get("width_at_zero_px", pen.width_at_zero_px)),
                  lift_mm_per_unit=pen.lift_mm_per_unit)
    return pen


def write_sim(policy: Policy, n: int, seed: int, style: StyleDistribution | None | str = "model") -> Written:
    """``n`` samples of ``policy`` written by the simulated writer, seeded by (seed, digit).
    ``style``: "model" (the model's own, if any), None (none), or a distribution to draw from."""
    rng = np.random.default_rng([int(seed), policy.digit, 1])
    k = policy.k
    pen = pen_of(policy)
    wcfg = WriterConfig(pen=pen, curve=policy.info.curve)
    canvas = BatchCanvas(n, wcfg)
    h = [policy.initial_hidden(rng) for _ in range(n)]
    dist = policy.info.style if style == "model" else style
    styles = [dist.sample(rng) for _ in range(n)] if dist is not None else None
    traj = np.zeros((n, k, 3))
    frames = np.zeros((n, k, 28, 28), np.float32)
    img = np.zeros((n, 28, 28), np.float32)
    with torch.no_grad():
        for i in range(k):
            for b in range(n):
                mean, h[b] = policy.step(img[b], h[b])
                traj[b, i] = clip_to_box(policy.sample_point(mean, rng))
            due = segments_due(i, k, wcfg.curve)
            if due:
                t = torch.from_numpy(traj.astype(np.float32))
                ink = inked_mask(t, pen.contact_z)
                for j in due:
                    img = canvas.draw_segment(t, ink, j).numpy().copy()
            frames[:, i] = img
    if styles is None:
        return Written(policy.digit, traj, img.copy(), frames, pen.contact_z, curve=wcfg.curve)
    styled = np.array([[clip_to_box(q) for q in st.apply(t)] for st, t in zip(styles, traj, strict=True)])
    with torch.no_grad():
        final = render_batch(torch.from_numpy(styled.astype(np.float32)), wcfg).numpy()
    return Written(policy.digit, styled, final, frames, pen.contact_z, canonical=traj, curve=wcfg.curve)


def write_digit(models_dir: Path, digit: int, n: int, seed: int) -> Written:
    return write_sim(load_policy(models_dir, digit), n, seed)
