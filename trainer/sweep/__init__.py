"""`cal-train sweep`: recipes x digits x seeds (x a grid of overrides) as Ray tasks, or a local process pool.

spec.py parses and checks a spec into tasks; task.py is what a worker runs (a resumable fit, then
cal-eval's headline numbers); backends.py holds the Ray and process-pool backends; run.py is the
driver (skip finished, progress, results table); cli.py the subcommand. Nothing heavy at import.
"""

from .spec import Spec, SweepError, Task, load_spec

__all__ = ["Spec", "SweepError", "Task", "load_spec"]
