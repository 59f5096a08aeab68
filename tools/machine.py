"""The machine a benchmark ran on, as one line every tools/bench_*.py prints first (and last: load moves).

    machine: AMD EPYC, x86_64 [avx2 fma], 2 cores, load 0.31 0.52 0.98, Linux 6.1, Python 3.11.2

Vector extensions are the ones the kernels can use (trainer/kernels.c dispatches on them at run time), read
from /proc/cpuinfo (Linux) or sysctl (macOS); elsewhere they are printed as "?" rather than guessed.
"""

from __future__ import annotations

import os
import platform
import subprocess
from pathlib import Path

# the SIMD families that change what a kernel can do, widest last (x86 and Arm names as the OS reports them)
VECTOR_FLAGS = ("sse4_2", "avx", "avx2", "fma", "avx512f", "avx512bw", "avx512_bf16", "neon", "asimd", "sve")


def _cpuinfo() -> tuple[str, set[str]]:
    p = Path("/proc/cpuinfo")
    if not p.exists():
        return "", set()
    model, flags = "", set()
    for ln in p.read_text(errors="replace").splitlines():
        key, _, val = ln.partition(":")
        key = key.strip()
        if key in ("model name", "Model", "cpu model") and not model:
            model = val.strip()
        elif key in ("flags", "Features") and not flags:
            flags = set(val.split())
    return model, flags


def _sysctl(name: str) -> str:
    try:
        return subprocess.run(["sysctl", "-n", name], capture_output=True, text=True, timeout=5).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return ""


def cpu_model() -> str:
    model, _ = _cpuinfo()
    if not model and platform.system() == "Darwin":
        model = _sysctl("machdep.cpu.brand_string")
    return model or platform.processor() or platform.machine() or "unknown CPU"


def vector_extensions() -> list[str] | None:
    """The VECTOR_FLAGS this CPU reports, or None when the OS does not say."""
    _, flags = _cpuinfo()
    if not flags and platform.system() == "Darwin":
        flags = set(_sysctl("machdep.cpu.features").lower().split() + _sysctl("machdep.cpu.leaf7_features").lower()
                    .split()) | ({"neon"} if platform.machine() == "arm64" else set())
        flags |= {f.replace(".", "_") for f in flags}  # AVX2 / AVX512F spelled as in Linux's flags
    if not flags:
        return None
    return [f for f in VECTOR_FLAGS if f in flags]


def load_average() -> tuple[float, float, float] | None:
    try:
        return os.getloadavg()
    except (AttributeError, OSError):
        return None


def machine() -> str:
    """One line: CPU model, architecture and vector extensions, cores, load average (1, 5, 15 min), OS, Python."""
    vec = vector_extensions()
    load = load_average()
    loads = " ".join(f"{v:.2f}" for v in load) if load else "?"
    return (f"{cpu_model()}, {platform.machine()} [{' '.join(vec) if vec is not None else '?'}], "
            f"{os.cpu_count()} cores, load {loads}, {platform.system()} {platform.release()}, "
            f"Python {platform.python_version()}")


def print_machine(label: str = "machine") -> None:
    print(f"{label}: {machine()}", flush=True)


if __name__ == "__main__":
    print_machine()
