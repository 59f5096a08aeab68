"""Give existing models a per-sample style without retraining (the style lever's ablation).

    python -m tools.restyle MODELS OUT [--digits 0 1 ...] [--no-style] [--style-scale S] [--curve KIND]

Copies each MODELS/digit_D.onnx to OUT with the format-2 metadata (runtime/policy.py): its curve (a
format-1 model keeps its straight segments unless --curve names another, which the GRU was then not
trained with) and, unless --no-style, the style distribution measured on the digit's training images,
the same measurement `cal-train fit` records (trainer.fit.style_of), its spread times --style-scale
(per digit: D:S). The GRU weights are untouched.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from firmware_proto.atomic import atomic_write_bytes
from runtime.curve import POLYLINE, Curve
from runtime.policy import FORMAT_MIXTURE, FORMAT_VERSION, ModelError, Policy, model_path
from runtime.style import measure


def restyle(src: Path, dst: Path, digit: int, with_style: bool = True, data_dir: str | None = None,
            scale: float = 1.0, curve: Curve | None = None) -> Path:
    import onnx

    from trainer.data.mnist import training_split

    info = Policy(model_path(src, digit), expect_digit=digit).info
    proto = onnx.load(str(model_path(src, digit)))
    meta = {p.key: p.value for p in proto.metadata_props}
    cfg = json.loads(meta.get("train_config", "{}"))
    meta["format_version"] = FORMAT_MIXTURE if info.mixture else FORMAT_VERSION  # a mixture stays one
    meta["curve"] = json.dumps((curve or info.curve or POLYLINE).as_metadata())
    meta.pop("style", None)
    if with_style:
        train, _ = training_split(digit, n=int(cfg.get("n_train", 200)), seed=int(cfg.get("data_seed", 0)),
                                  data_dir=data_dir)
        meta["style"] = json.dumps(measure(train, scale).as_metadata())
        # the style is not part of training (the GRU writes its canonical frame), so a run with this
        # style_scale trains the same particle: record it as if it had been set
        cfg["style_scale"] = scale
    cfg.pop("style", None)  # the option's name (a bool) in the code some runs were trained with
    meta["train_config"] = json.dumps(cfg)
    del proto.metadata_props[:]
    for key, value in meta.items():
        e = proto.metadata_props.add()
        e.key, e.value = key, value
    out = model_path(dst, digit)
    atomic_write_bytes(out, proto.SerializeToString())
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tools.restyle", description=__doc__.splitlines()[0])
    ap.add_argument("models", type=Path)
    ap.add_argument("out", type=Path)
    ap.add_argument("--digits", type=int, nargs="+", default=list(range(10)))
    ap.add_argument("--no-style", action="store_true", help="only re-version the metadata")
    ap.add_argument("--style-scale", nargs="+", default=["1"], metavar="S|D:S")
    ap.add_argument("--curve", default=None, help="polyline or catmull-rom (default: the model's own)")
    ap.add_argument("--data-dir", default=None)
    a = ap.parse_args(argv)
    scales = {int(t.split(":")[0]): float(t.split(":")[1]) for t in a.style_scale if ":" in t}
    default = next((float(t) for t in a.style_scale if ":" not in t), 1.0)
    try:
        curve = Curve(a.curve) if a.curve else None
        for d in a.digits:
            print(restyle(a.models, a.out, d, not a.no_style, a.data_dir, scales.get(d, default), curve))
    except (ModelError, ValueError) as e:
        print(f"restyle: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
