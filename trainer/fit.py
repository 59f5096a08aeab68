"""`cal-train fit`: VAE pretraining, then CSO over the GRU generator's weights for one digit.

Run directory (``<out>/digit_D/``): ``checkpoint.pt`` (atomic, every ``checkpoint_every``
generations and at the end), ``result.pt`` (the chosen particle + everything export needs),
``history.json``, ``fitness_curve.png`` (Fig. 11), ``writing_process.png`` (Fig. 9/10).

Fair comparison under the stochastic fitness: every evaluation in generation t uses the same noise
round (h0 draws, point draws, shape-target images; ``draws`` of each), drawn from (seed, t), and a
particle's fitness is its mean over the draws. Pairs are compared on the stored fitness of each
particle (winners are not re-evaluated unless ``reevaluate="all"``). At the end the best-ever particle
and the 8 best of the final swarm are scored on ``validation_draws`` fresh draws; the lowest wins.
"""

from __future__ import annotations

import json
import math
import signal
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from runtime.digits import K_PER_DIGIT, K_RANGE, T_SCALE

from . import checkpoint as ckpt
from . import native
from .cso import CSO, SwarmState, stream_generator
from .fitness import FitnessConfig, combine_draws, draw_spread, fitness
from .gru import LAYOUT, PARAM_COUNT
from .rollout import Noise, make_noise, rollout
from .vae import VAEConfig, train_vae
from .writer import Randomisation, WriterConfig

TRAINER_VERSION = "1"
VALIDATION_STREAM = 1_000_003


INITS = ("uniform", "labels", "styles")


class FitError(Exception):
    """A bad training setting or input; the message says what to change."""


@dataclass(frozen=True)
class TrainConfig:
    digit: int
    particles: int = 300
    generations: int = 2400
    phi: float = 0.25
    seed: int = 0
    draws: int = 8  # noise draws per evaluation (common to all particles of a generation)
    bound: float = 0.5  # positions of the GRU weights in [-bound, bound]
    bound_fc: float = 0.5  # ... and of the output layer
    reevaluate: str = "losers"
    n_train: int = 200
    data_seed: int = 0
    label_seed: int = 0
    validation_draws: int = 64
    checkpoint_every: int = 200
    threads: int = 1
    progress: bool = True
    preset: str = "paper"
    fitness: FitnessConfig = field(default_factory=FitnessConfig)
    vae: VAEConfig = field(default_factory=VAEConfig)
    randomisation: Randomisation = field(default_factory=Randomisation)
    supersample: int = 2
    # Beyond the paper (issue 7): "uniform" = the paper's start; "labels" / "styles" = trainer/seed_labels.py
    init: str = "uniform"
    init_spread: float = 0.05
    init_fraction: float = 1.0
    # init=labels: > 0 clones the seed to slant and widen the labels by h0, this times the spread the
    # training images have beyond the labels' (trainer/seed_labels.affine_spread); 0 = off
    init_affine: float = 0.0
    init_closed_loop: int = 0  # init=labels: extra seed-fitting steps on the GRU's own canvases (0 = off)
    # Trajectory points; 0 = the paper's k for the digit (runtime.digits.K_PER_DIGIT)
    points: int = 0
    # Where h0's statistics come from (PAPER-NOTES item 3): "digit" = one Gaussian per digit (the
    # aggregate posterior); "sample" = the VAE posterior of one training image, the one that is the
    # draw's shape target P, so a generator can learn to write the sample its h0 encodes (pair it with
    # fitness.shape_target="sample"; "nearest" ignores which image the draw's target is).
    h0_source: str = "digit"

    def __post_init__(self) -> None:
        if self.digit not in range(10):
            raise FitError(f"digit must be 0..9, got {self.digit}")
        if self.particles < 2:
            raise FitError(f"particles must be >= 2, got {self.particles}")
        if self.generations < 0:
            raise FitError(f"generations must be >= 0, got {self.generations}")
        if not (math.isfinite(self.phi) and self.phi >= 0):
            raise FitError(f"phi must be a finite number >= 0, got {self.phi}")
        if self.draws < 1 or self.validation_draws < 1:
            raise FitError(f"draws and validation_draws must be >= 1, got {self.draws} and {self.validation_draws}")
        if not (self.bound > 0 and self.bound_fc > 0):
            raise FitError(f"bound and bound_fc must be > 0, got {self.bound} and {self.bound_fc}")
        if self.checkpoint_every < 1:
            raise FitError(f"checkpoint_every must be >= 1, got {self.checkpoint_every}")
        if self.threads < 1:
            raise FitError(f"threads must be >= 1, got {self.threads}")
        if self.supersample < 1:
            raise FitError(f"supersample must be >= 1, got {self.supersample}")
        if self.n_train < 2:
            raise FitError(f"n_train must be >= 2, got {self.n_train}")
        if self.init not in INITS or not 0 < self.init_fraction <= 1 or self.init_spread < 0:
            raise FitError(f"init must be one of {', '.join(INITS)}, init_fraction in (0, 1], init_spread >= 0")
        if not self.init_affine >= 0 or (self.init_affine > 0 and self.init != "labels"):
            raise FitError(f"init_affine must be >= 0 and needs init='labels' (--init labels), "
                           f"got {self.init_affine} with init={self.init!r}")
        if self.init_closed_loop < 0 or (self.init_closed_loop > 0 and self.init != "labels"):
            raise FitError(f"init_closed_loop must be >= 0 and needs init='labels' (--init labels), "
                           f"got {self.init_closed_loop} with init={self.init!r}")
        if self.h0_source not in ("digit", "sample"):
            raise FitError(f"h0_source must be 'digit' or 'sample', got {self.h0_source!r}")
        if self.points and self.points not in K_RANGE:
            raise FitError(f"points must be 0 (the paper's k) or {K_RANGE.start}..{K_RANGE.stop - 1}, "
                           f"got {self.points}")

    @property
    def k(self) -> int:
        return self.points or K_PER_DIGIT[self.digit]

    def as_dict(self) -> dict:
        d = asdict(self)
        d["k"] = self.k
        return d


def quick(cfg: TrainConfig) -> TrainConfig:
    """The smoke-test preset: tiny swarm, few generations, a short VAE. Seconds, not minutes."""
    return replace(cfg, particles=16, generations=12, draws=2, validation_draws=8, checkpoint_every=5, preset="quick",
                   vae=replace(cfg.vae, epochs=3))


def bounds(cfg: TrainConfig) -> tuple[torch.Tensor, torch.Tensor]:
    hi = torch.full((PARAM_COUNT,), cfg.bound)
    hi[LAYOUT.w_fc[0]:] = cfg.bound_fc
    return -hi, hi


@dataclass
class Problem:
    """Everything the fitness of one digit needs (fixed for the whole run)."""

    cfg: TrainConfig
    writer: WriterConfig
    targets: torch.Tensor  # [n_train, 784] training images (shape targets)
    mean_target: torch.Tensor  # [784]
    labels: torch.Tensor  # [5, k, 3]
    h0_mean: torch.Tensor
    h0_std: torch.Tensor
    point_std: torch.Tensor
    T: torch.Tensor
    h0_bank_mean: torch.Tensor | None = None  # [n_train, 28] per-image posteriors (h0_source="sample")
    h0_bank_std: torch.Tensor | None = None

    def h0_params(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(mean, std) h0 is drawn from: [28] per digit, or [n_train, 28] per training image (h0_source)."""
        if self.cfg.h0_source == "sample":
            return self.h0_bank_mean, self.h0_bank_std
        return self.h0_mean, self.h0_std

    def h0_stats(self, noise: Noise) -> tuple[torch.Tensor, torch.Tensor]:
        """(mean, std) of h0 for one noise round: [28], or [R, 28] from each draw's shape-target image."""
        mean, std = self.h0_params()
        return (mean[noise.target_idx], std[noise.target_idx]) if mean.dim() == 2 else (mean, std)

    def noise(self, generation: int, stream: int = 2, draws: int | None = None) -> Noise:
        g = stream_generator(self.cfg.seed, generation, stream)
        return make_noise(g, draws or self.cfg.draws, self.cfg.k, self.targets.shape[0], self.writer)

    def evaluate(self, X: torch.Tensor, idx: torch.Tensor, noise: Noise) -> torch.Tensor:
        """Mean fitness over the noise draws of particles X[idx]: [len(idx)]."""
        ro = rollout(X, idx, noise, *self.h0_stats(noise), self.point_std, self.T, self.cfg.k, self.writer,
                     threads=self.cfg.threads)
        if self.cfg.fitness.shape_target == "sample":
            target = self.targets[noise.target_idx][None]  # [1, R, 784]: draw r's target, shared by all particles
        elif self.cfg.fitness.shape_target == "nearest":
            target = self.targets  # [T, 784]: the best matches among all training images
        else:
            target = self.mean_target[None, None]
        fc = self.cfg.fitness
        f = combine_draws(fitness(ro.image, target, ro.traj, self.labels, fc), fc)
        return f - fc.diversity * draw_spread(ro.image, fc.eta) if fc.diversity > 0 else f


def load_inputs(cfg: TrainConfig, data_dir: str | None) -> tuple[np.ndarray, np.ndarray]:
    """(training images [n, 28, 28], labels [5, k, 3]) from the data layer."""
    from trainer.data.labels import load_labels
    from trainer.data.mnist import training_split

    train, _ = training_split(cfg.digit, n=cfg.n_train, seed=cfg.data_seed, data_dir=data_dir)
    labels = load_labels(cfg.digit, k=cfg.k, data_dir=data_dir, seed=cfg.label_seed)
    return train, labels


def make_problem(cfg: TrainConfig, train: np.ndarray, labels: np.ndarray, stats: dict) -> Problem:
    lab = torch.as_tensor(np.asarray(labels, np.float32))
    if tuple(lab.shape[1:]) != (cfg.k, 3):
        raise FitError(f"labels of digit {cfg.digit} have shape {tuple(lab.shape)}, expected [5, {cfg.k}, 3]")
    tr = torch.as_tensor(np.asarray(train, np.float32)).reshape(len(train), -1)
    bank = None, None
    if cfg.h0_source == "sample":
        if len(stats.get("h0_bank_mean", [])) != len(train):
            raise FitError("h0_source='sample' needs the per-image VAE posteriors, which this run's statistics "
                           "lack (a checkpoint from before the option): start a new run with another --out")
        bank = torch.tensor(stats["h0_bank_mean"]), torch.tensor(stats["h0_bank_std"])
    return Problem(cfg=cfg, writer=WriterConfig(supersample=cfg.supersample, randomisation=cfg.randomisation),
                   targets=tr, mean_target=tr.mean(0), labels=lab,
                   h0_mean=torch.tensor(stats["h0_mean"]), h0_std=torch.tensor(stats["h0_std"]),
                   point_std=torch.tensor(stats["point_std"]), T=torch.tensor(T_SCALE),
                   h0_bank_mean=bank[0], h0_bank_std=bank[1])


def run_dir(out: Path, digit: int) -> Path:
    return Path(out) / f"digit_{digit}"


def fit(cfg: TrainConfig, out: Path, resume: bool = False, data_dir: str | None = None,
        inputs: tuple[np.ndarray, np.ndarray] | None = None, plots: bool = True,
        on_generation: Callable[[int, float], None] | None = None) -> dict:
    """Train one digit into ``out/digit_D``; returns the result summary.

    ``inputs`` (train images, labels) bypasses the data layer; ``plots=False`` skips the two figures;
    ``on_generation(generation, best_f)`` is called after every generation (a sweep's progress view).
    """
    torch.set_num_threads(1)  # torch ops here are small; `threads` drives the kernels and the update pipeline
    rd = run_dir(out, cfg.digit)
    cp_path = rd / "checkpoint.pt"
    config = cfg.as_dict()
    if not resume and cp_path.exists():
        raise FitError(f"{rd} already holds a run; pass --resume to continue it or choose another --out")
    for stale in rd.glob("*.tmp"):  # left by a kill -9 during an atomic write; never read
        stale.unlink(missing_ok=True)
    train, labels = inputs if inputs is not None else load_inputs(cfg, data_dir)
    t_start = time.perf_counter()
    if resume:
        try:
            saved = ckpt.load(cp_path, config, TRAINER_VERSION)
        except ckpt.CheckpointError as e:
            raise FitError(str(e)) from None
        stats, history = saved["stats"], saved["history"]
        swarm = SwarmState.from_dict(saved["swarm"])
        elapsed0 = saved.get("elapsed_s", 0.0)
    else:
        _, vs = train_vae(train, cfg.vae, seed=cfg.seed)
        stats = vs.as_dict()
        swarm, history, elapsed0 = None, {"best": [], "mean": [], "generation": []}, 0.0
    prob = make_problem(cfg, train, labels, stats)
    cso = CSO(*bounds(cfg), particles=cfg.particles, phi=cfg.phi, seed=cfg.seed,
              evaluate=lambda X, idx, t: prob.evaluate(X, idx, prob.noise(t)), reevaluate=cfg.reevaluate,
              threads=cfg.threads)
    if swarm is None and cfg.init in ("labels", "styles"):
        from .seed_labels import fit_seed, seeded_init

        h0m, h0s = prob.h0_params()
        affine = None
        if cfg.init_affine > 0:
            from .seed_labels import affine_spread
            from .writer import render_batch

            affine = affine_spread(train, render_batch(prob.labels, prob.writer).numpy(), cfg.init_affine)
            history["init_affine"] = {"shear_std": affine[0], "log_width_std": affine[1]}
        seed_x = fit_seed(prob.labels, h0m, h0s, prob.T, prob.writer, cso.lo, cso.hi, cfg.seed,
                          styles=cfg.init == "styles", affine=affine, closed_loop_steps=cfg.init_closed_loop)
        swarm = seeded_init(cso, seed_x, cfg.init_spread, cfg.init_fraction)
        _record(history, swarm)
    if swarm is None:
        swarm = cso.init()
        _record(history, swarm)

    def save_checkpoint() -> None:
        state = {"swarm": swarm.as_dict(), "stats": stats, "history": history,
                 "elapsed_s": elapsed0 + time.perf_counter() - t_start}
        ckpt.save(cp_path, state, config, TRAINER_VERSION)

    bar = _progress(cfg, swarm.generation)
    stop = _StopOnSigint()
    try:
        while swarm.generation < cfg.generations:
            if stop.requested:  # Ctrl-C: checkpoint the consistent state between generations, then stop
                save_checkpoint()
                raise KeyboardInterrupt
            cso.step(swarm)
            _record(history, swarm)
            if on_generation is not None:
                on_generation(swarm.generation, swarm.best_f)
            if bar is not None:
                bar.update(1)
                bar.set_postfix(best=f"{swarm.best_f:.4f}", mean=f"{history['mean'][-1]:.4f}", refresh=False)
            if swarm.generation % cfg.checkpoint_every == 0:
                save_checkpoint()
    finally:
        stop.restore()
        if bar is not None:
            bar.close()
    save_checkpoint()
    cso.close()
    return finish(cfg, prob, swarm, stats, history, rd, elapsed0 + time.perf_counter() - t_start, plots)


class _StopOnSigint:
    """Turns the first Ctrl-C into a request honoured between generations (a second one interrupts at once)."""

    def __init__(self) -> None:
        self.requested = False
        self._old = None
        try:
            self._old = signal.signal(signal.SIGINT, self._handle)
        except ValueError:  # not the main thread: leave SIGINT alone
            self._old = None

    def _handle(self, signum, frame) -> None:
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True

    def restore(self) -> None:
        if self._old is not None:
            signal.signal(signal.SIGINT, self._old)
            self._old = None


def _record(history: dict, s: SwarmState) -> None:
    history["generation"].append(s.generation)
    history["best"].append(s.best_f)
    history["mean"].append(float(s.fit.mean()))


def _progress(cfg: TrainConfig, done: int):
    if not cfg.progress:
        return None
    from tqdm import tqdm

    return tqdm(total=cfg.generations, initial=done, desc=f"digit {cfg.digit}", unit="gen", dynamic_ncols=True,
                mininterval=0.5)


def finish(cfg: TrainConfig, prob: Problem, swarm: SwarmState, stats: dict, history: dict, rd: Path,
           elapsed_s: float, plots: bool = True) -> dict:
    """Choose the particle on fresh validation draws, write result.pt, history and the two figures."""
    top = torch.argsort(swarm.fit)[:8]
    cands = torch.cat([swarm.best_x[None], swarm.X[top]])
    val_noise = prob.noise(0, stream=VALIDATION_STREAM, draws=cfg.validation_draws)
    val = prob.evaluate(cands, torch.arange(cands.shape[0]), val_noise).double()
    j = int(torch.argmin(val))
    chosen = cands[j].clone()
    result = {
        "trainer_version": TRAINER_VERSION,
        "config": cfg.as_dict(),
        "particle": chosen,
        "chosen": "best-ever" if j == 0 else f"final-top-{j - 1}",
        "fitness_validation": float(val[j]),
        "fitness_best_ever_train": swarm.best_f,
        "stats": stats,
        "writer": prob.writer.as_metadata(),
        "pen": {"contact_z": prob.writer.pen.contact_z, "width_at_contact_px": prob.writer.pen.width_at_contact_px,
                "width_at_zero_px": prob.writer.pen.width_at_zero_px},
        "generations_done": swarm.generation,
        "elapsed_s": elapsed_s,
        "kernels": "native" if native.available() else "torch",
    }
    ckpt.atomic_torch_save(result, rd / "result.pt")
    summary = {k: v for k, v in result.items() if k not in ("particle", "stats")}
    ckpt.atomic_write_text(rd / "history.json", json.dumps({"summary": summary, **history}))
    if not plots:
        return summary
    try:
        from .plots import plot_fitness_curve, plot_writing_process

        plot_fitness_curve(history, rd / "fitness_curve.png", title=f"digit {cfg.digit}")
        plot_writing_process(prob, chosen, rd / "writing_process.png")
    except ImportError:  # matplotlib is optional for training itself
        pass
    return summary
