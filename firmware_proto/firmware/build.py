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
from dataclasses import dataclass
from pathlib import Path

from firmware_proto.atomic import atomic_path, publish
from firmware_proto.firmware.gen_tables import render
from firmware_proto.profile import DeviceProfile, load_profile

SRC_DIR = Path(__file__).resolve().parent
# + the generated fw_tables.c
CORE_SOURCES = ("dxl.c", "device.c", "writes.c", "jobs.c", "store.c", "can.c", "cal_robot.c")
HEADERS = ("fw.h", "fw_internal.h", "cal_robot.h")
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
    for name in (*sources, *HEADERS):
        key.update((SRC_DIR / name).read_bytes())
    out = cache_dir() / f"fw_host_{'asan_' if sanitize else ''}{key.hexdigest()[:16]}.so"
    if out.exists():
        return out
    out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=out.parent) as tmp:
        # a copy of the sources with this profile's tables (a quoted #include looks beside the includer
        # first, so the committed tables could not just be shadowed)
        gen = Path(tmp)
        for name in (*sources, *HEADERS):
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


MCU_SOURCES = (*CORE_SOURCES, "fw_tables.c", "mcu/main.c", "mcu/startup.c")  # + the board's file
MCU_TARGETS = {"cortex-m0plus": ("-mcpu=cortex-m0plus", "-mthumb"), "cortex-m3": ("-mcpu=cortex-m3", "-mthumb")}


@dataclass(frozen=True)
class Board:
    source: str  # mcu/board_*.c: board.h for this board
    linker: str  # its MEMORY, then mcu/sections.ld
    defines: tuple[str, ...]
    targets: tuple[str, ...]  # the cores it is built for
    qemu: str  # the qemu-system-arm machine that runs its image


BOARDS = {
    # what QEMU models: Arm's MPS2 AN385; built for the M0+ the budget is set for, and its own M3
    "mps2": Board("mcu/board_mps2.c", "mcu/image.ld", (), ("cortex-m0plus", "cortex-m3"), "mps2-an385"),
    # a board to buy: STM32F103C8 "Blue Pill"; QEMU's stm32vldiscovery (STM32F100) runs the same image
    "bluepill": Board("mcu/board_bluepill.c", "mcu/bluepill.ld", ("-DBOARD_IRQS=60",), ("cortex-m3",),
                      "stm32vldiscovery"),
}
IMAGES = tuple((b, t) for b, board in BOARDS.items() for t in board.targets)
FLASH_BUDGET, RAM_BUDGET = 32 * 1024, 8 * 1024  # a small Cortex-M0+; mcu/image.ld links into exactly these
HEAP_SYMBOLS = ("malloc", "free", "calloc", "realloc", "_sbrk", "sbrk", "_malloc_r")
ARM_GCC = "arm-none-eabi-gcc"


def mcu_image(target: str = "cortex-m0plus", out: Path | None = None, cc: str = ARM_GCC, board: str = "mps2") -> Path:
    """Cross-build `board`'s image for `target` (default: the MPS2, the board QEMU runs); returns the ELF path.

    Freestanding, -nostdlib (nothing from a libc: a malloc would not even link), warnings are errors, and
    the linker script holds it to its flash and 8 KB RAM with a 1.5 KB stack."""
    if board not in BOARDS:
        raise FirmwareBuildError(f"unknown board {board!r}; known: {', '.join(BOARDS)}")
    b = BOARDS[board]
    if target not in b.targets:
        raise FirmwareBuildError(f"board {board} is built for {', '.join(b.targets)}, not {target!r}")
    gcc = _compiler(cc)
    sources = (*MCU_SOURCES, b.source)
    if out is None:  # cached by content, like the host library
        inputs = (*sources, *HEADERS, "fw_tables.h", "mcu/board.h", b.linker, "mcu/sections.ld")
        key = hashlib.sha256(b"".join((SRC_DIR / s).read_bytes() for s in inputs))
        key.update(f"{target} {gcc} {b}".encode())
        out = cache_dir() / f"fw_{board}_{target}_{key.hexdigest()[:16]}.elf"
        if out.exists():
            return out
    out.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(out, ".elf") as tmp:
        _run([gcc, *WARNINGS, *MCU_TARGETS[target], *b.defines, "-Os", "-g", "-ffreestanding", "-ffunction-sections",
              "-fdata-sections", "-nostdlib", f"-I{SRC_DIR}", f"-I{SRC_DIR / 'mcu'}", "-Wl,--gc-sections",
              "-Wl,--fatal-warnings", f"-L{SRC_DIR / 'mcu'}", f"-T{SRC_DIR / b.linker}", "-o", str(tmp),
              *(str(SRC_DIR / s) for s in sources), "-lgcc"])
        nm = subprocess.run([gcc.replace("gcc", "nm"), str(tmp)], capture_output=True, text=True, check=True).stdout
        heap = sorted({line.split()[-1] for line in nm.splitlines() if line.split()[-1] in HEAP_SYMBOLS})
        if heap:
            raise FirmwareBuildError(f"the {board} {target} image uses the heap ({', '.join(heap)}); "
                                     "the firmware must not")
    return out


def flash_files(elf: Path, out_dir: Path, cc: str = ARM_GCC) -> dict[str, Path]:
    """The ELF as the files flashing tools take: .bin (st-flash, at the flash origin) and .hex (stm32flash,
    OpenOCD), written atomically beside a copy of the ELF in out_dir."""
    objcopy = _compiler(cc.replace("gcc", "objcopy"))
    out_dir.mkdir(parents=True, exist_ok=True)
    files = {}
    for ext, fmt in ((".elf", None), (".bin", "binary"), (".hex", "ihex")):
        dst = out_dir / f"cal-robot-fw{ext}"
        with atomic_path(dst, ext) as tmp:
            if fmt is None:
                shutil.copyfile(elf, tmp)
            else:
                _run([objcopy, "-O", fmt, str(elf), str(tmp)])
        files[ext] = dst
    return files


def section_sizes(elf: Path, cc: str = ARM_GCC) -> dict[str, int]:
    """.text, .data and .bss of an ELF (bytes), read with the toolchain's size -A."""
    size = shutil.which(cc.replace("gcc", "size")) or "size"
    text = subprocess.run([size, "-A", str(elf)], capture_output=True, text=True, check=True).stdout
    sizes = {}
    for line in text.splitlines():
        parts = line.split()
        if len(parts) == 3 and parts[0] in (".text", ".data", ".bss"):
            sizes[parts[0]] = int(parts[1])
    return sizes


def host_program(name: str, cc: str = "gcc") -> Path:
    """Build a host program (`name`.c beside the sources, e.g. bench) with the core, -O2; returns its path."""
    gcc = _compiler(cc)
    src = [f"{name}.c", *CORE_SOURCES, "fw_tables.c"]
    key = hashlib.sha256(b"".join((SRC_DIR / s).read_bytes() for s in (*src, *HEADERS, "fw_tables.h")))
    out = cache_dir() / f"fw_{name}_{key.hexdigest()[:16]}"
    if not out.exists():
        out.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(out, executable=True) as tmp:
            _run([gcc, *WARNINGS, "-O2", "-o", str(tmp), *(str(SRC_DIR / s) for s in src)])
    return out
