"""UCI pen-digits (id 81) original trajectories, UNIPEN 1.0 text (pendigits-orig.tra, shipped as .tra.xz).

Each sample is ``.SEGMENT DIGIT <range> ? "<label>"``, ``.COMMENT <label> <writer> <sample-no>``, then
strokes ``.PEN_DOWN``, ``x y`` lines, ``.PEN_UP`` (+ ``.DT 100``). Tablet y points up; we flip it so
strokes are in image orientation (x right, y down), still in tablet units.
"""

from __future__ import annotations

import lzma
import os
from collections.abc import Iterator
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np

from .manifest import known
from .mnist import sha256_of
from .paths import DataCorruptError, DataMissingError, resolve_data_dir

TABLET_SIZE = 500  # raw coordinates lie inside a 500x500 box; y_image = TABLET_SIZE - y_tablet
HOW_TO_GET_PENDIGITS = ("a checkout carries data/pendigits/pendigits-orig.tra.xz; otherwise obtain "
                        "pendigits-orig.tra.Z from the UCI ML Repository (dataset id 81, 'Pen-Based Recognition of "
                        "Handwritten Digits') and decompress it with gzip -d into <data-dir>/pendigits/; "
                        "see docs/data.md")


@dataclass(frozen=True)
class PenSample:
    """One handwritten digit: label 0..9, writer id (local to the file), position in the file, strokes.

    ``strokes`` are float64 [n,2] arrays of (x, y) tablet units in image orientation (y down),
    one per pen-down; between strokes the pen is lifted.
    """

    label: int
    writer: int
    index: int
    strokes: list[np.ndarray] = field(repr=False)
    sample_no: int = -1  # the writer-local sample number from the .COMMENT line

    @property
    def n_points(self) -> int:
        return sum(len(s) for s in self.strokes)


def _bad(path: Path, lineno: int, what: str) -> DataCorruptError:
    return DataCorruptError(f"pen-digits file {path} line {lineno}: {what}; re-obtain it: {HOW_TO_GET_PENDIGITS}")


def _coords(path: Path, first_lineno: int, lines: list[str]) -> np.ndarray:
    """'x y' lines -> float64 [n,2] in image orientation; names the first bad line on error."""
    try:
        a = np.array(" ".join(lines).split(), dtype=np.int64)
        ok = a.size == 2 * len(lines)
    except ValueError:
        ok = False
    if not ok:
        for off, line in enumerate(lines):
            parts = line.split()
            if len(parts) != 2 or not all(p.lstrip("-").isdigit() for p in parts):
                raise _bad(path, first_lineno + off, f"expected integer 'x y', got {line!r}")
    a = a.reshape(-1, 2).astype(np.float64)
    a[:, 1] = TABLET_SIZE - a[:, 1]
    return a


class _Reader:
    """The UNIPEN state machine: one method per keyword (the table below), coordinates collected per stroke."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.samples: list[PenSample] = []
        self.label = self.writer = self.sample_no = -1
        self.strokes: list[np.ndarray] | None = None  # of the open sample
        self.pts: list[str] | None = None  # lines of the open stroke

    def close_sample(self, lineno: int) -> None:
        if self.strokes is None:
            return
        if not self.strokes:
            raise _bad(self.path, lineno, f"sample {len(self.samples)} has no strokes")
        self.samples.append(PenSample(self.label, self.writer, len(self.samples), self.strokes, self.sample_no))

    def segment(self, line: str, lineno: int) -> None:
        if self.pts is not None:
            raise _bad(self.path, lineno, ".SEGMENT inside an open stroke (missing .PEN_UP)")
        self.close_sample(lineno)
        try:
            self.label = int(line.rsplit('"', 2)[-2])
        except (IndexError, ValueError):
            raise _bad(self.path, lineno, f"cannot read the label of {line!r}") from None
        self.strokes, self.writer, self.sample_no = [], -1, -1

    def comment(self, line: str, lineno: int) -> None:
        parts = line.split()
        if self.strokes is None or len(parts) != 4:
            raise _bad(self.path, lineno, f"unexpected {line!r}")
        if int(parts[1]) != self.label:
            raise _bad(self.path, lineno, f"comment label {parts[1]} differs from the segment label {self.label}")
        self.writer, self.sample_no = int(parts[2]), int(parts[3])

    def pen_down(self, line: str, lineno: int) -> None:
        if self.strokes is None or self.pts is not None:
            raise _bad(self.path, lineno, ".PEN_DOWN outside a sample or inside a stroke")
        self.pts = []

    def pen_up(self, line: str, lineno: int) -> None:
        if self.pts is None or self.strokes is None:
            raise _bad(self.path, lineno, ".PEN_UP without .PEN_DOWN")
        if not self.pts:
            raise _bad(self.path, lineno, "empty stroke")
        self.strokes.append(_coords(self.path, lineno - len(self.pts), self.pts))
        self.pts = None

    def ignore(self, line: str, lineno: int) -> None:
        pass


_KEYWORDS = {".SEGMENT": _Reader.segment, ".COMMENT": _Reader.comment, ".PEN_DOWN": _Reader.pen_down,
             ".PEN_UP": _Reader.pen_up, ".DT": _Reader.ignore, ".INCLUDE": _Reader.ignore,
             ".LEXICON": _Reader.ignore, ".HIERARCHY": _Reader.ignore}


def _parse(path: Path, lines: Iterator[str]) -> list[PenSample]:
    r = _Reader(path)
    lineno = 0
    for lineno, raw in enumerate(lines, 1):
        line = raw.strip()
        if not line:
            continue
        if line[0] != ".":
            if r.pts is None:
                raise _bad(path, lineno, "coordinates outside .PEN_DOWN/.PEN_UP")
            r.pts.append(line)  # converted in one go at .PEN_UP (much faster than per line)
            continue
        key = line.split(None, 1)[0]
        step = _KEYWORDS.get(key)
        if step is None:
            raise _bad(path, lineno, f"unknown keyword {key}")
        step(r, line, lineno)
    if r.pts is not None:
        raise _bad(path, lineno, "file ends inside a stroke (truncated?)")
    r.close_sample(lineno)
    return r.samples


def parse_unipen(path: str | os.PathLike[str], check: bool = True) -> list[PenSample]:
    """Parse a pen-digits UNIPEN file (plain or ``.xz``). With ``check``, a known file's sha256 is verified first."""
    path = Path(path)
    if not path.is_file():
        raise DataMissingError(f"missing pen-digits file {path}; {HOW_TO_GET_PENDIGITS}")
    entry = known(f"pendigits/{path.name}")
    if check and entry is not None and sha256_of(path) != entry.sha256:
        raise DataCorruptError(f"pen-digits file {path} is corrupt (sha256 mismatch); re-obtain it: "
                               f"{HOW_TO_GET_PENDIGITS}")
    try:
        # the xz form is read as a stream: the decompressed text never touches the disk
        with (lzma.open(path, "rt", encoding="ascii") if path.suffix == ".xz" else
              open(path, encoding="ascii")) as f:
            samples = _parse(path, f)
    except UnicodeDecodeError as e:
        raise DataCorruptError(f"pen-digits file {path} is not ASCII text ({e}); re-obtain it: "
                               f"{HOW_TO_GET_PENDIGITS}") from e
    except (lzma.LZMAError, EOFError) as e:
        raise DataCorruptError(f"pen-digits file {path} is not a complete xz stream ({e}); re-obtain it: "
                               f"{HOW_TO_GET_PENDIGITS}") from e
    if not samples:
        raise DataCorruptError(f"pen-digits file {path} holds no samples; re-obtain it: {HOW_TO_GET_PENDIGITS}")
    return samples


@lru_cache(maxsize=2)
def _load_cached(path: str, mtime_ns: int) -> tuple[PenSample, ...]:
    return tuple(parse_unipen(path))


def load_pendigits(split: str = "tra", data_dir: str | os.PathLike[str] | None = None) -> list[PenSample]:
    """All samples of ``pendigits-orig.<split>`` (only "tra", the 30 training writers, is shipped)."""
    p = find_pendigits(split, data_dir)
    return list(_load_cached(str(p.resolve()), p.stat().st_mtime_ns))


def find_pendigits(split: str = "tra", data_dir: str | os.PathLike[str] | None = None) -> Path:
    """``<data-dir>/pendigits/pendigits-orig.<split>.xz`` (as shipped) or the plain file; DataMissingError."""
    if split != "tra":  # the test writers (.tes) are kept out of the project for an independent check
        raise ValueError(f"split must be 'tra' (the 30 training writers), got {split!r}; the test writers are not "
                         "read by the project (parse_unipen reads any UNIPEN file)")
    root = resolve_data_dir(data_dir) / "pendigits"
    for p in (root / f"pendigits-orig.{split}.xz", root / f"pendigits-orig.{split}"):
        if p.is_file():
            return p
    raise DataMissingError(f"missing pen-digits file {root / f'pendigits-orig.{split}.xz'}; {HOW_TO_GET_PENDIGITS}")
