"""Figures of a run: the fitness curve (paper Fig. 11) and the writing process (Fig. 9/10)."""

from __future__ import annotations

import io
from pathlib import Path
from typing import TYPE_CHECKING

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from firmware_proto.atomic import atomic_write_bytes

if TYPE_CHECKING:
    from .rollout import Rollout



def _save(fig, path: Path) -> None:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())


def plot_fitness_curve(history: dict, path: Path, title: str = "") -> None:
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.plot(history["generation"], history["mean"], label="mean fitness of the swarm")
    ax.plot(history["generation"], history["best"], label="best fitness so far")
    ax.set_xlabel("generation")
    ax.set_ylabel("fitness (lower is better)")
    ax.set_title(title)
    ax.legend()
    ax.grid(alpha=0.3)
    _save(fig, path)


def plot_writing_process(ro: Rollout, path: Path) -> None:
    """The recorded writings of one particle (``Problem.record``: one row per noise draw), one column per GRU step."""
    rows, k = ro.traj.shape[1], ro.traj.shape[2]
    fig, axes = plt.subplots(rows, k, figsize=(1.3 * k, 1.4 * rows), squeeze=False)
    for r in range(rows):
        for i in range(k):
            ax = axes[r][i]
            ax.imshow(ro.frames[0, r, i].view(28, 28).clamp(0, 1).numpy(), cmap="gray_r", vmin=0, vmax=1)
            q = ro.traj[0, r, : i + 1].numpy()
            ax.plot(q[:, 0] - 0.5, q[:, 1] - 0.5, "r.-", lw=0.6, ms=3)
            ax.set_xlim(-0.5, 27.5)
            ax.set_ylim(27.5, -0.5)
            ax.set_xticks([])
            ax.set_yticks([])
            if r == 0:
                ax.set_title(f"step {i + 1}", fontsize=8)
    _save(fig, path)
