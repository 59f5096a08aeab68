"""The data layer: MNIST idx files, UCI pen-digits, de Jong stroke sequences, and the derived labels.

Pure numpy (no torch) so the runtime's tests can use it. See docs/data.md and docs/labels.md.
"""

from .paths import DataCorruptError, DataError, DataMissingError, cache_dir, resolve_data_dir

__all__ = ["DataCorruptError", "DataError", "DataMissingError", "cache_dir", "resolve_data_dir"]
