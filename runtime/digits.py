"""The single digit specification every part uses (the paper's Sec. IV.A)."""

from __future__ import annotations

DIGITS = tuple(range(10))
# GRU steps per digit; the first step only places the brush, each later one draws a segment.
K_PER_DIGIT = (7, 3, 5, 7, 4, 8, 7, 3, 7, 7)
# A model may use another k (a training option beyond the paper); its metadata says which.
K_RANGE = range(2, 33)
# Q = T * sample: x, y in 0..28 (MNIST frame), z in 0..5 (brush height).
T_SCALE = (28.0, 28.0, 5.0)
CANVAS = 28
HIDDEN = 28
LABELS_PER_DIGIT = 5


def steps_for(digit: int) -> int:
    if digit not in DIGITS:
        raise ValueError(f"digit must be 0..9, got {digit!r}")
    return K_PER_DIGIT[digit]
