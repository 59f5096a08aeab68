"""Benchmark one CSO generation at the paper's scale (N=300, digit 5, k=8): our trainer vs a naive baseline.

    .venv/bin/python tools/bench_train.py [--threads 1] [--draws 8] [--repeats 7] [--curve catmull-rom]

(a) ours: `trainer.cso.CSO.step` = random pairing, fused native loser update, batched rollout of the 150
    losers x `draws` noise draws (fused native kernel), Eq. 14 fitness.
(b) naive, same process, same work: per loser a `torch.nn.GRUCell` (+ Linear) built from its flat vector,
    rolled out in a Python loop over steps (batch = the draws) with the dense canvas as input and the torch
    writer, then a per-particle CSO update with torch.rand.
Two ceilings, measured in the same run at the kernels' thread count: memory bandwidth (a 400 MB float32
copy, read + write bytes / time) and compute (a 1536^3 float32 GEMM through torch, 2 flops per
multiply-add: what the cores' vector FMA units give at this precision). The work of one generation is
counted from its shapes (`work`): the loser update streams x_l, v_l, x_w in and x_l, v_l out (5 * 4 * D
bytes per loser) at ~16 float ops + ~30 int32 ops (its counter-based random numbers) per dimension; the
rollout of the losers x draws reads each particle's parameters other than W_ih once (9.5 KB) and one W_ih
row (336 B) per pixel any of its draws changes, and computes the GRU step (2 * 28 * 84 + 2 * 28 * 3
flops), its gates (~25 ops per unit), the ink (~30 ops per sub-pixel of every changed pixel) and the
incremental projection (2 * 84 flops per changed pixel); changed pixels are counted from a recorded
rollout of the same losers. Ops are 32-bit vector-lane operations (float and int alike). The roofline
time is max(bytes / bandwidth, ops / compute) (the binding ceiling is the larger), per phase and for the
generation; efficiency = roofline time / measured time. Phases are timed apart too: the update alone
(on copies) and the rollout + fitness alone, the latter also through the kernels built with the flags of
before issue 21 (`-march=native`, no `-fno-trapping-math`), interleaved: ``rollout_vs_old_build=R``.
Wall-clock best-of-`repeats` (the machine is shared; the minimum is the least disturbed run).
Last line: ``speedup_vs_naive=X roofline_efficiency=Y`` (against the binding ceiling); with ``--scaling`` the
generation is also timed at 1 and 2 threads in the same run: ``threads2_vs_1=R``. With ``--curve`` the same
generation is also timed with the writer on that curve (runtime/curve.py), printed as ``curve_vs_polyline=R``
(same run, same swarm).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from runtime.digits import K_PER_DIGIT, T_SCALE  # noqa: E402
from tools.machine import print_machine  # noqa: E402
from trainer import native  # noqa: E402
from trainer.cso import CSO, stream_generator  # noqa: E402
from trainer.fit import Problem, TrainConfig, bounds, make_problem  # noqa: E402
from trainer.fitness import fitness  # noqa: E402
from trainer.gru import LAYOUT, PARAM_COUNT, to_module  # noqa: E402
from trainer.writer import BatchCanvas  # noqa: E402

DIGIT = 5


def inputs(cfg: TrainConfig) -> tuple[np.ndarray, np.ndarray, str]:
    try:
        from trainer.fit import load_inputs

        train, labels = load_inputs(cfg, None)
        return train, labels, "MNIST digit 5 + derived labels"
    except Exception as e:  # the benchmark measures speed; synthetic inputs cost the same
        rng = np.random.default_rng(0)
        k = K_PER_DIGIT[DIGIT]
        labels = np.c_[rng.uniform(4, 24, (5 * k, 2)), rng.uniform(0, 4, 5 * k)].reshape(5, k, 3)
        return rng.random((200, 28, 28), np.float32), labels.astype(np.float32), f"synthetic ({type(e).__name__})"


def naive_generation(prob: Problem, X: torch.Tensor, V: torch.Tensor, fit: torch.Tensor, t: int, phi: float,
                     lo: torch.Tensor, hi: torch.Tensor) -> None:
    """The same generation, one particle at a time with stock torch modules."""
    n = X.shape[0]
    perm = torch.randperm(n, generator=stream_generator(0, t, 1))
    a, b = perm[: n // 2], perm[n // 2:]
    winners = torch.where(fit[a] <= fit[b], a, b)
    losers = torch.where(fit[a] <= fit[b], b, a)
    mean = X.mean(0)
    for w, lo_i in zip(winners.tolist(), losers.tolist(), strict=True):  # per-particle CSO update
        r1, r2, r3 = torch.rand(PARAM_COUNT), torch.rand(PARAM_COUNT), torch.rand(PARAM_COUNT)
        V[lo_i] = r1 * V[lo_i] + r2 * (X[w] - X[lo_i]) + phi * r3 * (mean - X[lo_i])
        X[lo_i] = torch.minimum(torch.maximum(X[lo_i] + V[lo_i], lo), hi)
    noise = prob.noise(t)
    k, R = prob.cfg.k, noise.draws
    target = prob.targets[noise.target_idx]
    with torch.no_grad():
        for p in losers.tolist():  # per-particle rollout through nn.GRUCell
            m = to_module(X[p])
            h = prob.h0_mean + prob.h0_std * noise.h0_eps
            canvas = BatchCanvas(R, prob.writer)
            img = torch.zeros(R, 784)
            traj = torch.empty(R, k, 3)
            for i in range(k):
                mu, h = m(img, h)
                q = prob.T * (mu + prob.point_std * noise.point_eps[:, i]).clamp(0, 1)
                traj[:, i] = q
                if i > 0:
                    img = canvas.draw(traj[:, i - 1], q).reshape(R, 784)
            fit[p] = fitness(img, target, traj, prob.labels, prob.cfg.fitness).mean()


def bandwidth(threads: int, repeats: int) -> float:
    torch.set_num_threads(threads)
    src = torch.ones(100_000_000)
    dst = torch.empty_like(src)
    dst.copy_(src)
    best = min(_timed(lambda: dst.copy_(src)) for _ in range(repeats))
    torch.set_num_threads(1)
    return 2 * src.numel() * 4 / best


def gemm_ceiling(threads: int, repeats: int, n: int = 1536) -> float:
    """float32 flop/s of a large torch GEMM on `threads` threads (2 flops per multiply-add)."""
    torch.set_num_threads(threads)
    g = torch.Generator().manual_seed(0)
    a, b = torch.randn(n, n, generator=g), torch.randn(n, n, generator=g)
    c = torch.empty(n, n)
    torch.mm(a, b, out=c)
    best = min(_timed(lambda: torch.mm(a, b, out=c)) for _ in range(repeats))
    torch.set_num_threads(1)
    return 2.0 * n ** 3 / best


def work(prob: Problem, X: torch.Tensor, losers: torch.Tensor, t: int) -> dict[str, tuple[float, float]]:
    """(bytes, ops) per phase of one generation, from the shapes and a recorded rollout of the losers."""
    from trainer.rollout import rollout

    nl, D = losers.numel(), PARAM_COUNT
    noise = prob.noise(t)
    R, k, s = noise.draws, prob.cfg.k, prob.writer.supersample
    ro = rollout(X, losers, noise, prob.h0_mean, prob.h0_std, prob.point_std, prob.T, k, prob.writer, record=True)
    frames = ro.frames.reshape(nl, R, k, 784)
    prev = torch.cat([torch.zeros(nl, R, 1, 784), frames[:, :, :-1]], dim=2)
    changed = frames != prev  # [nl, R, k, 784]: pixels whose value a step changed
    n_changed = float(changed.sum())
    rows = float(changed.any(dim=2).any(dim=1).sum())  # distinct W_ih rows per particle, summed
    small = PARAM_COUNT - (LAYOUT.w_ih[1] - LAYOUT.w_ih[0])
    B = nl * R
    update = (5 * 4 * D * nl, (16 + 30) * D * nl)
    roll_bytes = 4 * small * nl + 84 * 4 * rows + B * (784 + 3 * k) * 4
    roll_ops = B * k * (2 * 28 * 84 + 2 * 28 * 3 + 25 * 84) + n_changed * (2 * 84 + 30 * s * s)
    return {"update": (float(update[0]), float(update[1])), "rollout": (float(roll_bytes), float(roll_ops))}


def rollout_vs_old_build(prob: Problem, X: torch.Tensor, losers: torch.Tensor, t: int, repeats: int,
                         threads: int) -> tuple[float, float]:
    """Best-of, interleaved: the rollout through the kernels as built now vs built as before issue 21
    (-march=native, no -fno-trapping-math; the same source). Seconds (now, before)."""
    builds = (native.load(), native.load("native", ("-fno-trapping-math",)))
    noise = prob.noise(t)
    best = [float("inf"), float("inf")]
    real = native.load
    try:
        for _ in range(repeats):
            for i, lib in enumerate(builds):
                native.load = lambda isa=None, without=(), lib=lib: lib
                best[i] = min(best[i], _timed(lambda: prob.evaluate(X, losers, noise)))
    finally:
        native.load = real
    return best[0], best[1]


def _timed(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=1, help="2 = overlap the loser update with the rollout")
    ap.add_argument("--draws", type=int, default=8)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--curve", default=None, help="also time the writer on this curve (catmull-rom)")
    ap.add_argument("--curve-samples", type=int, default=4)
    ap.add_argument("--scaling", action="store_true", help="also time a generation at 1 and 2 threads")
    args = ap.parse_args()
    print_machine()
    # torch's own ops stay on one thread as in `cal-train fit`; --threads drives our kernels / update pipeline
    torch.set_num_threads(1)
    t_setup = time.perf_counter()
    cfg = TrainConfig(digit=DIGIT, draws=args.draws, threads=args.threads, progress=False)
    train, labels, source = inputs(cfg)
    stats = {"h0_mean": [0.0] * 28, "h0_std": [1.0] * 28, "point_std": [0.02] * 3}
    prob = make_problem(cfg, train, labels, stats)
    lo, hi = bounds(cfg)
    cso = CSO(lo, hi, particles=cfg.particles, phi=cfg.phi, seed=0,
              evaluate=lambda X, idx, t: prob.evaluate(X, idx, prob.noise(t)), threads=args.threads)
    state = cso.init()
    setup = time.perf_counter() - t_setup  # inputs, problem, the first evaluation of the whole swarm
    cso.step(state)  # warm-up (kernel build, caches)
    ours = min(_timed(lambda: cso.step(state)) for _ in range(args.repeats))

    X, V, fit = state.X.clone(), state.V.clone(), state.fit.clone()
    naive_generation(prob, X, V, fit, 1, cfg.phi, lo, hi)  # warm-up
    naive = min(_timed(lambda: naive_generation(prob, X, V, fit, 2, cfg.phi, lo, hi)) for _ in range(2))

    losers = cso.pairs(state.generation + 1, state.fit)[1]
    Xc, Vc, mc = state.X.clone(), state.V.clone(), state.mean.clone()
    keys = native.generation_keys(0, state.generation + 1)
    winners = cso.pairs(state.generation + 1, state.fit)[0]
    t_update = min(_timed(lambda: native.cso_update(Xc, Vc, mc, losers, winners, cfg.phi, lo, hi, keys,
                                                    threads=args.threads, moved=torch.zeros_like(mc)))
                   for _ in range(args.repeats))
    t_roll = min(_timed(lambda: prob.evaluate(state.X, losers, prob.noise(state.generation + 1)))
                 for _ in range(args.repeats))
    phases = work(prob, state.X, losers, state.generation + 1)
    r_now, r_before = rollout_vs_old_build(prob, state.X, losers, state.generation + 1, args.repeats, args.threads)
    bw = bandwidth(args.threads, 5)
    peak = gemm_ceiling(args.threads, 5)
    print(f"inputs: {source}; N={cfg.particles}, D={PARAM_COUNT}, k={cfg.k}, draws={cfg.draws}, "
          f"threads={args.threads}, kernels={'native' if native.available() else 'torch'} "
          f"({native.variant() if native.available() else '-'}), T={T_SCALE}")
    print(f"ceilings: memory {bw / 1e9:.2f} GB/s (copy, read+write), compute {peak / 1e9:.1f} Gflop/s "
          f"(float32 GEMM), at {args.threads} thread(s)")
    print(f"ours:  {ours * 1e3:8.1f} ms / generation (best of {args.repeats})")
    print(f"naive: {naive * 1e3:8.1f} ms / generation (GRUCell per particle, per-particle update; best of 2)")

    def bound(b: float, f: float) -> tuple[float, str]:
        return (b / bw, "memory") if b / bw >= f / peak else (f / peak, "compute")

    total_b = sum(b for b, _ in phases.values())
    total_f = sum(f for _, f in phases.values())
    for name, (b, f), t in (("update", phases["update"], t_update), ("rollout", phases["rollout"], t_roll)):
        r, which = bound(b, f)
        print(f"  {name:8s} {b / 1e6:7.1f} MB {f / 1e9:6.2f} Gop -> {which}-bound, roofline {r * 1e3:6.1f} ms, "
              f"measured {t * 1e3:6.1f} ms (efficiency {r / t:.2f})")
    print(f"  rollout + fitness with the kernels built as before (-march=native, trapping math): "
          f"{r_before * 1e3:.1f} ms vs {r_now * 1e3:.1f} ms now -> rollout_vs_old_build={r_before / r_now:.2f}")
    roof, which = bound(total_b, total_f)
    print(f"generation: {total_b / 1e6:.1f} MB, {total_f / 1e9:.2f} Gop -> {which}-bound, roofline {roof * 1e3:.1f} "
          f"ms (memory alone {total_b / bw * 1e3:.1f} ms, compute alone {total_f / peak * 1e3:.1f} ms)")
    print(f"paper-scale fit of one digit at this rate: setup {setup:.1f} s + 2400 generations = "
          f"{(setup + ours * 2400) / 60:.1f} min (paper: 4.1 h on an i7-6850K + GTX 1080 Ti)")
    if args.scaling:
        from dataclasses import replace

        times = {}
        for th in (1, 2):
            tp = make_problem(replace(cfg, threads=th), train, labels, stats)
            tcso = CSO(lo, hi, particles=cfg.particles, phi=cfg.phi, seed=0, threads=th,
                       evaluate=lambda X, idx, t, tp=tp: tp.evaluate(X, idx, tp.noise(t)))
            tcso.step(state)
            times[th] = min(_timed(lambda c=tcso: c.step(state)) for _ in range(args.repeats))
            tcso.close()
        print(f"threads: 1 -> {times[1] * 1e3:.1f} ms, 2 -> {times[2] * 1e3:.1f} ms / generation")
        print(f"threads2_vs_1={times[1] / times[2]:.2f}")
    print_machine("machine after")
    print(f"speedup_vs_naive={naive / ours:.1f} roofline_efficiency={roof / ours:.2f}")
    if args.curve:
        from dataclasses import replace

        cprob = make_problem(replace(cfg, curve=args.curve, curve_samples=args.curve_samples), train, labels, stats)
        ccso = CSO(lo, hi, particles=cfg.particles, phi=cfg.phi, seed=0,
                   evaluate=lambda X, idx, t: cprob.evaluate(X, idx, cprob.noise(t)), threads=args.threads)
        ccso.step(state)
        curved = min(_timed(lambda: ccso.step(state)) for _ in range(args.repeats))
        print(f"curve_vs_polyline={curved / ours:.2f} ({args.curve}, {args.curve_samples} sub-chords: "
              f"{curved * 1e3:.1f} ms / generation)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
