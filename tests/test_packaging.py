"""A clone stands alone and the wheel runs without extras (issue 2 and 14, "Must show").

The slow tests work on a fresh `git clone` of this checkout's HEAD in a temporary directory (so they
test what is committed): one runs the data-dependent tests there with HOME empty and no
CAL_DATA_DIR; one builds the sdist and wheel with `python -m build`, installs the wheel without
extras into a new venv and writes a digit with cal-hil + cal-runtime while importing torch, pytest
or hypothesis fails in every process.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest

from hil_sim.harness import HilProcess
from tools.sizes import build_wheel, fresh_venv, site_packages, tree_bytes

ROOT = Path(__file__).resolve().parents[1]

# sitecustomize for the fresh venv: importing any of these fails in every process started there.
BLOCKED = ("torch", "pytest", "_pytest", "hypothesis")
BLOCKER = f"""
import sys
class _Blocked:
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in {BLOCKED!r}:
            raise ModuleNotFoundError(f"{{name}} is blocked in this venv", name=name)
        return None
sys.meta_path.insert(0, _Blocked())
"""


def test_base_dependencies_exclude_torch() -> None:
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    base = " ".join(meta["dependencies"]).lower()
    assert "torch" not in base
    train = meta["optional-dependencies"]["train"]
    assert "torch==2.13.0" in train, "torch must stay pinned to the CPU build on disk"


def test_licence_and_citation() -> None:
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert meta["license"]["text"] == "MIT" and (ROOT / "LICENSE").read_text().startswith("MIT License")
    cff = (ROOT / "CITATION.cff").read_text()
    assert cff.startswith("cff-version: 1.2.0") and "preferred-citation:" in cff
    assert "IEEE Transactions on Cybernetics" in cff and "Sequential Writing Problem" in cff


def test_dependencies_sit_where_they_are_used() -> None:
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    base = [re.split(r"[<>=!]", d)[0] for d in meta["dependencies"]]
    assert "tqdm" not in base and "tqdm" in " ".join(meta["optional-dependencies"]["train"])
    assert "pymunk" in base  # cal-hil is part of the no-extras install (docs/packaging.md)
    bounded = {re.split(r"[<>=!]", d)[0]: d for d in meta["dependencies"]}
    for name in ("numpy", "opencv-python-headless", "pymunk", "python-can", "cantools"):
        assert "<" in bounded[name], f"{name} needs an upper bound (docs/packaging.md)"
    assert meta["entry-points"]["pytest11"] == {"cal_hil": "hil_sim.pytest_plugin"}


@pytest.fixture(scope="module")
def clone(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A fresh clone of this checkout's HEAD with nothing beside it."""
    if not (ROOT / ".git").exists():
        pytest.skip("not a git checkout")
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True,
                          check=True).stdout.strip()
    dest = tmp_path_factory.mktemp("standalone") / "cal-robot"
    subprocess.run(["git", "clone", "--quiet", "--no-hardlinks", "--no-checkout", str(ROOT), str(dest)], check=True)
    subprocess.run(["git", "checkout", "--quiet", head], cwd=dest, check=True)
    assert sorted(p.name for p in dest.parent.iterdir()) == ["cal-robot"]
    return dest


def _bare_env(home: Path) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items()
           if k not in ("CAL_DATA_DIR", "XDG_DATA_HOME", "XDG_CACHE_HOME", "PYTHONPATH")}
    env["HOME"] = str(home)
    return env


@pytest.mark.slow
def test_a_clone_runs_its_data_tests_with_nothing_beside_it(clone: Path, tmp_path: Path) -> None:
    home = tmp_path / "home"
    home.mkdir()
    env = _bare_env(home)
    where = subprocess.run([sys.executable, "-c", "import trainer.data.paths as p; print(p.resolve_data_dir())"],
                           cwd=clone, env=env, capture_output=True, text=True, timeout=60)
    assert where.returncode == 0, where.stderr
    assert Path(where.stdout.strip()) == clone / "data"  # the clone's own data, its own code
    tests = sorted(p.name for p in (clone / "tests").glob("test_*.py") if "trainer.data" in p.read_text())
    assert {"test_data_mnist.py", "test_data_pendigits.py", "test_data_strokes_mnist.py"} <= set(tests)
    out = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-m", "not slow",
                          "-rs", *[f"tests/{t}" for t in tests]], cwd=clone, env=env, capture_output=True,
                         text=True, timeout=1200)
    tail = out.stdout[-3000:]
    assert out.returncode == 0, tail + out.stderr[-2000:]
    assert re.search(r"\d+ passed", tail)
    for reason in re.findall(r"SKIPPED \[\d+\] [^\n]*", out.stdout):
        assert "cal-train data fetch" in reason, reason  # only files the clone does not carry are skipped
    # compiled training kernels are a per-machine build cache (~/.cache/cal-robot/kernels, trainer/native.py),
    # like matplotlib's font cache there; data and data caches must stay in the clone's data/
    ours = [p for p in home.rglob("*") if p.is_file() and "cal-robot" in p.parts and "kernels" not in p.parts]
    assert not ours, f"data or caches went to HOME instead of the clone's data/: {ours}"


@pytest.mark.slow
@pytest.mark.hil
def test_the_wheel_without_extras_writes_a_digit(clone: Path, tmp_path: Path) -> None:
    sdist, wheel = build_wheel(clone, tmp_path / "dist")
    names = set(zipfile.ZipFile(wheel).namelist())
    for need in ("runtime/models/digit_3.onnx", "runtime/models/training.json", "trainer/weights/mnist_classifier.onnx",
                 "hil_sim/pytest_plugin.py", "firmware_proto/profiles/scara_hobby_v1.toml"):
        assert need in names, need
    assert any(n.startswith("firmware_proto/") and n.endswith(".dbc") for n in names)
    assert not any(n.startswith(("tests/", "data/")) for n in names)
    py = fresh_venv(tmp_path / "venv", wheel)
    bin_dir = py.parent
    block = tmp_path / "block"
    block.mkdir()
    (block / "sitecustomize.py").write_text(BLOCKER)
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    env = {"PATH": f"{bin_dir}:/usr/bin:/bin", "PYTHONPATH": str(block), "PYTHONNOUSERSITE": "1",
           "HOME": str(tmp_path)}
    probe = subprocess.run([str(py), "-c", "import torch"], env=env, capture_output=True, text=True)
    assert probe.returncode != 0 and "blocked" in probe.stderr
    hil = HilProcess.start_command([str(bin_dir / "cal-hil"), "--fast", "--serial", "pty"], timeout_s=60,
                                   env=env)
    try:
        rt = subprocess.run([str(bin_dir / "cal-runtime"), "--port", hil.serial, "--digit", "3", "--save",
                             str(run_dir)], cwd=run_dir, env=env, capture_output=True, text=True, timeout=300)
    finally:
        hil.stop()
    assert rt.returncode == 0, rt.stdout[-1500:] + rt.stderr[-1500:]
    assert hil.problems() is None, hil.problems()
    doc = json.loads((run_dir / "digit3_000.json").read_text())
    assert doc["setpoints_sent"] > 0 and (run_dir / "digit3_000.png").stat().st_size > 0
    for cmd in (["cal-proto", "--help"], ["cal-hil", "--help"]):
        r = subprocess.run([str(bin_dir / cmd[0]), *cmd[1:]], env=env, capture_output=True, text=True, timeout=60)
        assert r.returncode == 0 and "usage:" in r.stdout, (cmd, r.stderr)
    for cmd in ("cal-train", "cal-eval"):  # without the [train] extra: one line naming it
        args = ["fit", "--recipe", "paper", "--digit", "3"] if cmd == "cal-train" else ["--models", ".", "--out", "x"]
        r = subprocess.run([str(bin_dir / cmd), *args], cwd=run_dir, env=env, capture_output=True, text=True,
                           timeout=60)
        assert r.returncode == 1 and r.stderr.count("\n") == 1 and "[train] extra" in r.stderr, (cmd, r.stderr)
    demo = subprocess.run([str(py), "-m", "tools.demo", "--digit", "3", "--save", str(run_dir / "demo")],
                          cwd=run_dir, env=env, capture_output=True, text=True, timeout=300)
    assert demo.returncode == 0 and "classifier" in demo.stdout, demo.stdout[-1500:] + demo.stderr[-1500:]
    print(f"site-packages of the no-extras install: {tree_bytes(site_packages(py)) / 1e6:.0f} MB")


@pytest.mark.slow
def test_collection_never_needs_data(tmp_path: Path) -> None:
    empty = tmp_path / "no-data"
    empty.mkdir()
    env = {**_bare_env(tmp_path), "CAL_DATA_DIR": str(empty)}
    out = subprocess.run([sys.executable, "-m", "pytest", "--collect-only", "-q", "-p", "no:cacheprovider", "tests"],
                         cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0 and re.search(r"\d+ tests collected", out.stdout), out.stdout[-2000:]
