"""de Jong's MNIST digits stroke-sequence data (numpy-encoded, leading padding), aligned with MNIST.

``test-padded-leading.npy`` is float64 [10000, 117, 4]: rows of (dx, dy, eos, eod), padded at the
front with all-zero rows. The first real row is the start point relative to (0, 0); each later row
is a move; ``0 0 1 0`` ends a stroke (the next row is the air jump to the next stroke's start), the
last row is ``0 0 1 1``. Cumulative sums of (dx, dy) are (column, row) pixel indices of MNIST image
n of the same split. Traced by thinning + an algorithm, not by people.
"""

from __future__ import annotations

import io
import os
import tarfile
from functools import lru_cache
from pathlib import Path

import numpy as np

from .manifest import known
from .mnist import sha256_of
from .paths import DataCorruptError, DataMissingError, resolve_data_dir

HOW_TO_GET_STROKES = ("run `cal-train data fetch` (the train split: `--full`); it downloads numpy-encoded/"
                      "<split>-padded-leading.tar.gz and <split>-labels.tar.gz of github.com/edwin-de-jong/"
                      "mnist-digits-stroke-sequence-data (PR #1, commit 7724f8e); see docs/data.md")
SEQ_LEN = 117


def _read_npy_from_tar(path: Path, member: str) -> np.ndarray:
    if not path.is_file():
        raise DataMissingError(f"missing stroke-sequence file {path}; {HOW_TO_GET_STROKES}")
    entry = known(f"mnist-stroke-sequences/{path.name}")
    if entry is not None and sha256_of(path) != entry.sha256:
        raise DataCorruptError(f"stroke-sequence file {path} is corrupt (sha256 mismatch); re-obtain it: "
                               f"{HOW_TO_GET_STROKES}")
    try:
        with tarfile.open(path, "r:gz") as tf:
            f = tf.extractfile(member)
            if f is None:
                raise KeyError(member)
            return np.load(io.BytesIO(f.read()), allow_pickle=False)
    except (tarfile.TarError, KeyError, EOFError, OSError, ValueError) as e:
        raise DataCorruptError(f"stroke-sequence file {path}: cannot read {member} ({e}); re-obtain it: "
                               f"{HOW_TO_GET_STROKES}") from e


@lru_cache(maxsize=2)
def _load_cached(root: str, split: str) -> tuple[np.ndarray, np.ndarray]:
    base = Path(root) / "mnist-stroke-sequences"
    seqs = _read_npy_from_tar(base / f"{split}-padded-leading.tar.gz", f"{split}-padded-leading.npy")
    labels = _read_npy_from_tar(base / f"{split}-labels.tar.gz", f"{split}-labels.npy")
    if seqs.ndim != 3 or seqs.shape[1:] != (SEQ_LEN, 4) or len(labels) != len(seqs):
        raise DataCorruptError(f"stroke sequences in {base}: shapes {seqs.shape} / {labels.shape}, expected "
                               f"[N,{SEQ_LEN},4] / [N]")
    small = seqs.astype(np.int8)  # all values are small integers; 8x less memory
    if not np.array_equal(small, seqs):
        raise DataCorruptError(f"stroke sequences in {base} hold non-integer values; re-obtain them")
    small.flags.writeable = False
    labels = labels.astype(np.uint8)
    labels.flags.writeable = False
    return small, labels


def load_sequences(split: str = "test", data_dir: str | os.PathLike[str] | None = None
                   ) -> tuple[np.ndarray, np.ndarray]:
    """(sequences int8 [N,117,4] of dx, dy, eos, eod with leading zero padding, labels uint8 [N]).

    ``split`` "test" is aligned with MNIST t10k, "train" with the MNIST train split. Read-only arrays.
    """
    if split not in ("test", "train"):
        raise ValueError(f"split must be 'test' or 'train', got {split!r}")
    return _load_cached(str(resolve_data_dir(data_dir).resolve()), split)


def sequence_to_strokes(seq: np.ndarray) -> list[np.ndarray]:
    """One [117,4] sequence -> its strokes, float64 [n,2] arrays of (x, y) in the paper frame.

    A traced point at pixel (column c, row r) becomes the pixel centre (c + 0.5, r + 0.5).
    """
    seq = np.asarray(seq)
    nonzero = np.flatnonzero(np.any(seq != 0, axis=1))
    if nonzero.size == 0:
        raise ValueError("empty stroke sequence (all rows are padding)")
    rows = seq[nonzero[0]:].astype(np.int64)
    pos = np.cumsum(rows[:, :2], axis=0)
    strokes, current = [], []
    for (x, y), eos in zip(pos, rows[:, 2], strict=True):
        if eos:
            if current:
                strokes.append(np.array(current, np.float64) + 0.5)
            current = []
        else:
            current.append((x, y))
    if current:
        strokes.append(np.array(current, np.float64) + 0.5)
    return strokes


def load_strokes(index: int, split: str = "test", data_dir: str | os.PathLike[str] | None = None
                 ) -> list[np.ndarray]:
    """Strokes (paper frame) of the traced path of MNIST image ``index`` of the split ("test" = t10k)."""
    seqs, _ = load_sequences(split, data_dir)
    if not 0 <= index < len(seqs):
        raise IndexError(f"index must be in 0..{len(seqs) - 1}, got {index}")
    return sequence_to_strokes(seqs[index])
