"""UCI pen-digits parser on the real training file and on damaged copies."""

from __future__ import annotations

import lzma
from pathlib import Path

import numpy as np
import pytest

from trainer.data.paths import DataCorruptError, DataMissingError
from trainer.data.pendigits import PenSample, find_pendigits, load_pendigits, parse_unipen


def _real_text() -> str:
    with lzma.open(find_pendigits("tra"), "rt", encoding="ascii") as f:
        return f.read()


def test_real_file_counts_match_the_readme() -> None:
    samples = load_pendigits("tra")
    assert len(samples) == 7494
    assert sum(len(s.strokes) for s in samples) == 9433
    assert np.bincount([s.label for s in samples], minlength=10).tolist() == [
        780, 779, 780, 719, 780, 720, 720, 778, 719, 719]
    assert sum(len(s.strokes) > 1 for s in samples) == 1930
    assert sorted({s.writer for s in samples}) == list(range(1, 31))
    assert [s.index for s in samples] == list(range(7494))
    first = samples[0]
    assert isinstance(first, PenSample) and (first.label, first.writer, first.sample_no) == (8, 12, 224)
    assert first.strokes[0].shape[1] == 2 and first.strokes[0].dtype == np.float64
    # First recorded point of the file is "267 333" (tablet y up) -> image y = 500 - 333.
    np.testing.assert_array_equal(first.strokes[0][0], [267.0, 167.0])


def test_y_is_flipped_to_point_down() -> None:
    # People write 1 and 7's stem downwards: in image orientation the last point is lower (larger y).
    ones = [s for s in load_pendigits() if s.label == 1 and len(s.strokes) == 1]
    down = np.mean([s.strokes[0][-1, 1] > s.strokes[0][0, 1] for s in ones])
    assert down > 0.9


def _copy_lines(tmp_path: Path, name: str, lines: list[str]) -> Path:
    p = tmp_path / name
    p.write_text("".join(lines), encoding="ascii")
    return p


def test_truncated_copy_is_reported(tmp_path: Path) -> None:
    lines = _real_text().splitlines(keepends=True)
    cut = next(i for i, line in enumerate(lines) if line.startswith(".PEN_DOWN") and i > 5000) + 3
    bad = _copy_lines(tmp_path, "cut.tra", lines[:cut])
    with pytest.raises(DataCorruptError, match="ends inside a stroke"):
        parse_unipen(bad)
    # Under its real name the checksum catches it first.
    same_name = _copy_lines(tmp_path, "pendigits-orig.tra", lines[:cut])
    with pytest.raises(DataCorruptError, match="sha256 mismatch"):
        parse_unipen(same_name)


def test_garbage_line_names_its_line_number(tmp_path: Path) -> None:
    lines = _real_text().splitlines(keepends=True)[:200]
    lines[10] = " 267  abc\n"
    bad = _copy_lines(tmp_path, "garbage.tra", lines)
    with pytest.raises(DataCorruptError, match="line 11: expected integer"):
        parse_unipen(bad)


def test_missing_file(tmp_path: Path) -> None:
    (tmp_path / "pendigits").mkdir()
    with pytest.raises(DataMissingError, match="pendigits-orig.tra.*UCI"):
        load_pendigits("tra", data_dir=tmp_path)


def test_damaged_xz_is_reported(tmp_path: Path) -> None:
    shipped = find_pendigits("tra").read_bytes()
    (tmp_path / "pendigits").mkdir()
    cut = tmp_path / "pendigits" / "pendigits-orig.tra.xz"
    cut.write_bytes(shipped[: len(shipped) // 2])
    with pytest.raises(DataCorruptError, match="sha256 mismatch"):  # under its real name the checksum catches it
        load_pendigits("tra", data_dir=tmp_path)
    other = tmp_path / "copy.tra.xz"
    other.write_bytes(shipped[: len(shipped) // 2])
    with pytest.raises(DataCorruptError, match="not a complete xz stream"):
        parse_unipen(other)


def test_the_test_writers_are_refused() -> None:
    with pytest.raises(ValueError, match="split must be 'tra'"):
        load_pendigits("tes")
