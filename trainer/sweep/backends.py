"""Where a sweep's tasks run: a Ray cluster (the default) or a local process pool (--local), by name.

Both take a Task and return its record; neither schedules anything itself: Ray places the tasks by
the CPUs each asks for (``num_cpus = threads``) and retries one whose worker died (``max_retries``);
the pool runs ``workers`` at a time and does not retry (a re-run resumes what a dead worker left).
"""

from __future__ import annotations

import concurrent.futures as cf
import logging
import multiprocessing
import os
from abc import ABC, abstractmethod
from typing import Any

from .spec import SweepError, Task
from .task import run_task

Finished = tuple[Any, dict | None, str | None]  # (handle, record, error) of a task that ended


def one_line(e: BaseException) -> str:
    return " ".join(str(e).split()) or type(e).__name__


class Backend(ABC):
    name: str
    workers: int  # tasks that can run at once
    cpus: int  # CPUs the tasks share

    @abstractmethod
    def submit(self, task: Task, eval_samples: int, data_dir: str | None) -> Any:
        """Start ``task``; returns a handle for wait()."""

    @abstractmethod
    def wait(self, handles: list, timeout: float) -> list[Finished]:
        """The tasks among ``handles`` that ended within ``timeout`` seconds."""

    def check(self, tasks: tuple[Task, ...]) -> None:
        """SweepError if a task asks for more CPUs than any worker has (it would wait forever)."""
        big = max(tasks, key=lambda t: t.threads, default=None)
        if big is not None and big.threads > self.cpus:
            raise SweepError(f"task {big.name} asks for {big.threads} CPUs (threads) but the {self.name} backend has "
                             f"{self.cpus}; lower threads in the spec or add machines")

    @abstractmethod
    def close(self) -> None: ...


class RayBackend(Backend):
    """Joins ``address`` (a running cluster) or starts a local one on this machine, and stops what it started."""

    name = "ray"

    def __init__(self, address: str | None = None, num_cpus: int | None = None, retries: int = 3) -> None:
        try:
            import ray
        except ImportError:
            raise SweepError("Ray is not installed: pip install 'cal-robot[cluster]', "
                             "or run the sweep with --local") from None
        self.ray, self.retries, self.started = ray, retries, False
        if not ray.is_initialized():
            # no address: a new local cluster ("local": never a stale one ray.init would find in /tmp/ray),
            # unless RAY_ADDRESS names one (as inside `ray job submit`)
            if address or os.environ.get("RAY_ADDRESS"):
                kw: dict = {"address": address} if address else {}
            else:
                kw = {"address": "local", **({"num_cpus": num_cpus} if num_cpus else {})}
            try:
                ray.init(**kw, include_dashboard=False, logging_level=logging.WARNING, configure_logging=True)
            except (ConnectionError, RuntimeError, ValueError) as e:
                raise SweepError(f"cannot start or join the Ray cluster ({one_line(e)}); check --address "
                                 "(`ray status` on the head node shows it)") from None
            self.started = True
        self.cpus = self.workers = int(ray.cluster_resources().get("CPU", 0))
        self._remote = ray.remote(run_task)

    def submit(self, task: Task, eval_samples: int, data_dir: str | None) -> Any:
        return self._remote.options(num_cpus=task.threads, max_retries=self.retries, retry_exceptions=False,
                                    name=task.name).remote(task, eval_samples, data_dir)

    def wait(self, handles: list, timeout: float) -> list[Finished]:
        ray = self.ray
        ready, _ = ray.wait(handles, num_returns=len(handles), timeout=timeout, fetch_local=True)
        out: list[Finished] = []
        for ref in ready:
            try:
                out.append((ref, ray.get(ref), None))
            except ray.exceptions.RayTaskError as e:  # the task raised: FitError etc. (not retried)
                out.append((ref, None, one_line(e.cause if e.cause is not None else e)))
            except ray.exceptions.RayError as e:  # the worker died more often than max_retries
                out.append((ref, None, f"{type(e).__name__} after {self.retries} retries: {one_line(e)[:200]}"))
        return out

    def close(self) -> None:
        if self.started:
            self.ray.shutdown()
            self.started = False


class LocalBackend(Backend):
    """A process pool on this machine (spawned: no torch state is forked) of ``workers`` processes,
    by default as many as the CPUs hold tasks of the sweep's largest ``threads``."""

    name = "local"

    def __init__(self, workers: int | None = None) -> None:
        if workers is not None and workers < 1:
            raise SweepError(f"--workers must be >= 1, got {workers}")
        self.cpus = os.cpu_count() or 1
        self.workers = workers or self.cpus
        self._asked = workers
        self.pool: cf.ProcessPoolExecutor | None = None

    def check(self, tasks: tuple[Task, ...]) -> None:
        super().check(tasks)
        if self._asked is None and tasks:
            self.workers = max(1, self.cpus // max(t.threads for t in tasks))

    def submit(self, task: Task, eval_samples: int, data_dir: str | None) -> Any:
        if self.pool is None:
            self.pool = cf.ProcessPoolExecutor(max_workers=self.workers,
                                               mp_context=multiprocessing.get_context("spawn"))
        return self.pool.submit(run_task, task, eval_samples, data_dir)

    def wait(self, handles: list, timeout: float) -> list[Finished]:
        done, _ = cf.wait(handles, timeout=timeout)
        out: list[Finished] = []
        for f in done:
            e = f.exception()
            out.append((f, None, one_line(e)) if e is not None else (f, f.result(), None))
        return out

    def close(self) -> None:
        if self.pool is not None:
            self.pool.shutdown(wait=True, cancel_futures=True)
            self.pool = None


BACKENDS: dict[str, type[Backend]] = {"ray": RayBackend, "local": LocalBackend}
