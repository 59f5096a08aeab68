"""The runtime installs and runs without torch (issue 2, "Must show")."""

from __future__ import annotations

import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# A meta-path hook that makes `import torch` fail loudly, so a hidden torch import is caught
# even though torch is installed in the test venv.
BLOCK_TORCH = """
import sys
class _NoTorch:
    def find_spec(self, name, path=None, target=None):
        if name == "torch" or name.startswith("torch."):
            raise ImportError("torch is blocked: the runtime must not import it")
        return None
sys.meta_path.insert(0, _NoTorch())
"""


def test_base_dependencies_exclude_torch() -> None:
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    base = " ".join(meta["dependencies"]).lower()
    assert "torch" not in base
    train = meta["optional-dependencies"]["train"]
    assert "torch==2.13.0" in train, "torch must stay pinned to the CPU build on disk"


@pytest.mark.slow
def test_non_editable_install_runs_runtime_without_torch(tmp_path: Path) -> None:
    target = tmp_path / "site"
    subprocess.run(
        [sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--no-build-isolation",
         "--target", str(target), str(ROOT)],
        check=True, cwd=tmp_path, capture_output=True, text=True,
    )
    (tmp_path / "sitecustomize.py").write_text(BLOCK_TORCH)
    probe = (
        "import sys, runtime, runtime.cli, firmware_proto, hil_sim\n"
        "assert 'torch' not in sys.modules\n"
        "assert runtime.__file__.startswith(sys.argv[1]), runtime.__file__\n"
        "sys.argv = ['cal-runtime', '--help']\n"
        "try:\n    runtime.cli.main()\nexcept SystemExit as e:\n    assert e.code in (0, None), e.code\n"
        "assert 'torch' not in sys.modules\n"
        "try:\n    import torch\nexcept ImportError:\n    pass\nelse:\n    raise SystemExit('torch block inactive')\n"
    )
    env = {"PYTHONPATH": f"{tmp_path}:{target}", "PATH": "/usr/bin:/bin", "PYTHONNOUSERSITE": "1"}
    out = subprocess.run([sys.executable, "-c", probe, str(target)], cwd=tmp_path, env=env,
                         capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert "usage: cal-runtime" in out.stdout
