"""MNIST idx reader on the real files and on damaged copies; the paper's 200-per-digit split."""

from __future__ import annotations

import gzip
import shutil
from pathlib import Path

import numpy as np
import pytest

from trainer.data import mnist
from trainer.data.paths import DataCorruptError, DataMissingError, resolve_data_dir

IMAGES = "t10k-images-idx3-ubyte"
LABELS = "t10k-labels-idx1-ubyte"


def _real() -> Path:
    return resolve_data_dir() / "mnist"


def test_real_files_match_published_checksums_and_counts() -> None:
    images, labels = mnist.load_images("t10k")
    assert images.shape == (10000, 28, 28) and images.dtype == np.uint8
    assert labels.shape == (10000,) and labels.dtype == np.uint8
    assert images.max() == 255 and images.min() == 0
    assert np.bincount(labels, minlength=10).tolist() == [980, 1135, 1032, 1010, 982, 892, 958, 1028, 974, 1009]


def test_train_labels_when_fetched(data_file) -> None:
    train_labels = mnist.read_idx(data_file("mnist/train-labels-idx1-ubyte.gz"))
    assert train_labels.shape == (60000,) and int(train_labels.max()) == 9


def test_raw_and_gzip_files_give_the_same_array(tmp_path: Path) -> None:
    raw = tmp_path / LABELS
    raw.write_bytes(gzip.decompress((_real() / f"{LABELS}.gz").read_bytes()))
    np.testing.assert_array_equal(mnist.read_idx(raw), mnist.read_idx(_real() / f"{LABELS}.gz"))


def test_truncated_gzip_is_reported_as_truncated(tmp_path: Path) -> None:
    bad = tmp_path / f"{IMAGES}.gz"
    bad.write_bytes((_real() / f"{IMAGES}.gz").read_bytes()[:500_000])
    with pytest.raises(DataCorruptError, match=r"truncated \(500000 of 1648877 bytes\)"):
        mnist.read_idx(bad)
    # Without the checksum the gzip layer itself notices.
    with pytest.raises(DataCorruptError, match="truncated"):
        mnist.read_idx(bad, check=False)


def test_flipped_byte_fails_the_checksum(tmp_path: Path) -> None:
    data = bytearray((_real() / f"{LABELS}.gz").read_bytes())
    data[2000] ^= 0xFF
    bad = tmp_path / f"{LABELS}.gz"
    bad.write_bytes(bytes(data))
    with pytest.raises(DataCorruptError, match="corrupt .*sha256"):
        mnist.read_idx(bad)


def test_raw_payload_shorter_than_header_says(tmp_path: Path) -> None:
    raw = gzip.decompress((_real() / f"{LABELS}.gz").read_bytes())
    bad = tmp_path / "short-idx1-ubyte"  # unknown name: no checksum, the header check must catch it
    bad.write_bytes(raw[:5000])
    with pytest.raises(DataCorruptError, match=r"truncated: header says \(10000,\), needs 10008 bytes, has 5000"):
        mnist.read_idx(bad)


def test_not_an_idx_file(tmp_path: Path) -> None:
    bad = tmp_path / "noise-idx1-ubyte"
    bad.write_bytes(b"hello world, not idx")
    with pytest.raises(DataCorruptError, match="magic number"):
        mnist.read_idx(bad)
    gz = tmp_path / "noise-idx1-ubyte.gz"
    gz.write_bytes(b"\x1f\x8b garbage garbage")
    with pytest.raises(DataCorruptError, match="gzip"):
        mnist.read_idx(gz)


def test_missing_file_names_it_and_how_to_get_it(tmp_path: Path) -> None:
    (tmp_path / "mnist").mkdir()
    shutil.copy(_real() / f"{LABELS}.gz", tmp_path / "mnist")
    with pytest.raises(DataMissingError) as ei:
        mnist.load_images("t10k", data_dir=tmp_path)
    msg = str(ei.value)
    assert f"{IMAGES}.gz" in msg and "MNIST distribution" in msg and "\n" not in msg
    with pytest.raises(DataMissingError, match="train-images-idx3-ubyte"):
        mnist.load_images("train")


def test_damaged_file_in_a_data_dir_is_caught_by_load_images(tmp_path: Path) -> None:
    (tmp_path / "mnist").mkdir()
    shutil.copy(_real() / f"{IMAGES}.gz", tmp_path / "mnist")
    data = bytearray((_real() / f"{LABELS}.gz").read_bytes())
    data[-10] ^= 0x01
    (tmp_path / "mnist" / f"{LABELS}.gz").write_bytes(bytes(data))
    with pytest.raises(DataCorruptError, match=LABELS):
        mnist.load_images("t10k", data_dir=tmp_path)


def test_training_split_is_seeded_disjoint_and_complete() -> None:
    tr, ho = mnist.training_split_indices(4, n=200, seed=0)
    labels = mnist.load_images()[1]
    assert tr.size == 200 and ho.size == 982 - 200
    assert set(tr).isdisjoint(ho) and np.all(labels[np.concatenate([tr, ho])] == 4)
    tr2, _ = mnist.training_split_indices(4, n=200, seed=0)
    tr3, _ = mnist.training_split_indices(4, n=200, seed=1)
    np.testing.assert_array_equal(tr, tr2)
    assert not np.array_equal(tr, tr3)
    train, held = mnist.training_split(4)
    assert train.shape == (200, 28, 28) and held.shape == (782, 28, 28) and train.dtype == np.float32
    assert train.min() >= 0.0 and train.max() == pytest.approx(1.0)
    np.testing.assert_allclose(train, mnist.load_images()[0][tr] / 255.0, atol=1e-7)
    with pytest.raises(ValueError, match="digit"):
        mnist.training_split(10)
