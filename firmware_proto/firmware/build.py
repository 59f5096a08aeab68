"""Build the C firmware with the machine's compilers: the host shared library and the Cortex-M0+ image.

The host library (`host_library(profile, sanitize=...)`) is compiled with gcc, warnings as errors, from
tables generated for `profile`, into a cache directory keyed by a hash of every input (sources, tables,
flags, compiler), so repeated loads cost nothing and concurrent builders never see a half-written file.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

from firmware_proto.atomic import publish
from firmware_proto.firmware.gen_tables import render
from firmware_proto.profile import DeviceProfile, load_profile

SRC_DIR = Path(__file__).resolve().parent
CORE_SOURCES = ("dxl.c", "device.c", "can.c", "cal_robot.c")  # + the generated fw_tables.c
WARNINGS = ("-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic", "-Wshadow", "-Wconversion")
SANITIZE = ("-fsanitize=address,undefined", "-fno-sanitize-recover=all", "-fno-omit-frame-pointer")


class FirmwareBuildError(RuntimeError):
    """A compiler is missing or the firmware does not compile (the message carries the compiler's words)."""


def cache_dir() -> Path:
    return Path(os.environ.get("CAL_FIRMWARE_CACHE") or Path.home() / ".cache" / "cal-robot" / "firmware")


def _compiler(cc: str) -> str:
    path = shutil.which(cc)
    if not path:
        raise FirmwareBuildError(f"C compiler '{cc}' not found; install it (Debian: apt-get install gcc)")
    return path


def _run(cmd: list[str]) -> None:
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode:
        raise FirmwareBuildError(f"{' '.join(cmd[:2])} ... failed:\n{r.stderr.strip()}")


def host_library(profile: DeviceProfile | None = None, sanitize: bool = False, cc: str = "gcc") -> Path:
    """Path of the host shared library for `profile` (built on first use)."""
    profile = profile or load_profile()
    gcc = _compiler(cc)
    h, c = render(profile)
    flags = [*WARNINGS, "-O2", "-g", "-fPIC", "-shared", *(SANITIZE if sanitize else ())]
    sources = [*CORE_SOURCES, "host.c"]
    key = hashlib.sha256()
    for part in (h, c, " ".join(flags), gcc, subprocess.run([gcc, "--version"], capture_output=True,
                                                           text=True).stdout):
        key.update(part.encode())
    for name in (*sources, "fw.h", "cal_robot.h"):
        key.update((SRC_DIR / name).read_bytes())
    out = cache_dir() / f"fw_host_{'asan_' if sanitize else ''}{key.hexdigest()[:16]}.so"
    if out.exists():
        return out
    out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=out.parent) as tmp:
        gen = Path(tmp)  # a copy of the sources with this profile's tables (a quoted #include looks beside
        for name in (*sources, "fw.h", "cal_robot.h"):  # the includer first, so they cannot just be shadowed)
            shutil.copy(SRC_DIR / name, gen / name)
        (gen / "fw_tables.h").write_text(h)
        (gen / "fw_tables.c").write_text(c)
        lib = gen / out.name
        _run([gcc, *flags, "-o", str(lib), *(str(gen / s) for s in (*sources, "fw_tables.c"))])
        publish(lib, out)
    return out


def sanitizer_runtime(cc: str = "gcc") -> list[str]:
    """The sanitizer runtimes a Python process must preload to load the sanitized library (LD_PRELOAD)."""
    gcc = _compiler(cc)
    libs = []
    for name in ("libasan.so", "libubsan.so"):
        p = subprocess.run([gcc, f"-print-file-name={name}"], capture_output=True, text=True).stdout.strip()
        if not os.path.isabs(p) or not os.path.exists(p):
            raise FirmwareBuildError(f"{name} not found next to {gcc}; install libasan/libubsan (gcc's)")
        libs.append(os.path.realpath(p))
    return libs
