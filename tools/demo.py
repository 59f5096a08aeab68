"""The README's main command (`make demo`): the emulated arm writes a digit with the shipped model.

1. start `cal-hil --fast --serial pty` (the emulator: pymunk arm, whiteboard, camera) as a subprocess,
   through hil_sim.harness.emulator (the same context manager users test their host code with);
2. run `cal-runtime --port <its pty> --digit D --save DIR` (a subprocess too: the real command);
3. print where the outputs are and what an MNIST classifier reads in the written digit
   (trainer/weights/mnist_classifier.onnx through onnxruntime, so no torch is needed);
4. stop the emulator (it writes board.png, tip_path.csv and writing.gif into DIR/hil).
"""

from __future__ import annotations

import argparse
import json
import shlex
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np

from hil_sim.harness import HilStartError, emulator

ROOT = Path(__file__).resolve().parents[1]
CLASSIFIER = ROOT / "trainer" / "weights" / "mnist_classifier.onnx"
MODELS = ROOT / "runtime" / "models"
START_TIMEOUT_S = 60.0
STOP_TIMEOUT_S = 15.0  # on SIGTERM the emulator writes its record (board.png, writing.gif) before exiting


def classify(png: Path) -> tuple[int, float, list[float]] | None:
    """(digit, probability, all probabilities) from the project's MNIST classifier, or None if absent."""
    if not CLASSIFIER.exists():
        return None
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    sess = ort.InferenceSession(str(CLASSIFIER), sess_options=so, providers=["CPUExecutionProvider"])
    img = cv2.imread(str(png), cv2.IMREAD_GRAYSCALE).astype(np.float32) / 255.0  # 1 = ink, as it was trained
    logits = sess.run(None, {sess.get_inputs()[0].name: img.reshape(1, 1, 28, 28)})[0][0]
    p = np.exp(logits - logits.max())
    p /= p.sum()
    return int(p.argmax()), float(p.max()), [round(float(v), 4) for v in p]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="demo", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--digit", type=int, default=3, choices=range(10))
    ap.add_argument("--save", type=Path, default=Path("out/demo"))
    ap.add_argument("--models", type=Path, default=MODELS)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    out = a.save.resolve()
    out.mkdir(parents=True, exist_ok=True)
    args = ("--fast", "--serial", "pty", "--seed", str(a.seed), "--record", str(out / "hil"))
    print("$ cal-hil " + " ".join(shlex.quote(c) for c in args), flush=True)
    try:
        with emulator(*args, timeout_s=START_TIMEOUT_S, stop_timeout_s=STOP_TIMEOUT_S) as hil:
            for k, v in hil.endpoints.items():
                print(f"  {k}: {v}", flush=True)
            print("  ready", flush=True)
            cmd = [sys.executable, "-m", "runtime.cli", "--port", hil.serial, "--digit", str(a.digit),
                   "--models", str(a.models), "--seed", str(a.seed), "--save", str(out)]
            print("$ cal-runtime " + " ".join(shlex.quote(c) for c in cmd[3:]), flush=True)
            rc = subprocess.run(cmd).returncode
    except HilStartError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    hil_rc = hil.returncode
    if rc != 0:
        print(f"error: cal-runtime exited with status {rc} (its message is above)", file=sys.stderr)
        return rc
    stem = out / f"digit{a.digit}_000"
    doc = json.loads(stem.with_suffix(".json").read_text())
    t = doc["timings"]["total"]
    print(f"\nwrote digit {a.digit}: {len(doc['points'])} points, {doc['setpoints_sent']} setpoints over "
          f"{doc['link']['channel']}; inference {t['inference_s'] * 1e3:.1f} ms, planning {t['ik_s'] * 1e3:.1f} ms, "
          f"motion {t['motion_s']:.2f} s, camera + vision {t['capture_s']:.2f} s (wall clock; the emulator runs "
          "in fast mode)")
    print("outputs:")
    for name in (f"{stem.name}.png", f"{stem.name}_board.png", f"{stem.name}.json"):
        print(f"  {out / name}")
    rec = out / "hil"
    if hil_rc == 0 and rec.exists():
        print(f"  {rec}/ (emulator's own record: board.png, tip_path.csv, writing.gif)")
    res = classify(stem.with_suffix(".png"))
    if res is None:
        print(f"classifier: {CLASSIFIER.relative_to(ROOT)} is not there, so nothing reads the result; "
              "train it with the trainer's evaluate tools")
    else:
        d, p, _ = res
        verdict = "the digit asked for" if d == a.digit else f"NOT the {a.digit} asked for"
        print(f"classifier ({CLASSIFIER.relative_to(ROOT)}): reads {d} with p = {p:.2f}: {verdict}")
        if doc.get("model", {}).get("preset") == "quick":
            print("  (the shipped model is a quick-preset one: expect rough shapes until paper-scale models ship)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
