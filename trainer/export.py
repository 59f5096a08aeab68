"""`cal-train export --onnx`: a trained run -> runtime/models/digit_D.onnx (docs/contracts.md, Model artifact).

One GRU step, ``image[1,784], h[1,28] -> mean[1,3], h_out[1,28]``, opset pinned, weights inside the
single file (legacy TorchScript exporter, no external data). Before writing, onnxruntime is checked
against torch on random inputs; the file is written atomically.

A mixture run (trainer/mixture.py) exports as one format-3 model: the graph takes a third input,
``component`` (int64 [1], the style drawn for the sample), gathers that style's flat particle from a
[styles, D] initializer and runs the same GRU step, so a step costs one gather of 68k floats more
(docs/contracts.md). The styles share h0 and point_std (their VAE saw all the digit's images:
trainer.fit.vae_images); metadata ``mixture`` holds each style's share.
"""

from __future__ import annotations

import io
import json
import pickle
import warnings
from importlib import metadata as importlib_metadata
from pathlib import Path

import numpy as np
import torch
from torch import nn

from firmware_proto.atomic import atomic_write_bytes
from runtime.digits import HIDDEN, T_SCALE
from runtime.policy import FORMAT_MIXTURE, FORMAT_VERSION

from .checkpoint import safe_torch_load
from .fit import TRAINER_VERSION, run_dir
from .gru import to_module, views
from .mixture import MIXTURE, style_dir

OPSET = 17
PARITY_ATOL = 1e-5


class ExportError(Exception):
    """A run cannot be exported (missing, incomplete, or the ONNX graph disagrees with torch)."""


def _version(dist: str) -> str:
    try:
        return importlib_metadata.version(dist)
    except importlib_metadata.PackageNotFoundError:
        return "unknown"


def load_result(runs: Path, digit: int) -> dict:
    path = run_dir(runs, digit) / "result.pt"
    if not path.is_file():
        raise ExportError(f"no finished run for digit {digit}: {path} is missing; run `cal-train fit --digit {digit} "
                          f"--out {runs}` first")
    try:
        res = safe_torch_load(path)
    except pickle.UnpicklingError as e:
        raise ExportError(f"{path} holds objects other than tensors and plain data, refused unread "
                          f"({str(e).splitlines()[0][:120]}); re-run the training") from None
    except Exception as e:
        raise ExportError(f"{path} is damaged ({type(e).__name__}); re-run the training") from e
    if res.get("trainer_version") != TRAINER_VERSION:
        raise ExportError(f"{path} was written by trainer {res.get('trainer_version')}, this is {TRAINER_VERSION}; "
                          f"re-run the training")
    return res


def metadata(res: dict) -> dict[str, str]:
    cfg, st = res["config"], res["stats"]
    train_config = {**cfg, "chosen": res["chosen"], "fitness_best_ever_train": res["fitness_best_ever_train"],
                    "generations_done": res["generations_done"], "elapsed_s": res["elapsed_s"],
                    "kernels": res["kernels"], "fitness_is": "mean over validation draws, lower is better"}
    meta = {
        "format_version": FORMAT_VERSION,
        "digit": str(cfg["digit"]),
        "k": str(cfg["k"]),
        "T": json.dumps(list(T_SCALE)),
        "h0_mean": json.dumps(st["h0_mean"]),
        "h0_std": json.dumps(st["h0_std"]),
        "point_std": json.dumps(st["point_std"]),
        "pen": json.dumps(res["pen"]),
        "writer": json.dumps(res["writer"]),
        "fitness": repr(float(res["fitness_validation"])),
        "train_config": json.dumps(train_config),
        "preset": str(cfg.get("preset", "paper")),
        "versions": json.dumps({"cal-robot": _version("cal-robot"), "torch": torch.__version__,
                                "onnx": _version("onnx"), "trainer": TRAINER_VERSION}),
    }
    meta["curve"] = json.dumps(res["writer"].get("curve", {"kind": "polyline", "samples": 1, "alpha": 0.5}))
    if res.get("style") is not None:  # the runtime draws a per-sample style (runtime/style.py)
        meta["style"] = json.dumps(res["style"])
    return meta


def to_onnx_bytes(particle: torch.Tensor, meta: dict[str, str]) -> bytes:
    import onnx

    model = to_module(particle).eval()
    buf = io.BytesIO()
    with torch.no_grad(), warnings.catch_warnings():
        # the legacy exporter is deprecated but writes one self-contained file with a plain GRU graph
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.onnx.export(model, (torch.zeros(1, 784), torch.zeros(1, 28)), buf, input_names=["image", "h"],
                          output_names=["mean", "h_out"], opset_version=OPSET, dynamo=False)
    proto = onnx.load_from_string(buf.getvalue())
    del proto.metadata_props[:]
    for key, value in meta.items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = key, value
    onnx.checker.check_model(proto)
    data = proto.SerializeToString()
    check_parity(model, data)
    return data


def check_parity(model: torch.nn.Module, data: bytes, trials: int = 8, seed: int = 0) -> float:
    """Max |onnxruntime - torch| over random inputs; ExportError above PARITY_ATOL."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    sess = ort.InferenceSession(data, opts, providers=["CPUExecutionProvider"])
    g = torch.Generator().manual_seed(seed)
    worst = 0.0
    for _ in range(trials):
        img = torch.rand(1, 784, generator=g)
        h = torch.randn(1, 28, generator=g)
        with torch.no_grad():
            m_t, h_t = model(img, h)
        m_o, h_o = sess.run(["mean", "h_out"], {"image": img.numpy(), "h": h.numpy()})
        worst = max(worst, float(np.abs(m_o - m_t.numpy()).max()), float(np.abs(h_o - h_t.numpy()).max()))
    if worst > PARITY_ATOL:
        raise ExportError(f"onnxruntime disagrees with torch by {worst:.2e} (> {PARITY_ATOL:.0e}); not writing")
    return worst


def export_digit(runs: Path, digit: int, out_dir: Path) -> Path:
    if (run_dir(Path(runs), digit) / MIXTURE).is_file():  # one GRU per writing style (trainer/mixture.py)
        data = mixture_onnx_bytes(Path(runs), digit)
        path = Path(out_dir) / f"digit_{digit}.onnx"
        atomic_write_bytes(path, data)
        return path
    res = load_result(Path(runs), digit)
    data = to_onnx_bytes(res["particle"], metadata(res))
    path = Path(out_dir) / f"digit_{digit}.onnx"
    atomic_write_bytes(path, data)
    return path


class MixtureStep(nn.Module):
    """(image [1,784], h [1,28], component [1] int64) -> (mean [1,3], h_out [1,28]) of that style's GRU."""

    def __init__(self, particles: torch.Tensor) -> None:
        super().__init__()
        self.register_buffer("particles", particles.float().contiguous())

    def forward(self, image: torch.Tensor, h: torch.Tensor, component: torch.Tensor):
        v = views(torch.index_select(self.particles, 0, component))
        gi = image @ v.w_ih[0] + v.b_ih[0]
        gh = h @ v.w_hh[0] + v.b_hh[0]
        r = torch.sigmoid(gi[:, :HIDDEN] + gh[:, :HIDDEN])  # torch's GRUCell gate order: r, z, n
        z = torch.sigmoid(gi[:, HIDDEN:2 * HIDDEN] + gh[:, HIDDEN:2 * HIDDEN])
        n = torch.tanh(gi[:, 2 * HIDDEN:] + r * gh[:, 2 * HIDDEN:])
        h_out = (1 - z) * n + z * h
        return torch.sigmoid(h_out @ v.w_fc[0] + v.b_fc[0]), h_out


def mixture_metadata(mix: dict, results: list[dict]) -> dict[str, str]:
    base = results[0]
    for key in ("h0_mean", "h0_std", "point_std"):
        if any(r["stats"][key] != base["stats"][key] for r in results[1:]):
            raise ExportError(f"the styles of digit {base['config']['digit']} have different {key}; a mixture "
                              "needs one noise model (re-run the training with this trainer)")
    meta = metadata(base)
    meta["format_version"] = FORMAT_MIXTURE
    meta["fitness"] = repr(float(mix["fitness_validation"]))
    meta["train_config"] = json.dumps({**mix["config"], "generations_done": mix["generations_done"],
                                       "elapsed_s": mix["elapsed_s"], "kernels": mix.get("kernels"),
                                       "fitness_is": "share-weighted mean over the styles' validation fitness"})
    meta["mixture"] = json.dumps([{"share": c["share"], "cluster": c["cluster"], "fitness": c["fitness_validation"],
                                   "writers": c["writers"], "images": c["images"]} for c in mix["components"]])
    if mix.get("style") is not None:
        meta["style"] = json.dumps(mix["style"])
    else:
        meta.pop("style", None)
    return meta


def mixture_onnx_bytes(runs: Path, digit: int) -> bytes:
    import onnx
    import onnxruntime as ort

    mix = json.loads((run_dir(runs, digit) / MIXTURE).read_text())
    results = [load_result(style_dir(runs, digit, c["cluster"]), digit) for c in mix["components"]]
    model = MixtureStep(torch.stack([r["particle"] for r in results])).eval()
    buf = io.BytesIO()
    args = (torch.zeros(1, 784), torch.zeros(1, 28), torch.zeros(1, dtype=torch.int64))
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        warnings.simplefilter("ignore", torch.jit.TracerWarning)  # views()' shape check, constant for the graph
        torch.onnx.export(model, args, buf, input_names=["image", "h", "component"], output_names=["mean", "h_out"],
                          opset_version=OPSET, dynamo=False)
    proto = onnx.load_from_string(buf.getvalue())
    del proto.metadata_props[:]
    for key, value in mixture_metadata(mix, results).items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = key, value
    onnx.checker.check_model(proto)
    data = proto.SerializeToString()
    # parity: every style's slice of the graph against that style's own GRU module
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    sess = ort.InferenceSession(data, opts, providers=["CPUExecutionProvider"])
    g = torch.Generator().manual_seed(0)
    worst = 0.0
    for c, r in enumerate(results):
        ref = to_module(r["particle"]).eval()
        for _ in range(4):
            img, h = torch.rand(1, 784, generator=g), torch.randn(1, 28, generator=g)
            with torch.no_grad():
                m_t, h_t = ref(img, h)
            m_o, h_o = sess.run(["mean", "h_out"], {"image": img.numpy(), "h": h.numpy(),
                                                    "component": np.array([c], np.int64)})
            worst = max(worst, float(np.abs(m_o - m_t.numpy()).max()), float(np.abs(h_o - h_t.numpy()).max()))
    if worst > PARITY_ATOL:
        raise ExportError(f"onnxruntime disagrees with the style GRUs by {worst:.2e} (> {PARITY_ATOL:.0e}); "
                          "not writing")
    return data
