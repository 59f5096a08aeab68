"""tools/machine.py: the one machine line every benchmark prints (issue 21, item 4)."""

from __future__ import annotations

import ast
import os
import re
from pathlib import Path

from tools import machine as M

TOOLS = Path(__file__).resolve().parents[1] / "tools"


def test_machine_line_names_cpu_vectors_cores_load() -> None:
    line = M.machine()
    assert M.cpu_model() in line
    assert f"{os.cpu_count()} cores" in line
    vec = M.vector_extensions()
    if vec is not None:  # the OS reports flags: only known SIMD names, in VECTOR_FLAGS order
        assert vec == [f for f in M.VECTOR_FLAGS if f in vec]
        assert "[" + " ".join(vec) + "]" in line
    if M.load_average() is not None:  # three averages (their values move between two calls)
        assert re.search(r"load \d+\.\d\d \d+\.\d\d \d+\.\d\d,", line), line


def test_cpuinfo_flags_parsed(tmp_path, monkeypatch) -> None:
    info = tmp_path / "cpuinfo"
    info.write_text("processor\t: 0\nmodel name\t: Test CPU 9000\nflags\t\t: fpu sse4_2 avx avx2 fma avx512f\n\n"
                    "processor\t: 1\nmodel name\t: Test CPU 9000\nflags\t\t: fpu\n")
    real = Path

    def fake(p, *a):
        return real(info) if str(p) == "/proc/cpuinfo" else real(p, *a)

    monkeypatch.setattr(M, "Path", fake)
    assert M.cpu_model() == "Test CPU 9000"
    assert M.vector_extensions() == ["sse4_2", "avx", "avx2", "fma", "avx512f"]


def test_every_benchmark_prints_the_machine() -> None:
    """Each tools/bench_*.py uses the one definition (no private machine() of its own) and calls it."""
    benches = sorted(TOOLS.glob("bench_*.py"))
    assert len(benches) >= 6
    for path in benches:
        tree = ast.parse(path.read_text())
        imports = [n for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module == "tools.machine"]
        own = [n.name for n in ast.walk(tree) if isinstance(n, ast.FunctionDef) and n.name == "machine"]
        called = {n.func.id for n in ast.walk(tree) if isinstance(n, ast.Call) and isinstance(n.func, ast.Name)}
        assert imports, f"{path.name} does not import tools.machine"
        assert not own, f"{path.name} defines its own machine()"
        assert called & {"machine", "print_machine"}, f"{path.name} never prints the machine"
