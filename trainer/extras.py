"""Entry points of `cal-train` and `cal-eval` that turn a missing [train] extra into one line.

The base install (the runtime, cal-proto, cal-hil) carries no torch; the trainer needs the `[train]`
extra. Instead of a traceback from deep inside an import, the command names the extra.
`cal-train data fetch` imports none of it and works without the extra.
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from importlib import import_module

# Top-level modules that only the [train] extra installs (pyproject.toml, [project.optional-dependencies]).
TRAIN_MODULES = frozenset({"torch", "onnx", "onnxscript", "matplotlib", "skimage", "tqdm"})


def missing_extra_message(prog: str, e: ModuleNotFoundError) -> str | None:
    """The one-line error for ``e`` if it is a module of the [train] extra, else None."""
    top = (e.name or "").split(".")[0]
    if top not in TRAIN_MODULES:
        return None
    return (f"error: {prog} needs the [train] extra ({top} is not installed): "
            f"pip install 'cal-robot[train]' (torch is pinned to 2.13.0; see README)")


def _run(prog: str, module: str, argv: list[str] | None) -> int:
    try:
        main: Callable[[list[str] | None], int] = import_module(module).main
        return main(argv)
    except ModuleNotFoundError as e:
        msg = missing_extra_message(prog, e)
        if msg is None:
            raise
        print(msg, file=sys.stderr)
        return 1


def cal_train(argv: list[str] | None = None) -> int:
    """`cal-train` (trainer.cli)."""
    return _run("cal-train", "trainer.cli", argv)


def cal_eval(argv: list[str] | None = None) -> int:
    """`cal-eval` (trainer.evaluate.cli)."""
    return _run("cal-eval", "trainer.evaluate.cli", argv)
