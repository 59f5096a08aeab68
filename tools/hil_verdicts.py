"""Write digits through `cal-hil` once per firmware backend and compare what the classifier reads.

    python -m tools.hil_verdicts [--firmware python c dxl-direct] [--digits 0-9] [--out DIR]

For each digit and backend: a fresh `cal-hil --fast --serial pty --seed D --firmware F`, then
cal-runtime writes the digit with the shipped model and seed D, and the project's MNIST classifier
reads the 28x28 result. `dxl-direct` is no bridge firmware but the direct topology: three XL430s on
the bus with no bridge (`firmware_proto/profiles/xl430_direct_v1.toml`, given to both sides, the camera
URL by --camera). Prints one line per digit (verdict and probability per backend, and whether
the written images are identical) and exits 1 if any verdict differs between backends.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import sys
from pathlib import Path

import cv2

from hil_sim.harness import HilProcess
from runtime import cli
from tools.demo import classify

ROOT = Path(__file__).resolve().parents[1]
DIRECT_PROFILE = ROOT / "firmware_proto" / "profiles" / "xl430_direct_v1.toml"


def write_digit(firmware: str, digit: int, out: Path, models: Path) -> Path:
    """The 28x28 PNG cal-runtime saved for `digit` written through `firmware`."""
    direct = firmware == "dxl-direct"
    setup = ("--profile", str(DIRECT_PROFILE), "--topology", firmware) if direct else ("--firmware", firmware)
    with HilProcess.start("--fast", "--serial", "pty", "--seed", str(digit), *setup) as h:
        extra = ["--profile", str(DIRECT_PROFILE), "--camera", h.camera] if direct else []
        with contextlib.redirect_stdout(io.StringIO()):
            rc = cli.main(["--port", h.serial, "--digit", str(digit), "--models", str(models), "--seed", str(digit),
                           "--save", str(out), *extra])
        if rc != 0:
            raise RuntimeError(f"cal-runtime failed writing {digit} through --firmware {firmware} (exit {rc})")
    return out / f"digit{digit}_000.png"


def compare(firmwares: list[str], digits: list[int], out: Path, models: Path = ROOT / "runtime" / "models"
            ) -> list[dict]:
    rows = []
    for d in digits:
        row: dict = {"digit": d}
        imgs = []
        for fw in firmwares:
            png = write_digit(fw, d, out / fw, models)
            res = classify(png)
            row[fw] = None if res is None else (res[0], round(res[1], 3))
            imgs.append(cv2.imread(str(png), cv2.IMREAD_GRAYSCALE).tobytes())
        row["same_image"] = all(i == imgs[0] for i in imgs)
        row["same_verdict"] = len({row[fw] and row[fw][0] for fw in firmwares}) == 1
        rows.append(row)
    return rows


def _digits(text: str) -> list[int]:
    out: list[int] = []
    for part in text.split(","):
        a, _, b = part.partition("-")
        out += list(range(int(a), int(b or a) + 1))
    if not out or any(not 0 <= d <= 9 for d in out):
        raise argparse.ArgumentTypeError(f"digits must be 0..9, e.g. 0-9 or 1,4,7; got {text!r}")
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--firmware", nargs="+", default=["python", "c"], help="backends (default: python c)")
    ap.add_argument("--digits", type=_digits, default=list(range(10)), help="e.g. 0-9 (default) or 1,4,7")
    ap.add_argument("--out", type=Path, default=Path("out/hil_verdicts"), help="where the runs are saved")
    args = ap.parse_args(argv)
    rows = compare(args.firmware, args.digits, args.out)
    for r in rows:
        cells = "  ".join(f"{fw}: {r[fw][0]} (p={r[fw][1]:.3f})" if r[fw] else f"{fw}: -" for fw in args.firmware)
        print(f"digit {r['digit']}: {cells}  same image: {r['same_image']}  same verdict: {r['same_verdict']}")
    bad = [r["digit"] for r in rows if not r["same_verdict"]]
    print(f"digits={len(rows)} verdicts differ for {bad or 'none'}")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
