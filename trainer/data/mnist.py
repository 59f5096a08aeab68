"""MNIST idx files: reading (gzip or raw), sha256 verification, and the paper's 200-per-digit split.

The repository ships the 10k test split (data/mnist/); the train images are fetched on request
(`cal-train data fetch --full`). The paper's training set is drawn from t10k: 200 images per digit,
seeded; the rest of that digit is held out for evaluation.
"""

from __future__ import annotations

import gzip
import hashlib
import os
import zlib
from functools import lru_cache
from pathlib import Path

import numpy as np

from .manifest import known
from .paths import DataCorruptError, DataMissingError, resolve_data_dir

HOW_TO_GET_MNIST = ("run `cal-train data fetch --full` (it downloads the original MNIST distribution, LeCun, Cortes, "
                    "Burges, from the CVDF mirror into <data-dir>/mnist/); see docs/data.md")


IMAGE_MAGIC = 2051
LABEL_MAGIC = 2049


def sha256_of(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def find_idx(name: str, data_dir: str | os.PathLike[str] | None = None) -> Path:
    """``<data-dir>/mnist/<name>.gz`` or the raw ``<name>``; DataMissingError if neither exists."""
    root = resolve_data_dir(data_dir) / "mnist"
    for p in (root / f"{name}.gz", root / name):
        if p.is_file():
            return p
    raise DataMissingError(f"missing MNIST file {root / (name + '.gz')}; {HOW_TO_GET_MNIST}")


def verify(path: Path, name: str) -> None:
    """Check size and sha256 of a known MNIST file (gzip or raw); DataCorruptError on mismatch."""
    entry = known(f"mnist/{name}.gz" if path.suffix == ".gz" else f"mnist/{name}")
    if entry is None:
        return
    size = path.stat().st_size
    if size < entry.size:
        raise DataCorruptError(f"MNIST file {path} is truncated ({size} of {entry.size} bytes); "
                               f"re-download it: {HOW_TO_GET_MNIST}")
    got = sha256_of(path)
    if got != entry.sha256:
        raise DataCorruptError(f"MNIST file {path} is corrupt (sha256 {got[:12]}..., expected {entry.sha256[:12]}...); "
                               f"re-download it: {HOW_TO_GET_MNIST}")


def _read_bytes(path: Path) -> bytes:
    if path.suffix != ".gz":
        return path.read_bytes()
    try:
        with gzip.open(path, "rb") as f:
            return f.read()
    except EOFError as e:
        raise DataCorruptError(f"MNIST file {path} is truncated (gzip stream ends early); "
                               f"re-download it: {HOW_TO_GET_MNIST}") from e
    except (gzip.BadGzipFile, zlib.error, OSError) as e:
        raise DataCorruptError(f"MNIST file {path} is not a valid gzip file ({e}); "
                               f"re-download it: {HOW_TO_GET_MNIST}") from e


def parse_idx(data: bytes, where: str = "<bytes>") -> np.ndarray:
    """Decode idx1 (labels) or idx3 (images) bytes to a uint8 array; DataCorruptError on a bad header/size."""
    if len(data) < 8:
        raise DataCorruptError(f"MNIST file {where} is truncated ({len(data)} bytes, no idx header)")
    magic = int.from_bytes(data[0:4], "big")
    count = int.from_bytes(data[4:8], "big")
    if magic == LABEL_MAGIC:
        header, shape = 8, (count,)
    elif magic == IMAGE_MAGIC:
        if len(data) < 16:
            raise DataCorruptError(f"MNIST file {where} is truncated ({len(data)} bytes, no idx3 header)")
        rows, cols = int.from_bytes(data[8:12], "big"), int.from_bytes(data[12:16], "big")
        header, shape = 16, (count, rows, cols)
    else:
        raise DataCorruptError(f"MNIST file {where} has magic number {magic}, expected {IMAGE_MAGIC} (images) or "
                               f"{LABEL_MAGIC} (labels); it is not an idx file")
    need = header + int(np.prod(shape))
    if len(data) != need:
        kind = "truncated" if len(data) < need else "too long"
        raise DataCorruptError(f"MNIST file {where} is {kind}: header says {shape}, "
                               f"needs {need} bytes, has {len(data)}")
    return np.frombuffer(data, np.uint8, offset=header).reshape(shape)


def read_idx(path: str | os.PathLike[str], name: str | None = None, check: bool = True) -> np.ndarray:
    """Read one idx file (gzip or raw). With ``check`` and a known ``name`` the checksum is verified first."""
    path = Path(path)
    if not path.is_file():
        raise DataMissingError(f"missing MNIST file {path}; {HOW_TO_GET_MNIST}")
    if name is None:
        name = path.name.removesuffix(".gz")
    if check:
        verify(path, name)
    return parse_idx(_read_bytes(path), str(path))


@lru_cache(maxsize=8)
def _load_cached(path: str, mtime_ns: int, size: int, name: str) -> np.ndarray:
    arr = read_idx(path, name)
    arr.flags.writeable = False
    return arr


def _load(name: str, data_dir: str | os.PathLike[str] | None) -> np.ndarray:
    p = find_idx(name, data_dir)
    st = p.stat()
    return _load_cached(str(p.resolve()), st.st_mtime_ns, st.st_size, name)


def load_images(split: str = "t10k", data_dir: str | os.PathLike[str] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """MNIST images uint8 [N,28,28] (0 background, 255 ink) and labels uint8 [N] of ``split``.

    ``split`` is "t10k" or "train"; the train images are not shipped, so "train" raises
    DataMissingError until `cal-train data fetch --full` has fetched them. Returned arrays are fresh
    copies (safe to modify).
    """
    if split not in ("t10k", "train"):
        raise ValueError(f"split must be 't10k' or 'train', got {split!r}")
    images = _load(f"{split}-images-idx3-ubyte", data_dir)
    labels = _load(f"{split}-labels-idx1-ubyte", data_dir)
    if images.ndim != 3 or images.shape[0] != labels.shape[0]:
        raise DataCorruptError(f"MNIST {split}: {images.shape[0]} images but {labels.shape[0]} labels")
    return images.copy(), labels.copy()


def _check_digit(digit: int) -> int:
    if not isinstance(digit, int | np.integer) or not 0 <= int(digit) <= 9:
        raise ValueError(f"digit must be an integer 0..9, got {digit!r}")
    return int(digit)


def training_split_indices(digit: int, n: int = 200, seed: int = 0,
                           data_dir: str | os.PathLike[str] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Indices into t10k of the paper's training set for ``digit`` (n, seeded) and of the held-out rest.

    The draw depends only on (seed, digit), so each digit's split is stable whatever else is drawn.
    The indices also address the de Jong stroke sequences, which are aligned with t10k.
    """
    digit = _check_digit(digit)
    labels = _load("t10k-labels-idx1-ubyte", data_dir)
    idx = np.flatnonzero(labels == digit)
    if not 0 < n < idx.size:
        raise ValueError(f"n must be in 1..{idx.size - 1} for digit {digit} ({idx.size} images in t10k), got {n}")
    perm = np.random.default_rng([int(seed), digit]).permutation(idx.size)
    return np.sort(idx[perm[:n]]), np.sort(idx[perm[n:]])


def training_split(digit: int, n: int = 200, seed: int = 0,
                   data_dir: str | os.PathLike[str] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The paper's training images for ``digit``: (train float32 [n,28,28], heldout float32 [m,28,28]) in 0..1."""
    tr, ho = training_split_indices(digit, n, seed, data_dir)
    images = _load("t10k-images-idx3-ubyte", data_dir)
    scale = np.float32(1.0 / 255.0)
    return images[tr].astype(np.float32) * scale, images[ho].astype(np.float32) * scale


def mean_image(digit: int, data_dir: str | os.PathLike[str] | None = None) -> np.ndarray:
    """Mean of all t10k images of ``digit``, float32 [28,28] in 0..1."""
    digit = _check_digit(digit)
    images = _load("t10k-images-idx3-ubyte", data_dir)
    labels = _load("t10k-labels-idx1-ubyte", data_dir)
    return (images[labels == digit].astype(np.float32).mean(axis=0) / 255.0).astype(np.float32)
