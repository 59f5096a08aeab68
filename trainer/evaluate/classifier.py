"""A small LeNet-style MNIST classifier: recognisability, GAN-train/test, FID and PerLoss features.

No Inception or VGG weights exist offline, so the paper's FID (Inception pool features) and PerLoss
(VGG16 mid-layer) are replaced by this network's features (the "Frechet LeNet distance" convention):
``features`` = the 48-d penultimate layer (FID), ``midlayer`` = the 32x5x5 conv-2 map (PerLoss).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from firmware_proto.atomic import atomic_path

WEIGHTS_DIR = Path(__file__).resolve().parents[1] / "weights"
MAIN_WEIGHTS = WEIGHTS_DIR / "mnist_classifier.pt"      # trained on t10k minus the evaluation set
PAPER200_WEIGHTS = WEIGHTS_DIR / "mnist200_classifier.pt"  # trained on the paper's 200/digit only (GAN-test)
MAIN_ONNX = WEIGHTS_DIR / "mnist_classifier.onnx"
FEATURE_DIM = 48


class WeightsMissingError(FileNotFoundError):
    """The shipped classifier weights are absent."""


class LeNet(nn.Module):
    """conv 16@5x5 (pad 2) -> pool -> conv 32@5x5 -> pool -> fc 48 -> fc 10 (~52k parameters)."""

    def __init__(self) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(1, 16, 5, padding=2)
        self.conv2 = nn.Conv2d(16, 32, 5)
        self.fc1 = nn.Linear(32 * 5 * 5, FEATURE_DIM)
        self.fc2 = nn.Linear(FEATURE_DIM, 10)

    def midlayer(self, x: torch.Tensor) -> torch.Tensor:
        x = F.max_pool2d(F.relu(self.conv1(x)), 2)
        return F.max_pool2d(F.relu(self.conv2(x)), 2)

    def features(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(self.fc1(self.midlayer(x).flatten(1)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.features(x))


def _as_batch(images: np.ndarray) -> torch.Tensor:
    a = np.asarray(images, np.float32)
    if a.ndim == 2:
        a = a[None]
    if a.shape[-2:] != (28, 28):
        a = a.reshape(-1, 28, 28)
    return torch.from_numpy(np.ascontiguousarray(a)).unsqueeze(1)


def augment(x: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
    """Random affine (rotate +-12 deg, scale 0.85..1.1, shift +-2.5 px, shear) and stroke width changes."""
    n = x.shape[0]
    u = torch.rand(n, 6, generator=gen) * 2 - 1
    ang = u[:, 0] * np.deg2rad(12)
    sc = 1.0 + torch.where(u[:, 1] > 0, u[:, 1] * 0.1, u[:, 1] * 0.15)
    sh = u[:, 2] * 0.2
    tx, ty = u[:, 3] * 2.5 / 14, u[:, 4] * 2.5 / 14
    cos, sin = torch.cos(ang) / sc, torch.sin(ang) / sc
    theta = torch.stack([torch.stack([cos, -sin + sh, tx], 1), torch.stack([sin, cos, ty], 1)], 1)
    grid = F.affine_grid(theta, list(x.shape), align_corners=False)
    y = F.grid_sample(x, grid, align_corners=False, padding_mode="zeros")
    # Written strokes have a constant width that may differ from MNIST's: thicken or thin a third each.
    thick = F.max_pool2d(y, 3, 1, 1)
    thin = -F.max_pool2d(-y, 3, 1, 1)
    w = u[:, 5].view(n, 1, 1, 1)
    y = torch.where(w > 0.33, 0.5 * (y + thick), torch.where(w < -0.6, 0.5 * (y + thin), y))
    return y.clamp(0, 1)


def train_classifier(images: np.ndarray, labels: np.ndarray, epochs: int = 12, seed: int = 0,
                     do_augment: bool = True, batch: int = 64, lr: float = 2e-3) -> LeNet:
    """Adam + cosine schedule; deterministic given seed and thread count."""
    torch.manual_seed(seed)
    gen = torch.Generator().manual_seed(seed)
    net = LeNet()
    x_all = _as_batch(images)
    y_all = torch.as_tensor(np.asarray(labels), dtype=torch.long)
    opt = torch.optim.Adam(net.parameters(), lr=lr)
    steps = epochs * ((len(x_all) + batch - 1) // batch)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=max(steps, 1))
    net.train()
    for _ in range(epochs):
        perm = torch.randperm(len(x_all), generator=gen)
        for i in range(0, len(x_all), batch):
            j = perm[i:i + batch]
            xb = augment(x_all[j], gen) if do_augment else x_all[j]
            loss = F.cross_entropy(net(xb), y_all[j])
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
    net.eval()
    return net


def save_weights(net: LeNet, path: Path) -> None:
    with atomic_path(path) as tmp:
        torch.save({k: v.detach().clone() for k, v in net.state_dict().items()}, tmp)


def load_classifier(path: Path = MAIN_WEIGHTS) -> LeNet:
    if not Path(path).is_file():
        raise WeightsMissingError(f"classifier weights {path} missing; rebuild them with "
                                  f"`python -m trainer.evaluate.train_classifier`")
    net = LeNet()
    net.load_state_dict(torch.load(path, map_location="cpu", weights_only=True))
    net.eval()
    return net


@torch.no_grad()
def run(net: LeNet, images: np.ndarray, what: str = "logits", batch: int = 1024) -> np.ndarray:
    """Evaluate ``what`` in {"logits", "features", "midlayer"} over a batch of 28x28 images."""
    x = _as_batch(images)
    fn = {"logits": net.forward, "features": net.features, "midlayer": lambda t: net.midlayer(t).flatten(1)}[what]
    out = [fn(x[i:i + batch]) for i in range(0, len(x), batch)]
    return torch.cat(out).numpy() if out else np.zeros((0, 10), np.float32)


def predict(net: LeNet, images: np.ndarray) -> np.ndarray:
    return run(net, images, "logits").argmax(1)


def accuracy(net: LeNet, images: np.ndarray, labels: np.ndarray) -> float:
    if len(labels) == 0:
        return float("nan")
    return float((predict(net, images) == np.asarray(labels)).mean())


def export_onnx(net: LeNet, path: Path) -> None:
    """Logits for a batch of [n,1,28,28] images (1 = ink), so the torch-free side can read digits."""
    import onnx

    with atomic_path(path, ".onnx") as tmp:
        torch.onnx.export(net, (torch.zeros(1, 1, 28, 28),), tmp, input_names=["image"], output_names=["logits"],
                          dynamic_axes={"image": {0: "n"}, "logits": {0: "n"}}, opset_version=17, dynamo=False)
        model = onnx.load(tmp)
        meta = model.metadata_props.add()
        meta.key, meta.value = "about", "LeNet MNIST classifier (cal-robot trainer/evaluate); input 1 = ink, 0..1"
        onnx.save(model, tmp)
