"""Test helper (not shipped): a hand-built generator that writes a prescribed trajectory, giving known
answers for the evaluation tests.

The GRU is wired as a shift register: update gate shut (z = 0), reset gate open (r = 1), so
h' = tanh(G (S h)) with S the cyclic shift; starting from h0 = (+1 at slot 0, -1 elsewhere) the
hidden state after step i is +1 at slot i and -1 elsewhere, whatever the canvas shows. The output
layer maps slot i to the logits of the prescribed point i. With point_std = h0_std = 0 it writes
exactly ``points``; with noise it writes jittered versions. Exported to the model-artifact contract.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from firmware_proto.atomic import atomic_path
from runtime.digits import HIDDEN, K_PER_DIGIT, T_SCALE
from trainer.gru import GRUGenerator
from trainer.writer import default_pen

GAIN = 20.0


def scripted_generator(points: np.ndarray) -> GRUGenerator:
    """GRUGenerator whose i-th step (i = 0..k-1) outputs mean = points[i] / T (clipped into (0,1))."""
    pts = np.asarray(points, np.float64)
    k = len(pts)
    if k >= HIDDEN:
        raise ValueError(f"scripted generator holds at most {HIDDEN - 1} points, got {k}")
    u = np.clip(pts / np.asarray(T_SCALE), 1e-4, 1 - 1e-4)
    logit = np.log(u / (1 - u))  # [k, 3]
    m = GRUGenerator()
    H = HIDDEN
    with torch.no_grad():
        m.cell.weight_ih.zero_()
        m.cell.weight_hh.zero_()
        b_ih = torch.zeros(3 * H)
        b_ih[:H] = GAIN      # reset gate r = 1
        b_ih[H:2 * H] = -GAIN  # update gate z = 0
        m.cell.bias_ih.copy_(b_ih)
        m.cell.bias_hh.zero_()
        shift = torch.roll(torch.eye(H), 1, dims=0) * GAIN  # n_j = tanh(G h_{j-1})
        m.cell.weight_hh[2 * H:] = shift
        w = torch.zeros(3, H)
        # step i (0-based) sees the state with slot i + 1 set
        w[:, 1:k + 1] = torch.from_numpy(logit.T / 2).float()
        m.fc.weight.copy_(w)
        m.fc.bias.copy_(w.sum(1))
    return m


def export_scripted(points: np.ndarray, digit: int, path: Path, point_std: float = 0.0,
                    h0_std: float = 0.0) -> Path:
    """Write ``path`` (digit_D.onnx contract) for a model that writes ``points`` [k,3] of ``digit``."""
    import onnx

    pts = np.asarray(points, np.float64)
    if len(pts) != K_PER_DIGIT[digit]:
        raise ValueError(f"digit {digit} needs k={K_PER_DIGIT[digit]} points, got {len(pts)}")
    net = scripted_generator(pts).eval()
    h0 = -np.ones(HIDDEN)
    h0[0] = 1.0
    path = Path(path)
    with atomic_path(path, ".onnx") as tmp:
        torch.onnx.export(net, (torch.zeros(1, 784), torch.zeros(1, HIDDEN)), tmp, input_names=["image", "h"],
                          output_names=["mean", "h_out"], opset_version=17, dynamo=False)
        model = onnx.load(tmp)
        pen = default_pen()
        meta = {"format_version": "1", "digit": str(digit), "k": str(len(pts)), "T": json.dumps(list(T_SCALE)),
                "h0_mean": json.dumps(h0.tolist()), "h0_std": json.dumps([h0_std] * HIDDEN),
                "point_std": json.dumps([point_std] * 3),
                "pen": json.dumps({"contact_z": pen.contact_z, "width_at_contact_px": pen.width_at_contact_px,
                                   "width_at_zero_px": pen.width_at_zero_px}),
                "writer": json.dumps({}), "fitness": "", "train_config": json.dumps({"scripted": True}),
                "versions": json.dumps({})}
        for key, v in meta.items():
            e = model.metadata_props.add()
            e.key, e.value = key, v
        onnx.save(model, tmp)
    return path
