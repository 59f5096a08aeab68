"""The sweep driver: skip finished tasks, submit the rest, show progress, collect one results table.

The driver holds no state a crash could lose: every task's state is in its run directory on the
storage (checkpoint, record), so the same command run again skips what is finished and resumes the
rest from their checkpoints.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable

from .backends import Backend
from .spec import Spec, Task, read_record
from .task import PROGRESS, needs_run, read_progress, write_json

POLL_S = 0.5
COLUMNS = ("task", "recipe", "digit", "seed", "status", "attempts", "wall_s", "fitness")
EVAL_COLUMNS = ("recognisability", "gan_test", "human_direction", "variance")


PROGRESS_MODES = ("bars", "lines", "quiet")


class ProgressView:
    """bars: one tqdm line per running task (from its progress.json) under one for the whole sweep;
    lines: one line per finished task; quiet: nothing."""

    def __init__(self, total: int, mode: str) -> None:
        if mode not in PROGRESS_MODES:
            raise ValueError(f"progress must be one of {PROGRESS_MODES}, got {mode!r}")
        self.mode, self.enabled = mode, mode == "bars"
        self.bars: dict[str, object] = {}
        if self.enabled:
            from tqdm import tqdm

            self._tqdm = tqdm
            self.overall = tqdm(total=total, desc="sweep", unit="task", position=0, dynamic_ncols=True)

    def poll(self, running: list[Task]) -> None:
        if not self.enabled:
            return
        for t in running:
            p = read_progress(t.run_dir)
            if p is None:
                continue
            bar = self.bars.get(t.name)
            if bar is None:
                bar = self.bars[t.name] = self._tqdm(total=p["generations"], desc=t.name, unit="gen", leave=False,
                                                     position=len(self.bars) + 1, dynamic_ncols=True)
            bar.n = p["generation"] or 0
            bar.set_postfix_str(f"best {p['best']:.4f}" if p["best"] is not None else "starting", refresh=True)

    def finished(self, task: Task, line: str) -> None:
        if not self.enabled:
            if self.mode == "lines":
                print(line, file=sys.stderr, flush=True)
            return
        bar = self.bars.pop(task.name, None)
        if bar is not None:
            bar.close()
        self.overall.update(1)
        self.overall.write(line, file=sys.stderr)

    def close(self) -> None:
        if self.enabled:
            for bar in self.bars.values():
                bar.close()
            self.overall.close()


def row(task: Task, rec: dict | None, status: str) -> dict:
    r = {"task": task.name, "recipe": task.recipe, "digit": task.digit, "seed": task.seed,
         "overrides": dict(task.overrides), "status": status}
    if rec is not None:
        # wall_s: the trainer's own clock, summed over resumes; task_s: the last attempt's fit() call, data included
        r.update(attempts=rec["attempts"], wall_s=rec["elapsed_s"], fitness=rec["fitness_validation"],
                 task_s=rec["wall_s"], resumed_from=rec["resumed_from"], host=rec["host"])
        if status != "skipped" and rec["resumed_from"]:
            r["status"] = f"resumed@{rec['resumed_from']}"
        for k in EVAL_COLUMNS:
            if rec.get("eval"):
                r[k] = rec["eval"][k]
    return r


def run_sweep(spec: Spec, make_backend: Callable[[], Backend], eval_samples: int = 0, data_dir: str | None = None,
              progress: str = "lines") -> dict:
    """Run every unfinished task of ``spec`` on the backend ``make_backend()`` returns (made, and closed again,
    only if a task is left to run); returns the results, also written to <storage>/results.json."""
    t0 = time.perf_counter()
    rows: dict[str, dict] = {}
    todo = [t for t in spec.tasks if needs_run(t, eval_samples)]
    for t in spec.tasks:
        if t not in todo:
            rows[t.name] = row(t, read_record(t.run_dir), "skipped")
    backend = make_backend() if todo else None
    view = ProgressView(len(todo), progress)
    pending: dict = {}
    try:
        if backend is not None:
            backend.check(spec.tasks)
        for t in todo:
            (t.run_dir / PROGRESS).unlink(missing_ok=True)  # a stale one would show a task as running
            pending[backend.submit(t, eval_samples, data_dir)] = t
        while pending:
            for handle, rec, err in backend.wait(list(pending), POLL_S):
                t = pending.pop(handle)
                rows[t.name] = r = row(t, rec, "done" if err is None else f"FAILED: {err}")
                fit = f"fitness {r['fitness']:.4f}, {r['wall_s']:.1f} s" if rec else r["status"]
                view.finished(t, f"{t.name}: {r['status']}" + (f", {fit}" if rec else ""))
            view.poll(list(pending.values()))
    finally:
        view.close()
        if backend is not None:
            backend.close()
    res = {"spec": str(spec.path), "storage": str(spec.storage), "backend": backend.name if backend else None,
           "cpus": backend.cpus if backend else 0, "workers": backend.workers if backend else 0,
           "wall_s": time.perf_counter() - t0, "ran": len(todo),
           "tasks": [rows[t.name] for t in spec.tasks]}
    spec.storage.mkdir(parents=True, exist_ok=True)
    write_json(spec.storage / "results.json", res)
    return res


def _cell(v: object, col: str) -> str:
    if isinstance(v, float):
        return f"{v:.1f}" if col == "wall_s" else f"{v:.4f}"
    return "" if v is None else str(v)


def table(res: dict) -> str:
    """The results as one Markdown table (the grid point is part of the task name)."""
    rows = res["tasks"]
    cols = list(COLUMNS) + [c for c in EVAL_COLUMNS if any(c in r for r in rows)]
    cells = [[_cell(r.get(c), c) for c in cols] for r in rows]
    widths = [max(len(c), *(len(x[i]) for x in cells)) for i, c in enumerate(cols)]
    line = lambda xs: "| " + " | ".join(x.ljust(w) for x, w in zip(xs, widths, strict=True)) + " |"  # noqa: E731
    return "\n".join([line(cols), "|" + "|".join("-" * (w + 2) for w in widths) + "|", *map(line, cells)])
