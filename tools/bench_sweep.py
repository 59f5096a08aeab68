"""Benchmark `cal-train sweep`: scaling on this machine and Ray's per-task overhead, in one run.

    .venv/bin/python tools/bench_sweep.py [--fits 8] [--particles 60] [--generations 40] [--sizes 8 32 128]

(a) scaling: the same sweep of ``--fits`` small fits (digits 0.., seed 0, the paper recipe at N, g) run
    by `--local` with one worker (the baseline) and by Ray on a local cluster of ``--cpus`` CPUs, one
    CPU per task; both results must be identical. Times are the sweep's (submission to last result),
    the backend's start-up (spawning the pool / starting the cluster) apart.
(b) overhead: n tiny fits (N=4, g=1, a 1-epoch VAE on 4 images) for each n in ``--sizes``, on Ray
    and on a --local pool of as many workers; per-task overhead = (wall - sum of the fits' own
    times / workers) / n, i.e. everything that is not the fit (scheduling, transfer, worker start,
    the task's record). Also Ray's bare round trip: n no-op tasks.
(c) the estimate of docs/training.md: ten digits x 5 seeds at the paper's scale on a 64-CPU cluster,
    from the per-digit times `make models` measured (<models>/training.json) and (b)'s overhead.
Prints the machine (CPU model, cores, load before/after: the machine is shared, so numbers move).
Last line: ``scaling_ray2_vs_local1=X ray_overhead_s_per_task=8:a,32:b,128:c``.
"""

from __future__ import annotations

import argparse
import json
import logging
import shutil
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tools.machine import machine  # noqa: E402
from trainer.sweep import load_spec  # noqa: E402
from trainer.sweep.backends import Backend, LocalBackend, RayBackend  # noqa: E402
from trainer.sweep.run import run_sweep  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
TINY = {"particles": 4, "generations": 1, "draws": 1, "validation_draws": 1, "n_train": 4, "vae.epochs": 1}


def spec_file(d: Path, storage: Path, digits: list[int], seeds: list[int], sets: dict) -> Path:
    text = [f'storage = "{storage}"', 'recipes = ["paper"]', f"digits = {digits}", f"seeds = {seeds}", "[set]"]
    text += [f'"{k}" = {json.dumps(v)}' for k, v in sets.items()]
    p = d / f"{storage.name}.toml"
    p.write_text("\n".join(text) + "\n")
    return p


def timed_sweep(spec_path: Path, backend: Backend) -> tuple[float, dict]:
    """Wall of run_sweep on an already started backend (left open), and its results."""
    t0 = time.perf_counter()
    res = run_sweep(load_spec(spec_path), lambda: backend, progress="quiet")
    return time.perf_counter() - t0, res


class Open:
    """A backend whose close() is deferred, so that one cluster serves several sweeps."""

    def __init__(self, backend: Backend) -> None:
        self.b = backend

    def __getattr__(self, name):
        return getattr(self.b, name)

    def close(self) -> None:
        pass


def started(make) -> tuple[float, Backend]:
    t0 = time.perf_counter()
    b = make()
    return time.perf_counter() - t0, b


def overhead(res: dict, wall: float, workers: int) -> float:
    fits = sum(r["task_s"] for r in res["tasks"])  # each fit() call's wall time in its worker
    return (wall - fits / workers) / len(res["tasks"])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fits", type=int, default=8)
    ap.add_argument("--particles", type=int, default=60)
    ap.add_argument("--generations", type=int, default=40)
    ap.add_argument("--cpus", type=int, default=2, help="CPUs of the local Ray cluster (and local pool in (b))")
    ap.add_argument("--sizes", type=int, nargs="*", default=[8, 32, 128])
    ap.add_argument("--models", type=Path, default=REPO / "runtime" / "models", help="for (c): training.json")
    args = ap.parse_args()
    print(f"machine: {machine()}", flush=True)
    work = Path(tempfile.mkdtemp(prefix="bench_sweep."))
    small = {"particles": args.particles, "generations": args.generations}
    try:
        # (a) scaling
        digits = [d % 10 for d in range(args.fits)]
        seeds = sorted({d // 10 for d in range(args.fits)})
        if args.fits > 10:
            raise SystemExit("--fits <= 10 (one per digit)")
        up_l, local = started(lambda: LocalBackend(1))
        t_local, r_local = timed_sweep(spec_file(work, work / "local1", digits, seeds, small), Open(local))
        local.close()
        up_r, ray_b = started(lambda: RayBackend(num_cpus=args.cpus))
        import ray

        try:
            t_ray, r_ray = timed_sweep(spec_file(work, work / "ray", digits, seeds, small), Open(ray_b))
            same = [a["fitness"] for a in r_local["tasks"]] == [b["fitness"] for b in r_ray["tasks"]]
            per_fit = sum(r["task_s"] for r in r_local["tasks"]) / args.fits
            per_ray = sum(r["task_s"] for r in r_ray["tasks"]) / args.fits
            print(f"(a) {args.fits} fits N={args.particles} g={args.generations}: --local 1 worker {t_local:.1f} s "
                  f"(pool start {up_l:.1f} s), Ray {ray_b.workers} workers {t_ray:.1f} s (cluster start {up_r:.1f} s); "
                  f"results identical: {same}", flush=True)
            # if the ratio falls short: slower fits (the CPUs are shared) or idle workers (overhead)?
            print(f"    mean fit {per_fit:.1f} s alone, {per_ray:.1f} s two at a time; Ray's time not in a fit: "
                  f"{t_ray - args.fits * per_ray / ray_b.workers:.1f} s", flush=True)
            scaling = t_local / t_ray
            print(f"    ratio {scaling:.2f}x (with start-up: {(t_local + up_l) / (t_ray + up_r):.2f}x)", flush=True)
            # (b) overhead
            over: dict[int, float] = {}
            noop = ray.remote(num_cpus=1)(lambda: None)
            ray.get(noop.remote())
            lb = Open(LocalBackend(args.cpus))  # warmed like Ray's workers are: torch imported once per worker
            timed_sweep(spec_file(work, work / "warm", [1], list(range(args.cpus)), TINY), lb)
            for n in args.sizes:
                t, res = timed_sweep(spec_file(work, work / f"tiny{n}", [1], list(range(n)), TINY), Open(ray_b))
                over[n] = overhead(res, t, ray_b.workers)
                t0 = time.perf_counter()
                ray.get([noop.remote() for _ in range(n)])
                rt = (time.perf_counter() - t0) / n
                tl, rl = timed_sweep(spec_file(work, work / f"tinyl{n}", [1], list(range(n)), TINY), lb)
                print(f"(b) {n:4d} tiny fits: Ray {t:.1f} s, overhead {over[n]:.3f} s/task; --local {args.cpus} "
                      f"workers {tl:.1f} s, overhead {overhead(rl, tl, args.cpus):.3f} s/task; Ray no-op round trip "
                      f"{rt * 1e3:.1f} ms/task", flush=True)
            lb.b.close()
        finally:
            ray_b.close()
        # (c) the 64-CPU estimate
        tj = args.models / "training.json"
        if tj.is_file():
            per = {int(d): v.get("trainer_elapsed_s") or v["wall_s"] for d, v in json.loads(tj.read_text())["digits"]
                   .items() if v.get("ok") and v.get("particles") == 300 and v.get("generations") == 2400}
            if len(per) == 10:
                tasks, cpus = 50, 64
                o = max(over.values()) if over else 0.0
                wave = max(per.values()) + o
                where = tj.relative_to(REPO) if tj.is_relative_to(REPO) else tj
                times = ", ".join(f"{d}: {per[d]:.0f} s" for d in sorted(per))
                print(f"(c) paper scale, per digit (make models, {where}): {times}; 10 digits x 5 seeds = {tasks} "
                      f"tasks on {cpus} CPUs (1 thread each) = one wave: {wave / 60:.1f} min (slowest digit + "
                      f"overhead), {5 * sum(per.values()) / 3600:.2f} CPU-hours; on this machine ({args.cpus} "
                      f"CPUs): {5 * sum(per.values()) / args.cpus / 3600:.2f} h", flush=True)
        print(f"machine after: {machine()}")
        print(f"scaling_ray{args.cpus}_vs_local1={scaling:.2f} ray_overhead_s_per_task="
              + ",".join(f"{n}:{v:.3f}" for n, v in over.items()))
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    logging.getLogger("ray").setLevel(logging.WARNING)
    sys.exit(main())
