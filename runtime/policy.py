"""The trained generator as the runtime sees it: one GRU step in ONNX plus its sampling statistics.

Artifact contract (docs/contracts.md, "Model artifact"): `digit_D.onnx` with inputs `image`
[1,784] and `h` [1,28], outputs `mean` [1,3] and `h_out` [1,28], and metadata_props holding
format_version, digit, k, T, h0_mean, h0_std, point_std, pen, ... The runtime samples
h0 = h0_mean + h0_std * N(0, 1) and Q_i = T * clip(N(mean, point_std), 0, 1).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import onnxruntime as ort

from runtime.curve import POLYLINE, Curve, CurveError
from runtime.digits import CANVAS, HIDDEN, K_RANGE, T_SCALE
from runtime.style import StyleDistribution, StyleError

# "1": straight segments, no style. "2" adds `curve` (required) and `style` (optional): runtime/curve.py,
# runtime/style.py. "3" (several writers per digit) adds `mixture` (required: one share per writing style) and
# the graph input `component` (int64 [1], the style of the sample). A runtime refuses versions it does not list.
FORMAT_VERSIONS = ("1", "2", "3")
FORMAT_VERSION = "2"  # what a one-GRU export writes
FORMAT_MIXTURE = "3"  # what a mixture export writes (trainer/export.py)
DEFAULT_MODELS_DIR = Path(__file__).resolve().parent / "models"


class ModelError(ValueError):
    """A model file is missing, unreadable, or does not match the artifact contract."""


@dataclass(frozen=True)
class ModelInfo:
    path: Path
    digit: int
    k: int
    T: tuple[float, float, float]
    h0_mean: np.ndarray
    h0_std: np.ndarray
    point_std: np.ndarray
    pen: dict
    fitness: float | None
    versions: dict
    raw: dict = field(repr=False, default_factory=dict)
    curve: Curve = POLYLINE
    style: StyleDistribution | None = None
    mixture: tuple[float, ...] | None = None  # format 3: the share of each writing style, summing to 1


def model_path(models_dir: str | Path, digit: int) -> Path:
    return Path(models_dir) / f"digit_{digit}.onnx"


def _json(meta: dict, key: str, path: Path):
    if key not in meta:
        raise ModelError(f"{path}: metadata_props has no '{key}'; re-export the model with the current trainer")
    try:
        return json.loads(meta[key])
    except json.JSONDecodeError as e:
        raise ModelError(f"{path}: metadata '{key}' is not JSON ({e}); re-export the model") from None


def _vector(meta: dict, key: str, n: int, path: Path) -> np.ndarray:
    v = np.asarray(_json(meta, key, path), dtype=np.float32)
    if v.shape != (n,) or not np.isfinite(v).all():
        raise ModelError(f"{path}: metadata '{key}' must be {n} finite numbers, got shape {v.shape}")
    return v


def parse_metadata(meta: dict, path: Path, expect_digit: int | None = None) -> ModelInfo:
    """Validate metadata_props against the contract; raise ModelError naming the file and the field."""
    curve, style = _format(meta, path)
    digit, k = _digit_k(meta, path, expect_digit)
    T = _scale(meta, path)
    ps = _vector(meta, "point_std", 3, path)
    h0s = _vector(meta, "h0_std", HIDDEN, path)
    if (ps < 0).any() or (h0s < 0).any():
        raise ModelError(f"{path}: point_std and h0_std must be >= 0")
    if "h0_bank" in meta:  # h0_source="sample": its h0 came from per-image posteriors this runtime does not draw
        raise ModelError(f"{path}: the model carries an h0 bank (trained with h0_source=sample, an option removed "
                         "after git tag ablations-2026-12); run it with that tag's cal-runtime or retrain it")
    fitness = _fitness(meta, path)
    mixture = _shares(_json(meta, "mixture", path), path) if meta.get("format_version") == FORMAT_MIXTURE else None
    return ModelInfo(path=path, digit=digit, k=k, T=T, h0_mean=_vector(meta, "h0_mean", HIDDEN, path), h0_std=h0s,
                     point_std=ps, curve=curve, style=style, mixture=mixture, pen=_object(meta, "pen", path),
                     fitness=fitness, versions=_object(meta, "versions", path), raw=dict(meta))


def _format(meta: dict, path: Path) -> tuple[Curve, StyleDistribution | None]:
    """The format version, and what format 2 adds: the curve and an optional style."""
    fv = meta.get("format_version")
    if fv not in FORMAT_VERSIONS:
        known = " and ".join(map(repr, FORMAT_VERSIONS))
        raise ModelError(f"{path}: model format_version {fv!r}, this runtime reads {known}; "
                         "re-export the model or update cal-runtime")
    if fv == "1":
        return POLYLINE, None
    try:
        curve = Curve.from_metadata(_json(meta, "curve", path))
        style = StyleDistribution.from_metadata(_json(meta, "style", path)) if "style" in meta else None
    except (CurveError, StyleError) as e:
        raise ModelError(f"{path}: {e}; re-export the model with cal-train export --onnx") from None
    return curve, style


def _digit_k(meta: dict, path: Path, expect_digit: int | None) -> tuple[int, int]:
    try:
        digit, k = int(meta["digit"]), int(meta["k"])
    except (KeyError, ValueError):
        raise ModelError(f"{path}: metadata 'digit' and 'k' must be integers") from None
    if expect_digit is not None and digit != expect_digit:
        raise ModelError(f"{path}: file is for digit {expect_digit} but the model says digit {digit}")
    if not 0 <= digit <= 9:
        raise ModelError(f"{path}: metadata digit must be 0..9, got {digit}")
    if k not in K_RANGE:
        raise ModelError(f"{path}: metadata k must be {K_RANGE.start}..{K_RANGE.stop - 1} trajectory points, got {k}; "
                         "re-export the model with cal-train export --onnx")
    return digit, k


def _scale(meta: dict, path: Path) -> tuple[float, ...]:
    raw_T = _json(meta, "T", path)
    if not isinstance(raw_T, list) or len(raw_T) != 3 or not all(_is_number(t) for t in raw_T):
        raise ModelError(f"{path}: metadata 'T' must be a list of 3 numbers, got {meta['T']!r}; re-export the model")
    T = tuple(float(t) for t in raw_T)
    if T != T_SCALE:
        raise ModelError(f"{path}: metadata T={T} differs from the digit spec {T_SCALE}")
    return T


def _fitness(meta: dict, path: Path) -> float | None:
    """The training fitness, if recorded (absent or "" -> None)."""
    fitness = meta.get("fitness")
    if fitness in (None, ""):
        return None
    try:
        value = float(fitness)
    except ValueError:
        value = float("nan")
    if not np.isfinite(value):
        raise ModelError(f"{path}: metadata 'fitness' must be a number, got {meta['fitness']!r}; re-export it")
    return value


def _shares(v, path: Path) -> tuple[float, ...]:
    if not isinstance(v, list) or not v or not all(isinstance(c, dict) and _is_number(c.get("share")) and
                                                   c["share"] > 0 for c in v):
        raise ModelError(f"{path}: metadata 'mixture' must list each writing style with a share > 0; re-export it")
    total = sum(c["share"] for c in v)
    return tuple(c["share"] / total for c in v)


def _is_number(v) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and bool(np.isfinite(v))


def _object(meta: dict, key: str, path: Path) -> dict:
    if key not in meta:
        return {}
    v = _json(meta, key, path)
    if not isinstance(v, dict):
        raise ModelError(f"{path}: metadata '{key}' must be a JSON object, got {meta[key]!r}; re-export the model")
    return v


class Policy:
    """One loaded generator. `step(image, h) -> (mean, h_out)`; sampling is seeded by the caller's rng."""

    def __init__(self, path: str | Path, expect_digit: int | None = None) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            d = f"digit {expect_digit}" if expect_digit is not None else "this model"
            raise ModelError(f"no model for {d}: {self.path} does not exist; pass --models DIR with digit_D.onnx "
                             "files (make models rebuilds them)")
        so = ort.SessionOptions()
        # One thread: a single 28-unit GRU step is latency-bound, and extra threads only contend.
        so.intra_op_num_threads = 1
        so.inter_op_num_threads = 1
        so.log_severity_level = 3
        try:
            self.session = ort.InferenceSession(str(self.path), sess_options=so, providers=["CPUExecutionProvider"])
        except Exception as e:  # onnxruntime raises its own untyped errors for a corrupt file
            raise ModelError(f"{self.path}: onnxruntime cannot load it ({str(e).splitlines()[0]})") from None
        meta = self.session.get_modelmeta().custom_metadata_map
        self.info = parse_metadata(meta, self.path, expect_digit)
        self._check_io()
        self._T = np.asarray(self.info.T, dtype=np.float64)
        self._ps = self.info.point_std.astype(np.float64)
        self._ps_list = self._ps.tolist()
        self._T_list = self._T.tolist()
        self._h0m = self.info.h0_mean
        self._h0s = self.info.h0_std
        self._outputs = ["mean", "h_out"]
        # The step runs through an IO binding with inputs and outputs bound once to buffers of this policy: a run
        # then converts, allocates and looks up nothing (tools/bench_runtime.py prints it beside a plain `run`).
        # A Policy is therefore used by one thread at a time.
        self._image, self._h = np.zeros((1, CANVAS * CANVAS), np.float32), np.zeros((1, HIDDEN), np.float32)
        self._mean, self._h_out = np.empty((1, 3), np.float32), np.empty((1, HIDDEN), np.float32)
        self._binding = self.session.io_binding()
        for name, buf in (("image", self._image), ("h", self._h)):
            self._binding.bind_input(name, "cpu", 0, np.float32, list(buf.shape), buf.ctypes.data)
        self._cum = np.cumsum(self.info.mixture) if self.info.mixture else None
        if self._cum is not None:  # format 3: the sample's writing style is a third input
            self._component = np.zeros(1, np.int64)
            self._binding.bind_input("component", "cpu", 0, np.int64, [1], self._component.ctypes.data)
        for name, buf in (("mean", self._mean), ("h_out", self._h_out)):
            self._binding.bind_output(name, "cpu", 0, np.float32, list(buf.shape), buf.ctypes.data)

    def _check_io(self) -> None:
        """Names, shapes and types of the graph's inputs and outputs against the contract, at load: a wrong
        export must fail here, not at the first step with the pen on the board."""
        ins = {i.name: i for i in self.session.get_inputs()}
        outs = {o.name: o for o in self.session.get_outputs()}
        names = {"image", "h", "component"} if self.info.mixture else {"image", "h"}
        if set(ins) != names or not {"mean", "h_out"} <= set(outs):
            raise ModelError(f"{self.path}: expected inputs {','.join(sorted(names))} and outputs mean,h_out; got "
                             f"inputs {sorted(ins)} outputs {sorted(outs)}")
        if self.info.mixture and ins["component"].type != "tensor(int64)":
            raise ModelError(f"{self.path}: input 'component' must be int64 [1] (the writing style); re-export it")
        want = {"image": CANVAS * CANVAS, "h": HIDDEN, "mean": 3, "h_out": HIDDEN}
        for kind, group in (("input", ins), ("output", outs)):
            for name, arg in group.items():
                if name not in want:
                    continue
                shape = list(arg.shape)
                # the batch axis may be symbolic; the width must be the contract's
                batch_ok = len(shape) == 2 and (shape[0] in (1, None) or isinstance(shape[0], str))
                if not batch_ok or shape[1] != want[name] or arg.type != "tensor(float)":
                    raise ModelError(f"{self.path}: {kind} '{name}' has shape {shape}, expected [1, {want[name]}] of "
                                     f"float (it is {arg.type}); re-export the model with cal-train export --onnx")

    @property
    def digit(self) -> int:
        return self.info.digit

    @property
    def k(self) -> int:
        return self.info.k

    def initial_hidden(self, rng: np.random.Generator):
        """h0 ~ N(h0_mean, h0_std^2); a format-3 model first draws the sample's writing style by the shares and
        returns (style [1] int64, h0): the state step() takes and returns is opaque to the caller."""
        c = None
        if self._cum is not None:
            c = np.array([min(int(np.searchsorted(self._cum, rng.random(), side="right")), len(self._cum) - 1)],
                         np.int64)
        h = self._h0m + self._h0s * rng.standard_normal(HIDDEN).astype(np.float32)
        h = h.astype(np.float32).reshape(1, HIDDEN)
        return h if c is None else (c, h)

    def step(self, image: np.ndarray, h):
        """One GRU step: image 28x28 (or 784) float in [0,1], h [1,28] -> (mean [3] in 0..1, h_out [1,28])
        (format 3: the state is (style, h) in and out)."""
        style = None
        if self._cum is not None:
            style, h = h
            self._component[0] = style[0]
        # (copyto checks the shapes: a wrong size raises ValueError here, as the session would)
        np.copyto(self._image, np.reshape(image, (1, CANVAS * CANVAS)), casting="same_kind")
        np.copyto(self._h, h, casting="same_kind")
        self.session.run_with_iobinding(self._binding)
        # copies: the buffers are overwritten by the next step
        h_out = self._h_out.copy()
        return self._mean[0].copy(), (h_out if style is None else (style, h_out))

    def style_of(self, h) -> int:
        """The writing style of a sample's state (0 for a one-GRU model)."""
        return int(h[0][0]) if self._cum is not None else 0

    def sample_point(self, mean: np.ndarray, rng: np.random.Generator) -> tuple[float, float, float]:
        """Q = T * clip(N(mean, point_std), 0, 1) in paper units (x, y in 0..28, z in 0..5)."""
        n0, n1, n2 = rng.standard_normal(3).tolist()  # three scalars: Python floats beat numpy's per-call overhead
        m0, m1, m2 = mean.tolist()
        (p0, p1, p2), (t0, t1, t2) = self._ps_list, self._T_list
        # clip to [0, 1] written out (as min(max(v, 0), 1) does it: NaN and -0.0 pass through unchanged)
        x, y, z = m0 + p0 * n0, m1 + p1 * n1, m2 + p2 * n2
        x = 0.0 if x < 0.0 else 1.0 if x > 1.0 else x
        y = 0.0 if y < 0.0 else 1.0 if y > 1.0 else y
        z = 0.0 if z < 0.0 else 1.0 if z > 1.0 else z
        return t0 * x, t1 * y, t2 * z


def load_policy(models_dir: str | Path, digit: int) -> Policy:
    return Policy(model_path(models_dir, digit), expect_digit=digit)
