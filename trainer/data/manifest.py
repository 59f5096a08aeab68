"""Every data file the project knows: where it sits in a data directory, its size and sha256, whether the
repository ships it (``data/``) and the canonical mirror ``cal-train data fetch`` downloads it from.

This is the one definition of those facts: the readers verify against it, the fetcher downloads from
it, data/README.md and docs/data.md list it (tests/test_data_fetch.py checks that they agree).
"""

from __future__ import annotations

from dataclasses import dataclass

_CVDF = "https://storage.googleapis.com/cvdf-datasets/mnist/"
_DE_JONG = ("https://raw.githubusercontent.com/edwin-de-jong/mnist-digits-stroke-sequence-data/"
            "7724f8eff8502027f7c4d1a9e9bbbf69e5f3cd3a/numpy-encoded/")


@dataclass(frozen=True)
class DataFile:
    """One file of a data directory, as it is stored there (compressed files are checked compressed)."""

    path: str  # relative to the data directory, '/'-separated
    size: int
    sha256: str
    shipped: bool  # carried by the repository under data/
    url: str | None  # canonical mirror of exactly these bytes; None: made for the project (see data/README.md)

    @property
    def name(self) -> str:
        return self.path.rsplit("/", 1)[-1]


FILES: tuple[DataFile, ...] = (
    DataFile("mnist/t10k-images-idx3-ubyte.gz", 1648877,
             "8d422c7b0a1c1c79245a5bcf07fe86e33eeafee792b84584aec276f5a2dbc4e6", True,
             _CVDF + "t10k-images-idx3-ubyte.gz"),
    DataFile("mnist/t10k-labels-idx1-ubyte.gz", 4542,
             "f7ae60f92e00ec6debd23a6088c31dbd2371eca3ffa0defaefb259924204aec6", True,
             _CVDF + "t10k-labels-idx1-ubyte.gz"),
    DataFile("mnist/train-images-idx3-ubyte.gz", 9912422,
             "440fcabf73cc546fa21475e81ea370265605f56be210a4024d2ca8f203523609", False,
             _CVDF + "train-images-idx3-ubyte.gz"),
    DataFile("mnist/train-labels-idx1-ubyte.gz", 28881,
             "3552534a0a558bbed6aed32b30c495cca23d567ec52cac8be1a0730e8010255c", False,
             _CVDF + "train-labels-idx1-ubyte.gz"),
    # UCI ships pendigits-orig.tra.Z (LZW); the repository carries it decompressed and re-packed with xz.
    DataFile("pendigits/pendigits-orig.tra.xz", 658896,
             "21b74c3c2e8279c393e418ffdafe137549c8f788fdf196fce9bf515631792d4d", True, None),
    DataFile("mnist-stroke-sequences/test-padded-leading.tar.gz", 578129,
             "0beaf9be441f4efa5497f0accd0c0423eaad9f6ad353f991a28ec99f5c71b404", True,
             _DE_JONG + "test-padded-leading.tar.gz"),
    DataFile("mnist-stroke-sequences/test-labels.tar.gz", 5953,
             "2fe59743940ee6dc3c69c847504d380f603666a621bb81235b900f8c4f4dba86", True,
             _DE_JONG + "test-labels.tar.gz"),
    DataFile("mnist-stroke-sequences/test-sequences-sample.tar.gz", 2466,
             "79cd812e59285f2ccf8e908a311876e507d9cbaa024bf0940159f140841eda92", True, None),
    DataFile("mnist-stroke-sequences/train-padded-leading.tar.gz", 3511689,
             "7ad3a368e3608d9adf3e7bd6105ff609f760c5d8a60a6cc74bcf79d84db28250", False,
             _DE_JONG + "train-padded-leading.tar.gz"),
    DataFile("mnist-stroke-sequences/train-labels.tar.gz", 34372,
             "7f9d2c4c69dcb98ce0cdbc9b7255e8e660ad005ef3fe286efae8315c593e3b61", False,
             _DE_JONG + "train-labels.tar.gz"),
)

# Decompressed forms a user may put in a data directory instead (checked just the same).
RAW: tuple[DataFile, ...] = (
    DataFile("mnist/t10k-images-idx3-ubyte", 7840016,
             "0fa7898d509279e482958e8ce81c8e77db3f2f8254e26661ceb7762c4d494ce7", False, None),
    DataFile("mnist/t10k-labels-idx1-ubyte", 10008,
             "ff7bcfd416de33731a308c3f266cc351222c34898ecbeaf847f06e48f7ec33f2", False, None),
    DataFile("mnist/train-labels-idx1-ubyte", 60008,
             "65a50cbbf4e906d70832878ad85ccda5333a97f0f4c3dd2ef09a8a9eef7101c5", False, None),
    DataFile("pendigits/pendigits-orig.tra", 3641673,
             "a66225d68d7d68591e62944df1ad33b3f5aa608e2df2505844b41f5568a80da4", False, None),
)

BY_PATH: dict[str, DataFile] = {f.path: f for f in FILES + RAW}


def known(path: str) -> DataFile | None:
    """The manifest entry of ``path`` (relative to the data directory), or None for an unknown file."""
    return BY_PATH.get(path)
