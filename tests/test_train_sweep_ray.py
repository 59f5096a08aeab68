"""cal-train sweep on a real local Ray cluster started here (num_cpus=2): a 4-task sweep equals the same fits
run alone bit for bit; a task whose worker process is SIGKILLed mid-run is retried by Ray and resumes
from its checkpoint to the same result; a task may not ask for more CPUs than the cluster has."""

from __future__ import annotations

import json
import logging
import os
import signal
import threading
import time

import pytest
import ray
from test_train_sweep import TINY, alone, assert_same_run, write_spec  # tests/ is on sys.path

from trainer.sweep import SweepError, load_spec
from trainer.sweep.backends import RayBackend
from trainer.sweep.run import run_sweep
from trainer.sweep.task import read_progress


@pytest.fixture(scope="module")
def cluster():
    ray.init(address="local", num_cpus=2, include_dashboard=False, object_store_memory=100 * 2**20,
             logging_level=logging.WARNING)
    try:
        yield ray
    finally:
        ray.shutdown()
    assert not ray.is_initialized()


def test_four_task_sweep_matches_the_fits_run_alone(cluster, tmp_path):
    spec = load_spec(write_spec(tmp_path / "s.toml", tmp_path / "store", digits=(1, 2), seeds=(0, 1)))
    backend = []
    res = run_sweep(spec, lambda: backend.append(RayBackend()) or backend[0])
    assert res["backend"] == "ray" and res["cpus"] == 2 and res["ran"] == 4
    assert [r["status"] for r in res["tasks"]] == ["done"] * 4 and all(r["attempts"] == 1 for r in res["tasks"])
    assert ray.is_initialized(), "the sweep shut down a cluster it joined"
    for t in spec.tasks:
        ref = tmp_path / "alone" / t.name
        assert_same_run(t.run_dir, alone(t, ref), ref / f"digit_{t.digit}")
    assert len({r["fitness"] for r in res["tasks"]}) == 4  # four different fits, not one result four times


def _kill_mid_run(run_dir, killed: list, deadline: float) -> None:
    """SIGKILL the worker process running the task (its pid is in progress.json from the start) as soon
    as the task has written a checkpoint and no result."""
    while time.monotonic() < deadline and not killed:
        p = read_progress(run_dir)
        if p and (run_dir / "checkpoint.pt").exists() and not (run_dir / "result.pt").exists():
            os.kill(p["pid"], signal.SIGKILL)
            killed.append(p["pid"])
            return
        time.sleep(0.005)


def test_killed_worker_is_retried_and_resumes_from_its_checkpoint(cluster, tmp_path):
    sets = {**TINY, "generations": 300, "checkpoint_every": 3}
    spec = load_spec(write_spec(tmp_path / "s.toml", tmp_path / "store", digits=(1,), sets=sets))
    (task,) = spec.tasks
    killed: list = []
    killer = threading.Thread(target=_kill_mid_run, args=(task.run_dir, killed, time.monotonic() + 240))
    killer.start()
    try:
        res = run_sweep(spec, lambda: RayBackend(retries=2))
    finally:
        killed.append(None)  # stops the killer if the sweep ended first
        killer.join()
    assert killed[0] is not None, "the task finished before it could be killed"
    pid = killed[0]
    (r,) = res["tasks"]
    assert r["attempts"] == 2 and r["status"].startswith("resumed@"), r
    assert 0 < r["resumed_from"] < 300 and r["resumed_from"] % 3 == 0  # a checkpoint of the killed attempt
    log = (task.run_dir / "attempts.log").read_text().split()
    assert int(log[0]) == pid and int(log[3]) != pid  # a second worker process did the retry
    ref = tmp_path / "alone"
    assert_same_run(task.run_dir, alone(task, ref, sets), ref / "digit_1")
    rec = json.loads((task.run_dir / "sweep_task.json").read_text())
    assert rec["generations_done"] == 300


def test_a_task_asking_for_more_cpus_than_the_cluster_is_refused(cluster, tmp_path):
    spec = load_spec(write_spec(tmp_path / "s.toml", tmp_path / "store", digits=(1,), sets={**TINY, "threads": 3}))
    with pytest.raises(SweepError, match="asks for 3 CPUs.*has 2"):
        run_sweep(spec, RayBackend)
    assert not (spec.tasks[0].run_dir / "attempts.log").exists()


def test_cal_train_sweep_joins_a_running_cluster_by_address(cluster, tmp_path):
    """Another process joins this cluster with --address (as on a cluster's head node) and leaves it running."""
    import subprocess
    import sys

    spec = write_spec(tmp_path / "s.toml", tmp_path / "store", digits=(1,))
    address = ray.get_runtime_context().gcs_address
    p = subprocess.run([sys.executable, "-m", "trainer.cli", "sweep", str(spec), "--address", address],
                       capture_output=True, text=True, timeout=240)
    assert p.returncode == 0, p.stderr[-2000:]
    assert "| paper/seed_0/digit_1 |" in p.stdout and "on ray (2 workers)" in p.stderr
    res = json.loads((tmp_path / "store" / "results.json").read_text())
    assert res["backend"] == "ray" and res["tasks"][0]["status"] == "done"
    assert ray.is_initialized() and ray.cluster_resources().get("CPU") == 2  # still up for the other tests
