"""The `sweep` subcommand of cal-train (registered by trainer/cli.py)."""

from __future__ import annotations

import argparse
import json
import sys
import types

from firmware_proto.argtypes import integer

from .spec import SweepError


def _one_line_error(self: argparse.ArgumentParser, message: str) -> None:
    print(f"error: {self.prog}: {message}", file=sys.stderr)
    sys.exit(2)


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("sweep", help="run a sweep spec (recipes x digits x seeds) on Ray or a local process pool",
                       description="Run every fit of a sweep spec (TOML, examples in trainer/sweeps/) as a Ray task "
                                   "(a local cluster by default), or with --local in a process pool. Finished tasks "
                                   "are skipped and killed ones resume from their checkpoints.")
    p.error = types.MethodType(_one_line_error, p)
    p.add_argument("spec", help="the sweep spec, a .toml file")
    where = p.add_mutually_exclusive_group()
    where.add_argument("--address", help="join this Ray cluster (e.g. HEAD:6379 or 'auto') instead of starting one")
    where.add_argument("--local", action="store_true", help="no Ray: a process pool on this machine")
    p.add_argument("--num-cpus", type=integer(1, 1024), help="CPUs of the local Ray cluster (default: all)")
    p.add_argument("--workers", type=integer(1, 1024),
                   help="with --local: processes (default: CPUs / the largest threads)")
    p.add_argument("--digits", type=int, nargs="+", help="only the tasks of these digits (e.g. to rebuild one model)")
    p.add_argument("--storage", help="override the spec's storage (a path or file:// URI every worker reaches)")
    p.add_argument("--retries", type=integer(0, 100), default=3,
                   help="Ray retries of a task whose worker died (default 3)")
    p.add_argument("--eval", action="store_true", help="also export each model and measure cal-eval's headline "
                                                       "numbers (simulated writer)")
    p.add_argument("--eval-samples", type=integer(2, 100_000), default=100,
                   help="samples per task with --eval (default 100)")
    p.add_argument("--index", help="with --eval: write the sweep's rows as the spec's section of this ablation "
                                   "index (e.g. report/ablations.json; trainer/sweep/index.py)")
    p.add_argument("--data-dir", help="data directory on every worker (default: each worker's own lookup)")
    p.add_argument("--dry-run", action="store_true", help="check the spec and list the tasks and their state; run none")
    p.add_argument("--no-progress", action="store_true", help="a line per finished task instead of progress bars")
    p.add_argument("--json", action="store_true", help="print the results as JSON instead of a table")
    p.set_defaults(func=cmd_sweep)


def cmd_sweep(args: argparse.Namespace) -> int:
    from .spec import load_spec

    try:
        spec = load_spec(args.spec, storage=args.storage, only_digits=args.digits)
        if args.index and args.digits:
            raise SweepError("--index writes the whole table: run it without --digits")
        if args.index and not (args.eval and spec.title):
            raise SweepError("--index needs --eval and a spec with a title = \"...\" (the section its rows form)")
        if args.dry_run:
            return _dry_run(spec, args.eval_samples if args.eval else 0)
        from .backends import LocalBackend, RayBackend
        from .run import run_sweep, table

        def backend():
            return LocalBackend(args.workers) if args.local else RayBackend(args.address, args.num_cpus, args.retries)

        res = run_sweep(spec, backend, eval_samples=args.eval_samples if args.eval else 0, data_dir=args.data_dir,
                        progress="lines" if args.no_progress or not sys.stderr.isatty() else "bars")
        failed = [r for r in res["tasks"] if r["status"].startswith("FAILED")]
        if args.index and not failed:
            from pathlib import Path

            from .index import update_index

            sec = update_index(Path(args.index), spec)
            print(f"index {args.index}: section {sec['title']!r}, {len(sec['variants'])} rows", file=sys.stderr)
    except SweepError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("error: interrupted; run the same command again to skip the finished tasks and resume the others",
              file=sys.stderr)
        return 130
    print(json.dumps(res, indent=1) if args.json else table(res))
    print(f"{len(res['tasks'])} tasks ({res['ran']} run, {len(res['tasks']) - res['ran']} skipped, {len(failed)} "
          f"failed) in {res['wall_s']:.1f} s on {res['backend'] or 'no backend'} ({res['workers']} workers); "
          f"results in {spec.storage / 'results.json'}", file=sys.stderr)
    return 1 if failed else 0


def _dry_run(spec, eval_samples: int) -> int:
    from .task import needs_run

    for t in spec.tasks:
        state = "new"
        if not needs_run(t, eval_samples):
            state = "finished"
        elif (t.run_dir / "checkpoint.pt").exists():
            state = "resume"
        print(f"{t.name}: {state} (threads {t.threads}, N={t.cfg.particles}, g={t.cfg.generations})")
    print(f"{len(spec.tasks)} tasks, storage {spec.storage}", file=sys.stderr)
    return 0
