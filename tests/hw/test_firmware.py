"""The reference firmware, proved two ways: its portable C core replays the Python driver's
test vectors byte for byte (host gcc), and the whole Mega 2560 image builds for the AVR with
warnings as errors (Debian gcc-avr + arduino-core-avr). Build outputs go to a temp dir."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from hw import vectors
from hw.firmware import build

needs_gcc = pytest.mark.skipif(
    shutil.which("gcc") is None, reason="gcc not installed (Debian package gcc)"
)


@pytest.fixture(scope="module")
def harness(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return build.build_host_harness(tmp_path_factory.mktemp("fw-host"))


@needs_gcc
def test_c_core_replays_the_python_vectors_byte_for_byte(harness: Path) -> None:
    proc = build.run_host_harness(harness, vectors.VECTOR_FILE)
    assert proc.returncode == 0, proc.stderr
    # Same number of checks as the Python replay: nothing skipped on either side.
    n_python = vectors.check(vectors.VECTOR_FILE.read_text())
    assert proc.stdout.strip() == f"OK {n_python} checks"


@needs_gcc
@pytest.mark.parametrize("record", ["expect data=a55a", "decode ", "state output=0x3f"])
def test_c_harness_fails_on_a_changed_vector(harness: Path, tmp_path: Path, record: str) -> None:
    lines = vectors.VECTOR_FILE.read_text().splitlines()
    k = next(i for i, line in enumerate(lines) if line.startswith(record))
    if record.startswith("decode"):
        lines[k] = lines[k].replace("crc_errors=", "crc_errors=9", 1)
    elif record.startswith("state"):
        lines[k] = lines[k].replace("output=0x3f", "output=0x40", 1)
    else:
        lines[k] = lines[k][:-1] + ("0" if lines[k][-1] != "0" else "1")
    bad = tmp_path / "bad.txt"
    bad.write_text("\n".join(lines) + "\n")
    proc = build.run_host_harness(harness, bad)
    assert proc.returncode == 1
    assert f"vector line {k + 1}" in proc.stderr


@pytest.mark.slow
def test_firmware_builds_for_the_mega_2560_with_warnings_as_errors(tmp_path: Path) -> None:
    why = build.avr_toolchain_missing()
    if why:
        pytest.skip(why)
    image = build.build_avr(tmp_path)
    assert image.hex.read_text().startswith(":")  # Intel HEX
    assert 4_000 < image.flash_bytes < build.AVR_FLASH_BYTES
    assert image.ram_bytes < build.AVR_RAM_BYTES // 2  # leaves half the RAM to the stack
