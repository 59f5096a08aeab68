"""The public HIL harness: hil_sim.harness.emulator and the pytest11 plugin, as a user gets them."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from importlib.metadata import distributions
from pathlib import Path

import pytest

from firmware_proto.link import open_link
from hil_sim.harness import HilStartError, emulator

ROOT = Path(__file__).resolve().parents[1]
NO_PYTEST = """
import sys
class _Block:
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in ("pytest", "_pytest", "hypothesis", "torch"):
            raise ImportError(f"{name} is blocked")
sys.meta_path.insert(0, _Block())
"""


@pytest.mark.hil
def test_emulator_context_manager_hands_back_endpoints_and_stops_cleanly() -> None:
    with emulator("--can", "slcan") as h:
        assert re.fullmatch(r"/dev/pts/\d+", h.serial) and re.fullmatch(r"/dev/pts/\d+", h.can_slcan)
        assert h.slcan_channel == f"{h.can_slcan}@1000000"
        assert h.camera.startswith("http://127.0.0.1:") and h.camera.endswith("/snapshot.jpg")
        with open_link("serial", h.serial) as link:
            assert link.ping(1) > 0
        pid = h.proc.pid
    assert h.returncode == 0 and h.problems() is None
    assert not Path(f"/proc/{pid}").exists()  # reaped, not left running


def test_a_bad_option_is_one_line_from_cal_hil() -> None:
    with pytest.raises(HilStartError) as ei, emulator("--faults", "bogus=1"):
        pass
    msg = str(ei.value)
    assert "exited early (2)" in msg and "unknown fault 'bogus'" in msg and "\n" not in msg


def test_harness_and_demo_import_no_pytest(tmp_path: Path) -> None:
    (tmp_path / "sitecustomize.py").write_text(NO_PYTEST)
    code = "import hil_sim.harness, tools.demo, tools.bench_runtime, sys; assert 'pytest' not in sys.modules"
    env = {**os.environ, "PYTHONPATH": f"{tmp_path}:{ROOT}"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr


def test_the_plugin_is_registered_through_pytest11(request: pytest.FixtureRequest) -> None:
    eps = {ep.value for dist in distributions() for ep in dist.entry_points if ep.group == "pytest11"}
    assert "hil_sim.pytest_plugin" in eps, f"pytest11 entry points {eps}: reinstall (pip install -e .)"
    plugin = request.config.pluginmanager.get_plugin("cal_hil")  # loaded by pytest from the entry point
    assert plugin is not None and plugin.__name__ == "hil_sim.pytest_plugin"


def _doc_example() -> str:
    text = (ROOT / "docs" / "hil.md").read_text()
    blocks = re.findall(r"```python\n(# test_my_arm\.py.*?)```", text, re.S)
    assert len(blocks) == 1, "docs/hil.md must hold exactly one example test starting '# test_my_arm.py'"
    return blocks[0]


@pytest.mark.hil
@pytest.mark.slow
def test_the_documented_example_passes_in_a_user_project(tmp_path: Path) -> None:
    # A directory with no conftest: the fixtures can only come from the installed plugin.
    (tmp_path / "test_my_arm.py").write_text(_doc_example())
    out = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "test_my_arm.py"],
                         cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-2000:]
    assert "3 passed" in out.stdout
