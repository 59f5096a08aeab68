"""The fault campaign of docs/reliability.md: every digit over serial and over CAN on a faulty line.

Each run starts a fresh `cal-hil --fast` (realtime with --realtime) with
`--faults corrupt=C,drop_frames=D,latency=L~L` (L = the link's default reply timeout, so reply latency
spans 0..2x the timeout), writes one sample through the
runtime's library API (runtime.session) with the DEFAULT options, and checks the goals:
- the digit completes;
- no goal outside the joint limits was sent or applied (every commanded tick against the device's
  limits, and the device's setpoints_rejected counter);
- no reply was taken for the wrong request: after the digit, 60 reads of fields whose true values
  differ (min/max position limit, model number of every servo) on the same faulty line, counted wrong;
- an aborted run left the pen up and a partial JSON naming the error.

  python -m tools.fault_campaign                       # all ten digits, serial and CAN (17 min here, loaded)
  python -m tools.fault_campaign --digits 1 --links serial --seed 3

Prints one row per run and a last line `runs=N complete=N wrong_replies=N outside_limits=N
aborted_unsafe=N`; exits 1 if any goal was missed.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

from firmware_proto.argtypes import Parser, integer, number
from firmware_proto.control_table import ticks_to_deg
from firmware_proto.link import LinkError, open_link
from firmware_proto.link_backends import BACKENDS
from firmware_proto.profile import load_profile
from hil_sim.harness import emulator
from runtime.policy import DEFAULT_MODELS_DIR, load_policy
from runtime.session import Session
from tools.machine import print_machine

PROBE_FIELDS = ("min_position_limit", "max_position_limit", "model_number")
_PROFILE = load_profile()
CONTACT_DEG = _PROFILE.pen_z_to_deg(_PROFILE.pen.contact_z)  # the pen is up when above this angle


@dataclass
class Run:
    link: str
    digit: int
    complete: bool
    error: str | None
    wall_s: float
    retries: int
    stale: int
    wrong: int
    probes: int
    outside: int
    unsafe: bool


def faults_for(backend: str, corrupt: float, drop: float) -> str:
    lat_ms = BACKENDS[backend].reply_timeout_s * 1000
    return f"corrupt={corrupt:g},drop_frames={drop:g},latency={lat_ms:g}ms~{lat_ms:g}ms"


def _endpoint(h, backend: str) -> str:
    return h.serial if backend == "serial" else h.slcan_channel


def _probe(backend: str, channel: str, n: int) -> tuple[int, int]:
    """(wrong values, reads answered) over n reads of fields with known, distinct values."""
    wrong = done = 0
    with open_link(backend, channel, timeout_s=BACKENDS[backend].reply_timeout_s, retries=8) as link:
        truth = {}
        for sid in (1, 2, 3):
            for f in PROBE_FIELDS:
                for _ in range(5):  # the truth read under the same faults; agree on a value seen 2x in a row
                    try:
                        truth[(sid, f)] = link.read_field(sid, f)
                        break
                    except LinkError:
                        continue
        keys = sorted(truth)
        for i in range(n):
            sid, f = keys[i % len(keys)]
            try:
                v = link.read_field(sid, f)
            except LinkError:
                continue
            done += 1
            wrong += v != truth[(sid, f)]
    return wrong, done


def _outside(session: Session) -> int:
    lim = session.info.geom
    bad = 0
    for ticks in session.arm.commanded:
        for t, joint in zip(ticks, (lim.shoulder, lim.elbow, lim.pen), strict=True):
            deg = ticks_to_deg(int(t))
            bad += not joint.min_deg - 0.09 <= deg <= joint.max_deg + 0.09  # one tick of rounding
    return bad


def run_one(backend: str, digit: int, seed: int, faults: str, models: Path, out: Path, probes: int,
            realtime: bool = False) -> Run:
    pol = load_policy(models, digit)
    t0 = time.perf_counter()
    with emulator(*(() if realtime else ("--fast",)), "--serial", "pty" if backend == "serial" else "none",
                  "--can", "slcan" if backend == "can" else "none", "--faults", faults, "--seed", str(seed)) as h:
        channel = _endpoint(h, backend)
        error = None
        outside = 0
        retries = stale = 0
        try:
            with Session.open(backend, channel, warn=lambda _m: None) as s:
                try:
                    s.write(pol, seed, save=out)
                finally:
                    outside = _outside(s)
                    retries = s.link.retries_used
                    stale = getattr(s.link, "stale_replies", 0)
        except (LinkError, RuntimeError, OSError, ValueError) as e:
            error = str(e)
        wall = time.perf_counter() - t0
        unsafe = False
        with open_link(backend, channel, timeout_s=0.25, retries=20) as link:
            outside += int(link.read_field(200, "setpoints_rejected"))
            if error is not None:
                doc_path = out / f"digit{digit}_000.json"
                doc = json.loads(doc_path.read_text()) if doc_path.exists() else {}
                pen = ticks_to_deg(int(link.read_field(3, "present_position")))
                unsafe = doc.get("complete") is not False or not doc.get("error") or pen <= CONTACT_DEG
        wrong, answered = _probe(backend, channel, probes) if probes else (0, 0)
    return Run(backend, digit, error is None, error, wall, retries, stale, wrong, answered, outside, unsafe)


def main(argv: list[str] | None = None) -> int:
    ap = Parser(prog="fault_campaign", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--digits", type=integer(0, 9), nargs="+", default=list(range(10)))
    ap.add_argument("--links", choices=sorted(BACKENDS), nargs="+", default=["serial", "can"])
    ap.add_argument("--corrupt", type=number(0, 1), default=0.01, help="byte corruption rate (default 0.01)")
    ap.add_argument("--drop", type=number(0, 1), default=0.05, help="frame drop rate (default 0.05)")
    ap.add_argument("--seed", type=integer(0, 2**31), default=1)
    ap.add_argument("--probes", type=integer(0, 10000), default=60, help="reads of known values after each digit")
    ap.add_argument("--models", type=Path, default=DEFAULT_MODELS_DIR)
    ap.add_argument("--realtime", action="store_true", help="the emulator in realtime mode (default --fast)")
    a = ap.parse_args(argv)
    runs: list[Run] = []
    print_machine()
    print(f"{'link':6} {'digit':5} {'done':5} {'wall_s':>7} {'retries':>7} {'stale':>5} {'wrong':>5} "
          f"{'probes':>6} {'outside':>7} {'unsafe':>6}  error", flush=True)
    for backend in a.links:
        faults = faults_for(backend, a.corrupt, a.drop)
        print(f"# {backend}: cal-hil {'' if a.realtime else '--fast '}--faults {faults}", flush=True)
        for d in a.digits:
            with tempfile.TemporaryDirectory() as tmp:
                r = run_one(backend, d, a.seed + d, faults, a.models, Path(tmp), a.probes, a.realtime)
            runs.append(r)
            print(f"{r.link:6} {r.digit:5} {'yes' if r.complete else 'NO':5} {r.wall_s:7.1f} {r.retries:7} "
                  f"{r.stale:5} {r.wrong:5} {r.probes:6} {r.outside:7} {'YES' if r.unsafe else 'no':>6}  "
                  f"{(r.error or '')[:100]}", flush=True)
    n_ok = sum(r.complete for r in runs)
    wrong = sum(r.wrong for r in runs)
    outside = sum(r.outside for r in runs)
    unsafe = sum(r.unsafe for r in runs)
    print_machine()
    print(f"runs={len(runs)} complete={n_ok} wrong_replies={wrong} outside_limits={outside} aborted_unsafe={unsafe}")
    return 0 if n_ok == len(runs) and not (wrong or outside or unsafe) else 1


if __name__ == "__main__":
    sys.exit(main())
