"""Sizes quoted in README / docs/packaging.md: the repository and a runtime install without extras.

    python -m tools.sizes                 # repository only (tracked files, data/, .git)
    python -m tools.sizes --fresh-venv    # also: build the wheel, install it without extras into a
                                          # new venv (pip's cache is reused), measure its site-packages

The same helpers build the wheel and the venv for tests/test_packaging.py.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def tree_bytes(path: Path) -> int:
    """Bytes of all regular files under ``path`` (symlinks not followed)."""
    total = 0
    for dirpath, _, files in os.walk(path):
        for f in files:
            p = os.path.join(dirpath, f)
            if not os.path.islink(p):
                total += os.path.getsize(p)
    return total


def repo_sizes(root: Path = ROOT) -> dict[str, int]:
    """Bytes of the tracked files (working tree), of data/, and of the .git of a fresh clone (all history)."""
    files = subprocess.run(["git", "ls-files", "-z"], cwd=root, capture_output=True, check=True).stdout
    tracked = [root / f for f in files.decode().split("\0") if f]
    with tempfile.TemporaryDirectory() as tmp:
        subprocess.run(["git", "clone", "--quiet", "--no-local", "--no-checkout", str(root), f"{tmp}/c"], check=True)
        git_bytes = tree_bytes(Path(tmp) / "c" / ".git")
    return {"tracked_files": sum(p.stat().st_size for p in tracked if p.is_file()),
            "data": sum(p.stat().st_size for p in tracked if p.is_file() and p.relative_to(root).parts[0] == "data"),
            "clone_git": git_bytes}


def build_wheel(src: Path, out: Path) -> tuple[Path, Path]:
    """`python -m build` (sdist, then the wheel from it) of ``src`` into ``out``; returns (sdist, wheel)."""
    # --no-isolation: this interpreter's setuptools builds it (no index needed for the build itself)
    subprocess.run([sys.executable, "-m", "build", "--no-isolation", "--skip-dependency-check", "--outdir",
                    str(out), str(src)], check=True, capture_output=True, text=True)
    return next(out.glob("*.tar.gz")), next(out.glob("*.whl"))


def fresh_venv(venv: Path, wheel: Path) -> Path:
    """A new venv (no system site-packages) with ``wheel`` installed without extras; returns its python."""
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, capture_output=True, text=True)
    py = venv / "bin" / "python"
    r = subprocess.run([str(py), "-m", "pip", "install", "--quiet", "--disable-pip-version-check", str(wheel)],
                       capture_output=True, text=True)
    if r.returncode != 0:
        raise RuntimeError(f"pip install {wheel.name} failed: {r.stderr.strip()[-2000:]}")
    return py


def site_packages(py: Path) -> Path:
    out = subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                         capture_output=True, text=True, check=True).stdout.strip()
    return Path(out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="sizes", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--fresh-venv", action="store_true", help="also measure a no-extras install of the wheel")
    a = ap.parse_args(argv)
    mb = 1e6
    s = repo_sizes()
    print(f"repository: tracked files {s['tracked_files'] / mb:.1f} MB (data/ {s['data'] / mb:.1f} MB), "
          f".git of a fresh clone {s['clone_git'] / mb:.1f} MB")
    if a.fresh_venv:
        with tempfile.TemporaryDirectory() as tmp:
            sdist, wheel = build_wheel(ROOT, Path(tmp) / "dist")
            py = fresh_venv(Path(tmp) / "venv", wheel)
            sp = site_packages(py)
            ours = sum(tree_bytes(sp / d) for d in ("runtime", "firmware_proto", "hil_sim", "tools", "trainer"))
            print(f"wheel {wheel.name}: {wheel.stat().st_size / mb:.1f} MB, sdist {sdist.stat().st_size / mb:.1f} MB")
            print(f"runtime install (no extras): site-packages {tree_bytes(sp) / mb:.0f} MB, of which cal-robot "
                  f"{ours / mb:.1f} MB")
            dirs = sorted(((tree_bytes(d), d.name) for d in sp.iterdir() if d.is_dir()), reverse=True)[:6]
            print("largest: " + ", ".join(f"{n} {b / mb:.0f} MB" for b, n in dirs))
    return 0


if __name__ == "__main__":
    sys.exit(main())
