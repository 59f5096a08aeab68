"""Draw labels over the mean MNIST image of their digit (matplotlib, Agg backend)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from .paths import atomic_write_bytes

COLOURS = ("#e6194b", "#3cb44b", "#4363d8", "#f58231", "#911eb4")


def plot_labels(labels: np.ndarray, background: np.ndarray, out: str | os.PathLike[str], contact_z: float,
                title: str = "", captions: list[str] | None = None) -> Path:
    """One panel per label: the background image, numbered points, arrows on inked moves, dashed air moves.

    Writes a PNG atomically and returns its path.
    """
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = np.asarray(labels, np.float64)
    n = len(labels)
    fig, axes = plt.subplots(1, n, figsize=(2.6 * n, 3.0), squeeze=False)
    for j, (ax, q) in enumerate(zip(axes[0], labels, strict=True)):
        colour = COLOURS[j % len(COLOURS)]
        ax.imshow(background, cmap="gray_r", vmin=0, vmax=1, extent=(0, 28, 28, 0), interpolation="nearest")
        for i in range(1, len(q)):
            a, b = q[i - 1, :2], q[i, :2]
            up = q[i, 2] >= contact_z
            # Inked moves solid in the label's colour; air moves (pen up) dashed black.
            ax.annotate("", xy=b, xytext=a, arrowprops={
                "arrowstyle": "-|>", "color": "black" if up else colour, "lw": 1.3 if up else 2.0,
                "linestyle": (0, (2, 2)) if up else "-", "shrinkA": 0, "shrinkB": 0})
        ax.scatter(q[:, 0], q[:, 1], s=14, color=colour, zorder=3)
        for i, (x, y, _) in enumerate(q):
            ax.text(x + 0.5, y - 0.5, str(i + 1), color="black", fontsize=8, zorder=4,
                    bbox={"boxstyle": "round,pad=0.1", "fc": "white", "ec": "none", "alpha": 0.7})
        ax.set_xlim(0, 28)
        ax.set_ylim(28, 0)
        ax.set_xticks([])
        ax.set_yticks([])
        if captions:
            ax.set_title(captions[j], fontsize=8)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    out = Path(out)
    atomic_write_bytes(out, buf.getvalue())
    return out
