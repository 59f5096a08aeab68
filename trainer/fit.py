"""`cal-train fit`: VAE pretraining, then CSO over the GRU generator's weights for one digit.

Run directory (``<out>/digit_D/``): ``checkpoint.pt`` (atomic, every ``checkpoint_every``
generations and at the end), ``result.pt`` (the chosen particle + everything export needs),
``history.json``, ``fitness_curve.png`` (Fig. 11), ``writing_process.png`` (Fig. 9/10).

Fair comparison under the stochastic fitness: every evaluation in generation t uses the same noise
round (h0 draws, point draws, shape-target images, randomisation; ``draws`` of each), drawn from (seed, t), and a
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

from runtime.curve import Curve, CurveError
from runtime.digits import K_PER_DIGIT, K_RANGE, T_SCALE

from . import checkpoint as ckpt
from . import native
from .cso import CSO, SwarmState, stream_generator
from .fitness import FitnessConfig, fitness
from .gru import LAYOUT, PARAM_COUNT
from .rollout import Noise, Rollout, make_noise, rollout
from .vae import VAEConfig, train_vae
from .writer import Randomisation, WriterConfig

TRAINER_VERSION = "1"
VALIDATION_STREAM = 1_000_003


INITS = ("uniform", "labels")


class FitError(Exception):
    """A bad training setting or input; the message says what to change."""


@dataclass(frozen=True)
class TrainConfig:
    """One training run of one digit. A recipe (trainer/recipe.py, trainer/recipes/*.toml) sets these
    by name; the defaults are the paper's setting. docs/training.md explains the choices."""

    digit: int  # 0..9; chosen by the caller, never by a recipe
    particles: int = 300  # CSO swarm size N (paper: 300)
    generations: int = 2400  # CSO generations g (paper: 2400)
    phi: float = 0.25  # CSO attraction to the swarm mean (paper: 0.25)
    seed: int = 0  # seeds the VAE, the swarm and every noise round
    draws: int = 8  # noise draws per evaluation (common to all particles of a generation)
    bound: float = 0.5  # positions of the GRU weights in [-bound, bound]
    bound_fc: float = 0.5  # ... and of the output layer
    reevaluate: str = "losers"  # who is evaluated each generation: "losers" (the CSO's rule) or "all"
    n_train: int = 200  # training images of the digit (shape targets and VAE data; paper: 200)
    data_seed: int = 0  # which n_train images (trainer.data.mnist.training_split)
    label_seed: int = 0  # seed of the five label sequences (trainer.data.labels.load_labels)
    validation_draws: int = 64  # fresh noise draws that choose the final particle
    checkpoint_every: int = 200  # generations between checkpoints; does not change the result
    threads: int = 1  # CPU threads of the kernels and the update pipeline; does not change the result
    progress: bool = True  # a progress bar; does not change the result
    preset: str = "paper"  # the scale's name, recorded: "paper", or "quick" (quick() sets it)
    fitness: FitnessConfig = field(default_factory=FitnessConfig)  # trainer/fitness.py
    vae: VAEConfig = field(default_factory=VAEConfig)  # trainer/vae.py
    randomisation: Randomisation = field(default_factory=Randomisation)  # trainer/writer.py
    supersample: int = 2  # simulated-writer sub-pixels per pixel side
    # The pen's path through the points (runtime/curve.py): "polyline" (the paper) or "catmull-rom"
    curve: str = "polyline"
    curve_samples: int = 4  # straight sub-chords per curved segment
    # > 0: the runtime draws a per-sample style from the training images' (runtime/style.py), spread times this
    style_scale: float = 0.0
    # Where the swarm starts: "uniform" in the bounds (the paper), or "labels": seed particle = the GRU
    # behaviour-cloned to the five labels (trainer/seed_labels.py), init_fraction of the swarm within
    # +-init_spread of it, the rest uniform
    init: str = "uniform"
    init_spread: float = 0.05
    init_fraction: float = 1.0
    points: int = 0  # trajectory points k; 0 = the paper's k for the digit (runtime.digits.K_PER_DIGIT)
    # Several writers per digit (trainer/data/styles.py, trainer/mixture.py): mixture = one GRU per writing
    # style of the pen-digits writers, each on its style's labels and nearest training images, shipped as one
    # model that picks a style per sample by its share; cluster = C trains style C alone (-1: all writers)
    mixture: bool = False
    cluster: int = -1
    styles: int = 0  # how many styles: 0 = the silhouette rule's choice (trainer/data/styles.py), K > 0 forces K

    def __post_init__(self) -> None:
        if self.digit not in range(10):
            raise FitError(f"digit must be 0..9, got {self.digit}")
        for name in ("seed", "data_seed", "label_seed"):  # numpy refuses others deep inside, without the key
            if not 0 <= getattr(self, name) < 2**32:
                raise FitError(f"{name} must be 0..{2**32 - 1}, got {getattr(self, name)}")
        self._at_least(("particles", 2), ("generations", 0))
        if not (math.isfinite(self.phi) and self.phi >= 0):
            raise FitError(f"phi must be a finite number >= 0, got {self.phi}")
        if self.draws < 1 or self.validation_draws < 1:
            raise FitError(f"draws and validation_draws must be >= 1, got {self.draws} and {self.validation_draws}")
        if not (self.bound > 0 and self.bound_fc > 0):
            raise FitError(f"bound and bound_fc must be > 0, got {self.bound} and {self.bound_fc}")
        self._at_least(("checkpoint_every", 1), ("threads", 1), ("supersample", 1), ("n_train", 2))
        if self.init not in INITS or not 0 < self.init_fraction <= 1 or self.init_spread < 0:
            raise FitError(f"init must be one of {', '.join(INITS)}, init_fraction in (0, 1], init_spread >= 0")
        self._check_trajectory()

    def _check_trajectory(self) -> None:
        """The written trajectory's options: its curve, style scale and number of points."""
        try:
            Curve(self.curve, self.curve_samples)
        except CurveError as e:
            raise FitError(str(e)) from None
        if not (math.isfinite(self.style_scale) and self.style_scale >= 0):
            raise FitError(f"style_scale must be a finite number >= 0 (0 = no style), got {self.style_scale}")
        if self.cluster < -1 or (self.mixture and self.cluster != -1):
            raise FitError(f"cluster must be -1 (all writers) or a style 0, 1, ... (and -1 with mixture = true: the "
                           f"mixture trains every style), got {self.cluster}")
        if not 0 <= self.styles <= 6:
            raise FitError(f"styles must be 0 (the silhouette rule) or 1..6, got {self.styles}")
        if self.points and self.points not in K_RANGE:
            raise FitError(f"points must be 0 (the paper's k) or {K_RANGE.start}..{K_RANGE.stop - 1}, "
                           f"got {self.points}")

    def _at_least(self, *bounds: tuple[str, int]) -> None:
        for name, lo in bounds:
            if getattr(self, name) < lo:
                raise FitError(f"{name} must be >= {lo}, got {getattr(self, name)}")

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

    def noise(self, generation: int, stream: int = 2, draws: int | None = None) -> Noise:
        g = stream_generator(self.cfg.seed, generation, stream)
        return make_noise(g, draws or self.cfg.draws, self.cfg.k, self.targets.shape[0], self.writer)

    def record(self, particle: torch.Tensor, rows: int = 3) -> Rollout:
        """``rows`` writings of one particle with every step's canvas (noise stream 7, for the figures)."""
        return rollout(particle[None].contiguous(), None, self.noise(0, stream=7, draws=rows), self.h0_mean,
                       self.h0_std, self.point_std, self.T, self.cfg.k, self.writer, record=True)

    def evaluate(self, X: torch.Tensor, idx: torch.Tensor, noise: Noise) -> torch.Tensor:
        """Mean fitness over the noise draws of particles X[idx]: [len(idx)]."""
        ro = rollout(X, idx, noise, self.h0_mean, self.h0_std, self.point_std, self.T, self.cfg.k, self.writer,
                     threads=self.cfg.threads)
        if self.cfg.fitness.shape_target == "sample":
            target = self.targets[noise.target_idx][None]  # [1, R, 784]: draw r's target, shared by all particles
        elif self.cfg.fitness.shape_target == "nearest":
            target = self.targets  # [T, 784]: the best matches among all training images
        else:
            target = self.mean_target[None, None]
        return fitness(ro.image, target, ro.traj, self.labels, self.cfg.fitness).mean(-1)


def load_inputs(cfg: TrainConfig, data_dir: str | None) -> tuple[np.ndarray, np.ndarray]:
    """(training images [n, 28, 28], labels [5, k, 3]) from the data layer."""
    from trainer.data.labels import load_labels
    from trainer.data.mnist import training_split

    if cfg.cluster >= 0:  # one writing style: its nearest training images and its own labels
        from trainer.data.styles import style_inputs

        mine, labels, _ = style_inputs(cfg.digit, cfg.cluster, cfg.k, cfg.n_train, cfg.data_seed, cfg.label_seed,
                                       data_dir, cfg.styles)
        return mine, labels
    train, _ = training_split(cfg.digit, n=cfg.n_train, seed=cfg.data_seed, data_dir=data_dir)
    labels = load_labels(cfg.digit, k=cfg.k, data_dir=data_dir, seed=cfg.label_seed)
    return train, labels


def vae_images(cfg: TrainConfig, train: np.ndarray, data_dir: str | None) -> np.ndarray:
    """The VAE learns the digit's noise statistics from all its training images, also for one style, so the
    styles of a mixture share h0 and point_std (one model, one sampling; trainer/mixture.py)."""
    if cfg.cluster < 0:
        return train
    from trainer.data.mnist import training_split

    return training_split(cfg.digit, n=cfg.n_train, seed=cfg.data_seed, data_dir=data_dir)[0]


def make_problem(cfg: TrainConfig, train: np.ndarray, labels: np.ndarray, stats: dict) -> Problem:
    lab = torch.as_tensor(np.asarray(labels, np.float32))
    if tuple(lab.shape[1:]) != (cfg.k, 3):
        raise FitError(f"labels of digit {cfg.digit} have shape {tuple(lab.shape)}, expected [5, {cfg.k}, 3]")
    tr = torch.as_tensor(np.asarray(train, np.float32)).reshape(len(train), -1)
    writer = WriterConfig(supersample=cfg.supersample, randomisation=cfg.randomisation,
                          curve=Curve(cfg.curve, cfg.curve_samples))
    return Problem(cfg=cfg, writer=writer,
                   targets=tr, mean_target=tr.mean(0), labels=lab,
                   h0_mean=torch.tensor(stats["h0_mean"]), h0_std=torch.tensor(stats["h0_std"]),
                   point_std=torch.tensor(stats["point_std"]), T=torch.tensor(T_SCALE))


def style_of(prob: Problem, scale: float) -> dict:
    """The per-sample style distribution the runtime draws from: measured on the training images."""
    from runtime.style import measure

    return measure(prob.targets.reshape(-1, 28, 28).numpy(), scale).as_metadata()


def run_dir(out: Path, digit: int) -> Path:
    return Path(out) / f"digit_{digit}"


def _start(cfg: TrainConfig, train: np.ndarray) -> tuple[dict, dict, None, float]:
    """A new run: the VAE's noise statistics, an empty history, no swarm yet."""
    _, vs = train_vae(train, cfg.vae, seed=cfg.seed)
    return vs.as_dict(), {"best": [], "mean": [], "generation": []}, None, 0.0


def _resume(cp_path: Path, config: dict) -> tuple[dict, dict, SwarmState, float]:
    """A resumed run: statistics, history, swarm and elapsed time from its checkpoint."""
    try:
        saved = ckpt.load(cp_path, config, TRAINER_VERSION)
    except ckpt.CheckpointError as e:
        raise FitError(str(e)) from None
    return saved["stats"], saved["history"], SwarmState.from_dict(saved["swarm"]), saved.get("elapsed_s", 0.0)


def _first_swarm(cfg: TrainConfig, prob, cso: CSO) -> SwarmState:
    """Generation 0: seeded from the labels (init="labels") or CSO's uniform draw."""
    if cfg.init == "labels":
        from .seed_labels import fit_seed, seeded_init

        seed_x = fit_seed(prob.labels, prob.h0_mean, prob.h0_std, prob.T, prob.writer, cso.lo, cso.hi, cfg.seed)
        return seeded_init(cso, seed_x, cfg.init_spread, cfg.init_fraction)
    return cso.init()


def fit(cfg: TrainConfig, out: Path, resume: bool = False, data_dir: str | None = None,
        inputs: tuple[np.ndarray, np.ndarray] | None = None, plots: bool = True,
        on_generation: Callable[[int, float], None] | None = None) -> dict:
    """Train one digit into ``out/digit_D``; returns the result summary.

    ``inputs`` (train images, labels) bypasses the data layer; ``plots=False`` skips the two figures;
    ``on_generation(generation, best_f)`` is called after every generation (a sweep's progress view).
    """
    if cfg.mixture:  # one fit per writing style (trainer/mixture.py)
        from .mixture import fit_mixture

        return fit_mixture(cfg, out, resume, _fit_one, FitError, data_dir, plots, on_generation)
    return _fit_one(cfg, out, resume, data_dir, inputs, plots, on_generation)


def _fit_one(cfg: TrainConfig, out: Path, resume: bool = False, data_dir: str | None = None,
             inputs: tuple[np.ndarray, np.ndarray] | None = None, plots: bool = True,
             on_generation: Callable[[int, float], None] | None = None) -> dict:
    """fit() of one GRU (the whole design unless ``cfg.mixture``)."""
    torch.set_num_threads(1)  # torch ops here are small; `threads` drives the kernels and the update pipeline
    rd = run_dir(out, cfg.digit)
    cp_path = rd / "checkpoint.pt"
    config = cfg.as_dict()
    if not resume and cp_path.exists():
        raise FitError(f"{rd} already holds a run; pass --resume to continue it or choose another --out")
    for stale in rd.glob("*.tmp"):  # left by a kill -9 during an atomic write; never read
        stale.unlink(missing_ok=True)
    train, labels, vae_data = _inputs(cfg, inputs, data_dir)
    t_start = time.perf_counter()
    stats, history, swarm, elapsed0 = _resume(cp_path, config) if resume else _start(cfg, vae_data)
    prob = make_problem(cfg, train, labels, stats)
    cso = CSO(*bounds(cfg), particles=cfg.particles, phi=cfg.phi, seed=cfg.seed,
              evaluate=lambda X, idx, t: prob.evaluate(X, idx, prob.noise(t)), reevaluate=cfg.reevaluate,
              threads=cfg.threads)
    if swarm is None:
        swarm = _first_swarm(cfg, prob, cso)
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
            _show(bar, swarm, history)
            if swarm.generation % cfg.checkpoint_every == 0:
                save_checkpoint()
    finally:
        stop.restore()
        if bar is not None:
            bar.close()
    save_checkpoint()
    cso.close()
    return finish(cfg, prob, swarm, stats, history, rd, elapsed0 + time.perf_counter() - t_start, plots)


def _inputs(cfg: TrainConfig, inputs: tuple[np.ndarray, np.ndarray] | None,
            data_dir: str | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(shape targets, labels, the VAE's images): given ``inputs`` serve as all three, else the data layer's."""
    if inputs is not None:
        return inputs[0], inputs[1], inputs[0]
    train, labels = load_inputs(cfg, data_dir)
    return train, labels, vae_images(cfg, train, data_dir)


def _show(bar, swarm: SwarmState, history: dict) -> None:
    if bar is not None:
        bar.update(1)
        bar.set_postfix(best=f"{swarm.best_f:.4f}", mean=f"{history['mean'][-1]:.4f}", refresh=False)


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
        "style": style_of(prob, cfg.style_scale) if cfg.style_scale > 0 else None,
    }
    ckpt.atomic_torch_save(result, rd / "result.pt")
    summary = {k: v for k, v in result.items() if k not in ("particle", "stats")}
    ckpt.atomic_write_text(rd / "history.json", json.dumps({"summary": summary, **history}))
    if not plots:
        return summary
    try:
        from .plots import plot_fitness_curve, plot_writing_process

        plot_fitness_curve(history, rd / "fitness_curve.png", title=f"digit {cfg.digit}")
        plot_writing_process(prob.record(chosen), rd / "writing_process.png")
    except ImportError:  # matplotlib is optional for training itself
        pass
    return summary
