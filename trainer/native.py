"""Build-on-first-use native kernels (trainer/kernels.c) with pure-torch fallbacks.

The C kernels are compiled with the system compiler (``cc -O3 -fopenmp -ffp-contract=off`` plus the
vector ISA of the CPU the process runs on, `variant()`) into the cache directory, keyed by the source
hash and that ISA. On x86-64 the ISA is read from the running CPU at load time, not taken from the
build machine's ``-march=native``: AVX-512 (x86-64-v4, 512-bit vectors), AVX2 + FMA (x86-64-v3) or
SSE4.2 (x86-64-v2); ``CAL_TRAIN_ISA`` picks one by hand. Every variant gives bit-identical results (no
FMA contraction, no reassociation: the vector width only changes how many lanes run at once;
tests/test_native_isa.py compares them; -fno-trapping-math lets GCC vectorise the loops with float
selects, which it otherwise leaves scalar, without changing a result). Elsewhere the build is
``-march=native``. If no compiler is available the torch implementations below are used (same random
numbers, same results up to float summation order in the running mean; slower). ``CAL_TRAIN_NATIVE=0``
forces the fallback.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
import warnings
from functools import lru_cache
from pathlib import Path

import torch

from firmware_proto.atomic import atomic_path

SOURCE = Path(__file__).with_name("kernels.c")
FLAGS = ["-O3", "-ffp-contract=off", "-fno-math-errno", "-fno-trapping-math", "-fopenmp", "-shared", "-fPIC",
         "-std=c11"]
# x86-64 vector ISAs, widest first: (name, the CPU flags it needs as Linux names them, compiler flags)
ISAS = (("x86-64-v4", ("avx512f", "avx512bw", "avx512cd", "avx512dq", "avx512vl"),
         ["-march=x86-64-v4", "-mprefer-vector-width=512"]),
        ("x86-64-v3", ("avx2", "fma", "bmi2", "movbe"), ["-march=x86-64-v3"]),
        ("x86-64-v2", ("sse4_2", "popcnt"), ["-march=x86-64-v2"]))
MASK32 = 0xFFFFFFFF


def _cache_dir() -> Path:
    """~/.cache/cal-robot/kernels, or a per-user temp directory if that cannot be created."""
    for base in (Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "cal-robot" / "kernels",
                 Path(tempfile.gettempdir()) / f"cal-robot-kernels-{os.getuid()}"):
        try:
            base.mkdir(parents=True, exist_ok=True)
            if os.access(base, os.W_OK):
                return base
        except OSError:
            continue
    raise OSError("no writable directory for the trainer's compiled kernels")


def _cpu_flags() -> set[str]:
    try:
        with open("/proc/cpuinfo") as f:
            return next((set(ln.split(":", 1)[1].split()) for ln in f if ln.startswith("flags")), set())
    except OSError:
        return set()


@lru_cache(maxsize=1)
def variant() -> str:
    """The ISA the kernels are built for on this CPU: an ISAS name, or "native" off x86-64 (or when the
    CPU's flags cannot be read). CAL_TRAIN_ISA=<name> overrides (a name this CPU cannot run is refused)."""
    if platform.machine().lower() not in ("x86_64", "amd64"):
        return "native"
    flags = _cpu_flags()
    fits = [name for name, need, _ in ISAS if flags and all(f in flags for f in need)]
    want = os.environ.get("CAL_TRAIN_ISA")
    if want:
        known = [name for name, _, _ in ISAS] + ["native"]
        if want not in known:
            raise ValueError(f"CAL_TRAIN_ISA={want!r}: must be one of {', '.join(known)}")
        if want != "native" and flags and want not in fits:
            raise ValueError(f"CAL_TRAIN_ISA={want!r}: this CPU lacks its instructions (it runs {', '.join(fits)})")
        return want
    return fits[0] if fits else "native"


def isa_flags(name: str) -> list[str]:
    return next((f for n, _, f in ISAS if n == name), ["-march=native"])


@lru_cache(maxsize=4)
def load(isa: str | None = None, without: tuple[str, ...] = ()) -> ctypes.CDLL | None:
    """The compiled kernel library (for `variant()`, or the ISA named; built without the FLAGS in `without`,
    for a benchmark's baseline), or None (fallback) if it cannot be built."""
    if os.environ.get("CAL_TRAIN_NATIVE", "1") == "0":
        return None
    cc = shutil.which(os.environ.get("CC", "cc"))
    if cc is None:
        warnings.warn("no C compiler found; the trainer uses its (slower) torch kernels", stacklevel=2)
        return None
    try:
        lib = _build(cc, isa or variant(), without)
    except (subprocess.CalledProcessError, OSError) as e:
        msg = getattr(e, "stderr", "") or str(e)
        warnings.warn(f"building trainer/kernels.c failed ({msg.strip()[:200]}); using torch kernels", stacklevel=2)
        return None
    dll = ctypes.CDLL(str(lib))
    p, i64, f32, u32, i32 = ctypes.c_void_p, ctypes.c_int64, ctypes.c_float, ctypes.c_uint32, ctypes.c_int
    dll.cso_update.argtypes = [p, p, p, p, p, i64, i64, i64, f32, p, p, u32, u32, p, i32]
    dll.cso_update.restype = None
    dll.cso_apply_mean.argtypes = [p, p, i64, i64]
    dll.cso_apply_mean.restype = None
    dll.rollout_fused.argtypes = [p, i64, p, i64, i32, i32, p, p, p, p, p, p, f32, f32, f32, i32, p, p, p, i32, i32]
    dll.rollout_fused.restype = None
    dll.curve_path.argtypes = [p, i32, p]
    dll.curve_path.restype = None
    return dll


def _build(cc: str, isa: str, without: tuple[str, ...] = ()) -> Path:
    """Compile (once per source/flags/ISA) and return the shared library's path.

    Without OpenMP support the kernels still build (the pragmas are ignored: one thread).
    """
    src = SOURCE.read_bytes()
    flags = [f for f in FLAGS if f not in without] + isa_flags(isa)
    # "native" means this machine's CPU, so its builds are keyed by the machine too
    host = platform.node() if isa == "native" else ""
    key = hashlib.sha256(src + " ".join(flags).encode() + platform.machine().encode() + host.encode()
                         + cc.encode()).hexdigest()[:16]
    lib = _cache_dir() / f"cal_kernels_{isa}_{key}.so"
    if lib.exists():
        return lib
    with atomic_path(lib, ".so") as tmp:  # concurrent builders never load a half-written library
        try:
            subprocess.run([cc, *flags, "-o", tmp, str(SOURCE), "-lm"], check=True, capture_output=True, text=True)
        except subprocess.CalledProcessError:
            flags = [f for f in flags if f != "-fopenmp"]
            subprocess.run([cc, *flags, "-o", tmp, str(SOURCE), "-lm"], check=True, capture_output=True, text=True)
    return lib


def available() -> bool:
    return load() is not None


def _ptr(t: torch.Tensor) -> int:
    return t.data_ptr()


def fmix32(h: int) -> int:
    h &= MASK32
    h ^= h >> 16
    h = (h * 0x85EBCA6B) & MASK32
    h ^= h >> 13
    h = (h * 0xC2B2AE35) & MASK32
    h ^= h >> 16
    return h


def generation_keys(seed: int, generation: int) -> tuple[int, int]:
    """The two 32-bit keys of the loser-update random numbers of one generation."""
    k1 = fmix32((seed * 0x9E3779B9 + 0x632BE5AB) & MASK32)
    k1 = fmix32(k1 ^ (generation & MASK32))
    k2 = fmix32(k1 + 0x7F4A7C15 + ((seed >> 32) & MASK32))
    return k1, k2


def _fmix32_t(h: torch.Tensor) -> torch.Tensor:
    h = h ^ (h >> 16)
    h = (h * 0x85EBCA6B) & MASK32
    h = h ^ (h >> 13)
    h = (h * 0xC2B2AE35) & MASK32
    return h ^ (h >> 16)


def hash32_torch(counter: torch.Tensor, k1: int, k2: int) -> torch.Tensor:
    """The kernel's hash32(counter) in torch (int64 arithmetic masked to 32 bits)."""
    return _fmix32_t((((counter ^ k1) * 0x9E3779B9) + k2) & MASK32)


U21 = 1.0 / 2097152.0


def loser_uniforms_torch(j: int, D: int, k1: int, k2: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """r1, r2, r3 [D] of loser slot j, exactly as the kernel draws them (three 21-bit uniforms per dimension)."""
    ctr = (j * D * 2 + torch.arange(D, dtype=torch.int64) * 2) & MASK32
    h1 = hash32_torch(ctr, k1, k2)
    h2 = hash32_torch((ctr + 1) & MASK32, k1, k2)
    r1 = (h1 >> 11).to(torch.float32) * U21
    r2 = (((h1 & 0x7FF) << 10) | (h2 >> 22)).to(torch.float32) * U21
    r3 = ((h2 >> 1) & 0x1FFFFF).to(torch.float32) * U21
    return r1, r2, r3


def cso_update(X: torch.Tensor, V: torch.Tensor, mean: torch.Tensor, losers: torch.Tensor, winners: torch.Tensor,
               phi: float, lo: torch.Tensor, hi: torch.Tensor, keys: tuple[int, int], threads: int = 1,
               native: bool | None = None, slot0: int = 0, moved: torch.Tensor | None = None) -> None:
    """In place: the CSO loser update (Cheng & Jin) of losers (global slots slot0..), then the running mean.

    With ``moved`` given, the losers' moves are only accumulated into it (call ``apply_mean`` once after all
    slices of a generation); without it the mean is updated at the end of this call.
    """
    lib = load() if native is not False else None
    losers = losers.to(torch.int64).contiguous()
    winners = winners.to(torch.int64).contiguous()
    n, D = X.shape
    acc = torch.zeros(D) if moved is None else moved
    for t in (X, V, mean, lo, hi, acc):
        if not (t.dtype == torch.float32 and t.is_contiguous()):
            raise ValueError("cso_update needs contiguous float32 tensors")
    if lib is not None:
        lib.cso_update(_ptr(X), _ptr(V), _ptr(mean), _ptr(losers), _ptr(winners), losers.numel(), int(slot0), D,
                       float(phi), _ptr(lo), _ptr(hi), keys[0], keys[1], _ptr(acc), int(threads))
    else:
        _cso_update_torch(X, V, mean, losers, winners, phi, lo, hi, keys, slot0, acc)
    if moved is None:
        apply_mean(mean, acc, n, native)


def apply_mean(mean: torch.Tensor, moved: torch.Tensor, n_total: int, native: bool | None = None) -> None:
    """mean += moved / n_total, as the kernel computes it."""
    lib = load() if native is not False else None
    if lib is not None:
        lib.cso_apply_mean(_ptr(mean), _ptr(moved), mean.numel(), int(n_total))
    else:
        mean += moved * torch.tensor(1.0 / n_total, dtype=torch.float32)


def _cso_update_torch(X, V, mean, losers, winners, phi, lo, hi, keys, slot0, acc) -> None:
    D = X.shape[1]
    k1, k2 = keys
    phi32 = torch.tensor(phi, dtype=torch.float32)
    for j in range(losers.numel()):  # one loser at a time keeps the memory small; same numbers as the kernel
        r1, r2, r3 = loser_uniforms_torch(slot0 + j, D, k1, k2)
        li, wi = int(losers[j]), int(winners[j])
        x = X[li]
        v = (r1 * V[li] + r2 * (X[wi] - x)) + (phi32 * r3) * (mean - x)
        nx = torch.minimum(torch.maximum(x + v, lo), hi)
        acc += nx - x
        V[li] = v
        X[li] = nx


def rollout_fused(swarm: torch.Tensor, idx: torch.Tensor, h0: torch.Tensor, point_eps: torch.Tensor,
                  point_std: torch.Tensor, T: torch.Tensor, width_scale: torch.Tensor | None,
                  jitter: torch.Tensor | None, pen, supersample: int, record: bool,
                  threads: int = 1, curve_samples: int = 0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """Native rollout of swarm[idx] x R draws: (traj [B, k, 3], image [B, 784], frames [B, k, 784] or None).
    ``curve_samples`` 0 = straight segments, else the Catmull-Rom path (runtime/curve.py) in that many sub-chords."""
    from .gru import LAYOUT, PARAM_COUNT

    lib = load()
    assert lib is not None and PARAM_COUNT == 68463 and LAYOUT.w_hh[0] == 65856 and LAYOUT.b_fc[0] == 68460
    assert swarm.dtype == torch.float32 and swarm.is_contiguous() and swarm.shape[1] == PARAM_COUNT
    idx = idx.to(torch.int64).contiguous()
    R, k = point_eps.shape[0], point_eps.shape[1]
    if k > 32 or not 0 <= curve_samples <= 64:
        raise ValueError(f"the native rollout takes k <= 32 and 0..64 curve samples, got k={k}, {curve_samples}")
    B = idx.numel() * R
    h0 = h0.float().contiguous()
    point_eps = point_eps.float().contiguous()
    point_std = point_std.float().contiguous()
    T = T.float().contiguous()
    ws = None if width_scale is None else width_scale.float().contiguous()
    jt = None if jitter is None else jitter.float().contiguous()
    traj = torch.empty(B, k, 3)
    img = torch.empty(B, 784)
    frames = torch.empty(B, k, 784) if record else None
    lib.rollout_fused(_ptr(swarm), swarm.shape[1], _ptr(idx), idx.numel(), R, k, _ptr(h0), _ptr(point_eps),
                      _ptr(point_std), _ptr(T), None if ws is None else _ptr(ws), None if jt is None else _ptr(jt),
                      float(pen.contact_z), float(pen.width_at_contact_px), float(pen.width_at_zero_px),
                      int(supersample), _ptr(traj), _ptr(img), None if frames is None else _ptr(frames),
                      int(curve_samples), int(threads))
    return traj, img, frames
