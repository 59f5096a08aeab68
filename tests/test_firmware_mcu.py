"""The cross-built Cortex-M image: builds with warnings as errors, no heap, inside 32 KB flash / 8 KB RAM
(the linker script enforces it), and the size report and the host benchmark run (no timing asserted)."""

from __future__ import annotations

import shutil
import subprocess

import pytest

from firmware_proto.firmware import build
from tools import bench_firmware, firmware_size

needs_arm = pytest.mark.skipif(not shutil.which(build.ARM_GCC),
                               reason="arm-none-eabi-gcc not installed (make firmware-tools installs it)")


@needs_arm
@pytest.mark.parametrize(("board", "target"), build.IMAGES)
def test_image_fits_the_budget_and_uses_no_heap(board, target, tmp_path):
    elf = build.mcu_image(target, out=tmp_path / "fw.elf", board=board)
    s = build.section_sizes(elf)
    assert s[".text"] + s[".data"] <= build.FLASH_BUDGET
    assert s[".data"] + s[".bss"] + firmware_size.STACK <= build.RAM_BUDGET
    syms = subprocess.run([build.ARM_GCC.replace("gcc", "nm"), str(elf)], capture_output=True, text=True).stdout
    assert "fw_feed" in syms and not any(f" {h}\n" in syms for h in build.HEAP_SYMBOLS)


@needs_arm
def test_heap_use_fails_the_build(tmp_path, monkeypatch):
    src = tmp_path / "src"
    shutil.copytree(build.SRC_DIR, src, ignore=shutil.ignore_patterns("*.py", "__pycache__"))
    main = src / "mcu" / "main.c"
    main.write_text(main.read_text().replace("int main(void)\n{", "void *malloc(unsigned n);\nint main(void)\n{\n"
                                             "    if (board_millis() == 12345u) (void)malloc(4);"))
    monkeypatch.setattr(build, "SRC_DIR", src)
    with pytest.raises(build.FirmwareBuildError):
        build.mcu_image("cortex-m0plus", out=tmp_path / "fw.elf")  # undefined malloc: -nostdlib has none


@needs_arm
def test_size_report_prints_every_target(capsys):
    assert firmware_size.main([]) == 0
    out = capsys.readouterr().out
    for board, target in build.IMAGES:
        assert f"{board}/{target}: .text=" in out and "OK" in out


def test_benchmark_reports_each_worst_case_against_the_byte_time(capsys):
    assert bench_firmware.main(["--reps", "5"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("machine: ")
    for kind in ("ping_baseline", "sync_write_203", "bulk_write_170", "sync_read_1017", "bulk_read_204",
                 "fast_sync_read_64k", "stuffed_1019", "bad_crc_1031"):
        assert kind in out


@needs_arm
def test_the_size_table_in_the_docs_is_what_the_report_prints(capsys):
    assert firmware_size.main([]) == 0
    doc = (build.SRC_DIR.parents[1] / "docs" / "firmware.md").read_text()
    for line in capsys.readouterr().out.splitlines():
        target, rest = line.split(": ", 1)
        f = dict(kv.split("=") for kv in rest.split() if kv.count("=") == 1)
        row = f"| {target} | {f['.text']} | {f['.data']} | {f['.bss']} |"
        assert row in doc, f"docs/firmware.md size table is stale: want a row starting {row!r}"
