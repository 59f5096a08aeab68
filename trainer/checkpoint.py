"""Atomic checkpoints of a training run, with a config/version check on resume.

All randomness of a run is derived statelessly from (seed, generation, stream) (see trainer/fit.py),
so the generation number *is* the RNG state; the checkpoint holds it together with the swarm,
velocities, fitness values, running mean, best particle and history. A resumed run therefore ends
bit-for-bit where the uninterrupted run ends.
"""

from __future__ import annotations

import json
import pickle
from pathlib import Path
from typing import Any

import torch

from firmware_proto.atomic import atomic_open
from firmware_proto.atomic import atomic_write_text as atomic_write_text  # fit.py writes history.json via ckpt

CHECKPOINT_FORMAT = 1
# Config fields that may differ between a checkpoint and the resuming run (they do not change results).
RESUMABLE_CHANGES = ("generations", "checkpoint_every", "threads", "progress")


class CheckpointError(Exception):
    """A checkpoint cannot be used (other config or version, or damaged)."""


def atomic_torch_save(obj: Any, path: Path) -> None:
    """Save tensors and plain data (dict, list, tuple, str, int, float, bool, None) only: what
    `safe_torch_load` reads back. Anything else is refused here, before a file is written."""
    _check_plain(obj, "result")
    with atomic_open(path, "wb") as f:  # fsynced: a checkpoint must survive a crash right after
        torch.save(obj, f)


def _check_plain(obj: Any, where: str) -> None:
    if isinstance(obj, torch.Tensor | str | int | float | bool) or obj is None:
        return
    if isinstance(obj, dict):
        for k, v in obj.items():
            if not isinstance(k, str | int):
                raise TypeError(f"{where}: key {k!r} is not a str or int")
            _check_plain(v, f"{where}.{k}")
        return
    if isinstance(obj, list | tuple):
        for i, v in enumerate(obj):
            _check_plain(v, f"{where}[{i}]")
        return
    raise TypeError(f"{where} is a {type(obj).__name__}; checkpoints hold only tensors and plain data")


def safe_torch_load(path: Path) -> Any:
    """torch.load with weights_only=True: tensors and plain containers, never code. A file holding any
    other object (a crafted one whose unpickling would run a command) raises pickle.UnpicklingError
    before anything in it runs."""
    return torch.load(path, map_location="cpu", weights_only=True)


def comparable(config: dict) -> dict:
    return {k: v for k, v in config.items() if k not in RESUMABLE_CHANGES}


def save(path: Path, state: dict, config: dict, version: str) -> None:
    atomic_torch_save({"format": CHECKPOINT_FORMAT, "version": version, "config": config, "state": state}, path)


def load(path: Path, config: dict, version: str) -> dict:
    """The state of the checkpoint at ``path``; CheckpointError if it belongs to another config/version."""
    try:
        blob = safe_torch_load(path)
    except FileNotFoundError:
        raise CheckpointError(f"no checkpoint at {path}; run without --resume to start a new run") from None
    except pickle.UnpicklingError as e:
        raise CheckpointError(f"checkpoint {path} holds objects other than tensors and plain data, refused unread "
                              f"({str(e).splitlines()[0][:120]}); delete it and start again") from None
    except Exception as e:  # a damaged file: torch raises various types
        raise CheckpointError(f"checkpoint {path} is damaged ({type(e).__name__}); delete it and start again") from e
    if not isinstance(blob, dict) or blob.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"checkpoint {path} has format {blob.get('format') if isinstance(blob, dict) else '?'}, "
                              f"this trainer writes format {CHECKPOINT_FORMAT}; start a new run (other --out)")
    if blob.get("version") != version:
        raise CheckpointError(f"checkpoint {path} was written by trainer {blob.get('version')}, this is {version}; "
                              f"start a new run (other --out) or use that version")
    old, new = comparable(blob["config"]), comparable(config)
    if old != new:
        diff = sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k))
        shown = ", ".join(f"{k}: checkpoint {json.dumps(old.get(k))} vs now {json.dumps(new.get(k))}" for k in diff[:3])
        raise CheckpointError(f"checkpoint {path} is from another config ({shown}); "
                              f"resume with the same settings or use another --out")
    return blob["state"]
