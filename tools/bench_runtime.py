"""Runtime benchmarks, as ratios against baselines measured in the same run (issue 6, "Performance").

1. Per-step host overhead (sampling + clip + IK + planning of one step) vs a bare
   `InferenceSession.run` of the same model: goal <= 2x.
2. Trajectory generation of a whole digit without arm motion (ONNX + sampling + planning + the
   coverage renderer as W(.)): per digit the best of 20 runs (the code's cost; medians, which
   carry a shared machine's preemptions, and the best CPU time are printed too), the slowest of the
   ten digits vs the paper's 0.57 s: goal <= 1/100.
3. Setpoints per second streamed back to back to `cal-hil --fast`, over a pty (serial, 1 Mbaud
   configured; a pty does not pace bytes, so the 1 Mbaud wire bound is printed beside it) and over
   slcan on a pty; each count is confirmed by the device's setpoints_accepted counter. In fast mode
   every setpoint also runs 10 ms of physics in the emulator, so the serial rate is repeated against
   the protocol device alone (firmware_proto's ControlTableDevice on a pty). Goal >= 1 kHz serial
   (the number in the last line is the one against cal-hil).

Last line: `overhead_ratio=X generation_vs_paper=Y serial_setpoints_per_s=Z`.
Run: `python -m tools.bench_runtime [--models DIR] [--quick] [--baseline-models DIR] [--step-only]`.
With --baseline-models the per-step cost (bare run + host work, CPU time) of those models is measured
in the same run and printed as `step_cost_vs_baseline=R` (e.g. the models before a contract change).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from firmware_proto.link import open_link
from firmware_proto.profile import load_profile
from hil_sim.harness import HilProcess
from runtime.arm import device_info_from_profile
from runtime.digits import DIGITS
from runtime.loop import SimulatedExecutor, curve_path
from runtime.planner import Planner, clip_to_box
from runtime.policy import DEFAULT_MODELS_DIR, load_policy
from runtime.session import simulate
from runtime.vision import CanonicalView
from tools.machine import print_machine

PAPER_GENERATION_S = 0.57
SYNC_WRITE_FRAME_BYTES = 29  # SYNC WRITE of 4-byte goal positions to 3 ids, Protocol 2.0 (no stuffing)


def bench_step_overhead(models: Path, reps: int) -> tuple[float, ...]:
    """(bare run us, host overhead us, the same two in CPU time, then the host's CPU time split into the curve,
    the planning and the camera view): medians over every step of `reps` rollouts of each digit.

    Measured inside real rollouts (the renderer standing in for the camera), each step timing the
    bare `InferenceSession.run` on that step's inputs and then the host work of the same step:
    sampling, clip to the box, planning (IK + limit checks of every waypoint, ticks). Interleaving
    the two keeps them under the same machine load. Both are also timed in CPU time of this thread
    (the session runs in it: one intra-op thread), which other processes' preemptions do not inflate.
    A model with a style (runtime/style.py) also pays, per step, the styling of its point and the mapping
    of the view back to the canonical frame (vision.CanonicalView); a model with a curve plans its
    segments one step late along the curve (runtime/curve.py): all of it counts as host work.
    """
    info = device_info_from_profile(load_profile())
    planner = Planner(info.geom, info.box)
    home = np.array(info.home_deg)
    outs = ["mean", "h_out"]
    bare, host, bare_cpu, host_cpu, parts = [], [], [], [], []
    clock, cpu = time.perf_counter, time.thread_time
    for d in DIGITS:
        pol = load_policy(models, d)
        sess = pol.session
        ex = SimulatedExecutor(info.geom, info.pen, home)
        for r in range(reps):
            rng = np.random.default_rng(r)
            ex.reset(home)
            h = pol.initial_hidden(rng)
            comp = None
            if pol.info.mixture:  # format 3: the state is (writing style, h); the graph takes the style too
                comp, h = h
            style = pol.info.style.sample(rng) if pol.info.style is not None else None
            view = CanonicalView(style) if style is not None else None
            curve = pol.info.curve
            img = np.zeros((1, 784), np.float32)
            pts: list = []
            for i in range(pol.k):
                feeds = {"image": img, "h": h} if comp is None else {"image": img, "h": h, "component": comp}
                c0, t0 = cpu(), clock()
                mean, h = sess.run(outs, feeds)
                t1, c1 = clock(), cpu()
                q = clip_to_box(pol.sample_point(mean[0], rng))
                if style is not None:
                    q = clip_to_box(style.apply(np.asarray(q)))
                pts.append(q)
                work = work_cpu = curve_cpu = 0.0
                for j in curve.due(i, pol.k):  # the moves this point completes, as the loop plans them
                    ta, ca = clock(), cpu()
                    prev = pts[j - 1] if j else None
                    path = curve_path(pts, j, info.pen.contact_z, curve)
                    cb = cpu()
                    motions = planner.step(prev, pts[j], j, ex.joints(), prev, path)
                    work, work_cpu, curve_cpu = work + clock() - ta, work_cpu + cpu() - ca, curve_cpu + cb - ca
                    for m in motions:
                        ex.execute(m)
                obs = ex.observe()
                t3, c3 = clock(), cpu()
                img = (obs.image if view is None else view.image(obs.ink, obs.changed)).reshape(1, 784)
                t4, c4 = clock(), cpu()
                if r:  # the first rollout of a model warms its caches
                    bare.append(t1 - t0)
                    host.append(work + t4 - t3)
                    bare_cpu.append(c1 - c0)
                    host_cpu.append(work_cpu + c4 - c3)
                    parts.append((curve_cpu, work_cpu - curve_cpu, c4 - c3))
    split = np.median(np.array(parts), axis=0) * 1e6
    return tuple(float(np.median(x) * 1e6) for x in (bare, host, bare_cpu, host_cpu)) + tuple(map(float, split))


def bench_model_call(models: Path, rounds: int = 30, n: int = 200) -> tuple[float, float, float]:
    """CPU us per call, best of interleaved rounds: `InferenceSession.run` with a feed dict, the runtime's
    `Policy.step` (buffers bound once, runtime/policy.py), and `run_with_iobinding` alone (onnxruntime's floor)."""
    pol = load_policy(models, 3)
    x, h = np.random.default_rng(0).random((1, 784), dtype=np.float32), pol.initial_hidden(np.random.default_rng(0))
    calls = (lambda: pol.session.run(["mean", "h_out"], {"image": x, "h": h}), lambda: pol.step(x, h),
             lambda: pol.session.run_with_iobinding(pol._binding))
    best = [float("inf")] * 3
    for _ in range(rounds):
        for i, fn in enumerate(calls):
            c = time.thread_time()
            for _ in range(n):
                fn()
            best[i] = min(best[i], (time.thread_time() - c) / n * 1e6)
    return best[0], best[1], best[2]


def bench_generation(models: Path, reps: int) -> tuple[dict[int, float], dict[int, float], dict[int, float]]:
    """Per digit: (best, median, best CPU) seconds over `reps` generations of its whole trajectory with the
    renderer as the camera. The best of several runs is the cost of the code itself; on a shared machine the
    median also carries other processes' preemptions, and the CPU time of this thread (the whole generation
    runs in it) does not, so all three are reported."""
    info = device_info_from_profile(load_profile())
    planner = Planner(info.geom, info.box)
    home = np.array(info.home_deg)
    best, med, cpu = {}, {}, {}
    for d in DIGITS:
        pol = load_policy(models, d)
        ex = SimulatedExecutor(info.geom, info.pen, home)
        ts, cs = [], []
        for r in range(reps + 1):
            c0, t0 = time.thread_time(), time.perf_counter()
            simulate(pol, info, r, executor=ex, planner=planner)  # the runtime's library call for a sample
            ts.append(time.perf_counter() - t0)
            cs.append(time.thread_time() - c0)
        # the first run warms caches
        best[d], med[d], cpu[d] = float(np.min(ts[1:])), float(np.median(ts[1:])), float(np.min(cs[1:]))
    return best, med, cpu


_DEVICE_ONLY = """
import signal, sys, threading
from firmware_proto.device import ControlTableDevice
from firmware_proto.profile import load_profile
from firmware_proto.pty_serve import PtyServer
srv = PtyServer(ControlTableDevice(load_profile()).feed).start()
print("serial: " + srv.port, flush=True)
print("ready", flush=True)
stop = threading.Event()
signal.signal(signal.SIGTERM, lambda *a: stop.set())
stop.wait()
srv.stop()
"""


def _setpoints(n: int) -> list[tuple[int, int, int]]:
    """A small circle in the middle of the box, in ticks (every one inside the joint limits)."""
    info = device_info_from_profile(load_profile())
    from runtime.kinematics import deg_to_ticks, paper_to_joints

    t = np.linspace(0, 2 * np.pi, n)
    q = paper_to_joints(info.geom, info.box, 14 + 4 * np.cos(t), 14 + 4 * np.sin(t), 2.0)
    return [tuple(int(v) for v in row) for row in deg_to_ticks(q)]


def bench_stream(backend: str, n: int, device_only: bool = False) -> float:
    """Setpoints/s to cal-hil --fast (or the bare protocol device), confirmed by its accepted-setpoint counter."""
    if device_only:  # the protocol state machine alone on a pty (no physics): what the link itself carries
        hil = HilProcess.start_command([sys.executable, "-c", _DEVICE_ONLY], timeout_s=60)
    else:
        hil = HilProcess.start("--fast", "--serial", "pty" if backend == "serial" else "none", "--can",
                               "slcan" if backend == "can" else "none", "--no-camera", timeout_s=60)
    try:
        if backend == "serial":
            link = open_link("serial", hil.endpoints["serial"], timeout_s=0.5)
        else:
            link = open_link("can", hil.endpoints["can-slcan"] + "@1000000", interface="slcan", timeout_s=0.5)
        with link:
            for sid in (1, 2, 3):
                link.write_field(sid, "torque_enable", 1)
            rows = _setpoints(n)
            before = int(link.read_field(200, "setpoints_accepted"))
            t0 = time.perf_counter()
            link.stream_setpoints(rows, 0.0)
            after = int(link.read_field(200, "setpoints_accepted"))  # a round trip: everything before it is in
            dt = time.perf_counter() - t0
        accepted = (after - before) // 3 if backend == "serial" else after - before
        if accepted < n:
            print(f"  warning: {backend}: device accepted {accepted} of {n} setpoints", file=sys.stderr)
        return accepted / dt
    finally:
        hil.stop()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="bench_runtime", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--models", type=Path, default=DEFAULT_MODELS_DIR)
    ap.add_argument("--quick", action="store_true", help="fewer repetitions")
    ap.add_argument("--baseline-models", type=Path, default=None, help="compare the per-step cost with these")
    ap.add_argument("--step-only", action="store_true", help="only the per-step measurements")
    a = ap.parse_args(argv)
    print_machine()
    bare, host, bare_cpu, host_cpu, s_curve, s_plan, s_view = bench_step_overhead(a.models, 6 if a.quick else 40)
    if a.baseline_models is not None:
        b = bench_step_overhead(a.baseline_models, 6 if a.quick else 40)
        print(f"per step (CPU time): {bare_cpu + host_cpu:.1f} us vs {b[2] + b[3]:.1f} us for {a.baseline_models} "
              f"(host {host_cpu:.1f} vs {b[3]:.1f} us; curve, planning, view {s_curve:.1f}, {s_plan:.1f}, "
              f"{s_view:.1f} vs {b[4]:.1f}, {b[5]:.1f}, {b[6]:.1f} us)")
        print(f"step_cost_vs_baseline={(bare_cpu + host_cpu) / (b[2] + b[3]):.3f}")
    ratio = host / bare
    print(f"per step: bare InferenceSession.run {bare:.1f} us, host overhead (sample + IK + plan) {host:.1f} us "
          f"-> ratio {ratio:.2f} (goal <= 2)")
    print(f"per step in CPU time of this thread: bare {bare_cpu:.1f} us, host {host_cpu:.1f} us "
          f"-> ratio {host_cpu / bare_cpu:.2f}; host medians: curve {s_curve:.1f}, planning {s_plan:.1f}, "
          f"camera view {s_view:.1f} us")
    run, step, floor = bench_model_call(a.models)
    print(f"model call (CPU us, best of rounds): InferenceSession.run {run:.1f}, Policy.step {step:.1f} "
          f"(IO binding, buffers bound once), run_with_iobinding alone {floor:.1f}")
    if a.step_only:
        return 0
    best, medians, cpu = bench_generation(a.models, 5 if a.quick else 20)
    gen, slowest = float(np.median(list(best.values()))), max(best.values())
    print("generation per digit, best of runs (ms): " + " ".join(f"{d}:{t * 1000:.2f}" for d, t in best.items()))
    print("generation per digit, median of runs (ms): " + " ".join(f"{d}:{t * 1000:.2f}" for d, t in medians.items()))
    print("generation per digit, best CPU time (ms): " + " ".join(f"{d}:{t * 1000:.2f}" for d, t in cpu.items()))
    print(f"generation: {slowest * 1000:.2f} ms the slowest digit ({max(best, key=best.get)}), {gen * 1000:.2f} ms the "
          f"median digit (best of runs) vs paper {PAPER_GENERATION_S} s -> {slowest / PAPER_GENERATION_S:.4f} "
          f"(goal <= 0.01 with the slowest); in CPU time the slowest {max(cpu.values()) * 1000:.2f} ms "
          f"-> {max(cpu.values()) / PAPER_GENERATION_S:.4f}")
    ns = 1000 if a.quick else 4000
    ser = bench_stream("serial", ns)
    wire = 1_000_000 / (10 * SYNC_WRITE_FRAME_BYTES)
    print(f"serial (pty, cal-hil --fast): {ser:.0f} setpoints/s; a real 1 Mbaud wire carries at most {wire:.0f}/s "
          f"({SYNC_WRITE_FRAME_BYTES}-byte SYNC WRITE, 8N1) (goal >= 1000)")
    bare_dev = bench_stream("serial", ns, device_only=True)
    print(f"serial (pty, protocol device only, no physics): {bare_dev:.0f} setpoints/s")
    can_rate = bench_stream("can", ns // 4)
    print(f"can (slcan on a pty, cal-hil --fast): {can_rate:.0f} setpoints/s")
    print_machine("machine after")
    print(f"overhead_ratio={ratio:.3f} generation_vs_paper={slowest / PAPER_GENERATION_S:.5f} "
          f"serial_setpoints_per_s={ser:.0f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
