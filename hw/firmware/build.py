"""Build helpers for the reference firmware: the host vector harness (gcc) and the AVR image.

    python -m hw.firmware.build host [--out DIR]   # build + run the vector harness
    python -m hw.firmware.build avr  [--out DIR]   # build the Mega 2560 firmware (.elf/.hex)

Both treat warnings as errors in the project's own sources. The AVR build compiles Debian's
``arduino-core-avr`` (cores/arduino + variants/mega) into an archive, like the Arduino IDE,
then links the sketch, the portable core and board constants against it.

Debian/Ubuntu packages: ``gcc`` (host harness) and ``gcc-avr avr-libc arduino-core-avr``
(AVR build). Outputs go to ``hw/firmware/build/`` (git-ignored) unless ``--out`` is given.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import os
import re
import shutil
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

__all__ = [
    "FIRMWARE_DIR",
    "VECTOR_FILE",
    "ARDUINO_AVR",
    "AvrBuild",
    "BuildError",
    "avr_toolchain_missing",
    "build_host_harness",
    "run_host_harness",
    "build_avr",
    "main",
]

FIRMWARE_DIR = Path(__file__).resolve().parent
SRC = FIRMWARE_DIR / "src"
BOARD = FIRMWARE_DIR / "flexlink_mega"
HOST = FIRMWARE_DIR / "host"
VECTOR_FILE = FIRMWARE_DIR / "vectors" / "flexlink_v1.txt"
DEFAULT_OUT = FIRMWARE_DIR / "build"
ARDUINO_AVR = Path(os.environ.get("ARDUINO_AVR_DIR", "/usr/share/arduino/hardware/arduino/avr"))

PORTABLE_C = (SRC / "flexlink_proto.c", SRC / "flexlink_device.c", BOARD / "board_config.c")
HOST_WARNINGS = ("-Wall", "-Wextra", "-Werror", "-pedantic", "-Wshadow", "-Wconversion")
AVR_MCU = "atmega2560"
AVR_DEFINES = (
    f"-mmcu={AVR_MCU}",
    "-DF_CPU=16000000L",
    "-DARDUINO=10807",
    "-DARDUINO_AVR_MEGA2560",
    "-DARDUINO_ARCH_AVR",
    "-DSERIAL_TX_BUFFER_SIZE=256",  # a whole CAPABILITIES frame fits the UART buffer
    "-DSERIAL_RX_BUFFER_SIZE=128",
)
AVR_FLASH_BYTES = 253_952  # usable with the stock bootloader (boards.txt)
AVR_RAM_BYTES = 8192


class BuildError(RuntimeError):
    """A compiler or linker failed; the message holds its command and output."""


def _run(cmd: list[str], cwd: Path | None = None) -> subprocess.CompletedProcess[str]:
    proc = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        raise BuildError(f"{' '.join(cmd)}\n{proc.stdout}{proc.stderr}")
    return proc


# --- host harness ----------------------------------------------------------------------------
def build_host_harness(out_dir: Path = DEFAULT_OUT, cc: str | None = None) -> Path:
    """Compile ``host/vector_test.c`` with the portable core for this machine; returns the exe."""
    cc = cc or shutil.which("gcc") or shutil.which("cc")
    if cc is None:
        raise BuildError("no C compiler (install the Debian package gcc)")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    exe = out_dir / "vector_test"
    _run(
        [
            cc,
            "-std=c99",
            *HOST_WARNINGS,
            "-O2",
            f"-I{SRC}",
            f"-I{BOARD}",
            *(str(p) for p in PORTABLE_C),
            str(HOST / "vector_test.c"),
            "-o",
            str(exe),
        ]
    )
    return exe


def run_host_harness(exe: Path, vectors: Path = VECTOR_FILE) -> subprocess.CompletedProcess[str]:
    """Run the harness on a vector file (does not raise on a mismatch: check returncode)."""
    return subprocess.run(
        [str(exe), str(vectors)], capture_output=True, text=True, check=False, timeout=60
    )


# --- AVR firmware ----------------------------------------------------------------------------
def avr_toolchain_missing() -> str | None:
    """Why the AVR build cannot run here (None when it can)."""
    for tool in ("avr-gcc", "avr-g++", "avr-ar", "avr-objcopy", "avr-size"):
        if shutil.which(tool) is None:
            return f"{tool} not found (install the Debian packages gcc-avr and avr-libc)"
    if not (ARDUINO_AVR / "cores" / "arduino" / "Arduino.h").is_file():
        return f"Arduino AVR core not found under {ARDUINO_AVR} (install arduino-core-avr)"
    if not (ARDUINO_AVR / "variants" / "mega" / "pins_arduino.h").is_file():
        return f"Arduino Mega variant not found under {ARDUINO_AVR}/variants/mega"
    return None


@dataclass(frozen=True)
class AvrBuild:
    elf: Path
    hex: Path
    text_bytes: int  # flash: code + constants
    data_bytes: int  # initialised RAM (also stored in flash)
    bss_bytes: int  # zeroed RAM

    @property
    def flash_bytes(self) -> int:
        return self.text_bytes + self.data_bytes

    @property
    def ram_bytes(self) -> int:
        return self.data_bytes + self.bss_bytes


def _compile_many(jobs: list[list[str]]) -> None:
    workers = max(1, min(4, os.cpu_count() or 1))
    with concurrent.futures.ThreadPoolExecutor(workers) as pool:
        for fut in [pool.submit(_run, cmd) for cmd in jobs]:
            fut.result()


def build_avr(out_dir: Path = DEFAULT_OUT) -> AvrBuild:
    """Build the Mega 2560 firmware with warnings as errors; returns the image and its sizes.

    The project's sources get ``-Wall -Wextra -Werror`` (C also ``-pedantic``). The Arduino
    core is compiled with ``-Werror`` at the compiler's default warning level (the IDE builds
    it with ``-w``; it is not ours to fix and is not ``-Wextra`` clean).
    """
    why = avr_toolchain_missing()
    if why:
        raise BuildError(why)
    out_dir = Path(out_dir) / "avr"
    core_out = out_dir / "core"
    core_out.mkdir(parents=True, exist_ok=True)
    core_dir = ARDUINO_AVR / "cores" / "arduino"
    variant = ARDUINO_AVR / "variants" / "mega"
    includes = [f"-I{core_dir}", f"-I{variant}", f"-I{SRC}", f"-I{BOARD}"]
    common = [*AVR_DEFINES, "-Os", "-ffunction-sections", "-fdata-sections", *includes]
    cxx = [
        "avr-g++",
        *common,
        "-std=gnu++11",
        "-fno-exceptions",
        "-fno-threadsafe-statics",
        # GCC 5's <float.h> defines DECIMAL_DIG for C99 only, not C++11 (fixed in GCC 7);
        # Debian's core 1.8.7 (WString.cpp) needs it: give it the value GCC 7 would.
        "-DDECIMAL_DIG=__DECIMAL_DIG__",
    ]
    cc = ["avr-gcc", *common]
    ours_c = ["-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic"]
    ours_cxx = ["-Wall", "-Wextra", "-Werror"]

    # 1. The Arduino core as an archive (only referenced objects get linked).
    core_jobs, core_objs = [], []
    for src in sorted(core_dir.iterdir()):
        obj = core_out / (src.name + ".o")
        if src.suffix == ".c":
            core_jobs.append([*cc, "-std=gnu11", "-Werror", "-c", str(src), "-o", str(obj)])
        elif src.suffix == ".cpp":
            core_jobs.append([*cxx, "-Werror", "-c", str(src), "-o", str(obj)])
        elif src.suffix == ".S":
            core_jobs.append(
                [*cc, "-x", "assembler-with-cpp", "-Werror", "-c", str(src), "-o", str(obj)]
            )
        else:
            continue
        core_objs.append(obj)
    # 2. Our sources, warnings as errors.
    our_jobs, our_objs = [], []
    for src in PORTABLE_C:
        obj = out_dir / (src.stem + ".o")
        our_jobs.append([*cc, *ours_c, "-c", str(src), "-o", str(obj)])
        our_objs.append(obj)
    sketch = BOARD / "flexlink_mega.ino"
    sketch_obj = out_dir / "flexlink_mega.o"
    our_jobs.append([*cxx, *ours_cxx, "-x", "c++", "-c", str(sketch), "-o", str(sketch_obj)])
    our_objs.append(sketch_obj)
    _compile_many(core_jobs + our_jobs)

    archive = out_dir / "core.a"
    archive.unlink(missing_ok=True)
    _run(["avr-ar", "rcs", str(archive), *(str(o) for o in core_objs)])
    elf = out_dir / "flexlink_mega.elf"
    _run(
        [
            "avr-gcc",
            f"-mmcu={AVR_MCU}",
            "-Os",
            "-Wl,--gc-sections",
            "-Wl,--fatal-warnings",
            *(str(o) for o in our_objs),
            str(archive),
            "-lm",
            "-o",
            str(elf),
        ]
    )
    hex_path = out_dir / "flexlink_mega.hex"
    _run(["avr-objcopy", "-O", "ihex", "-R", ".eeprom", str(elf), str(hex_path)])
    sizes = _section_sizes(_run(["avr-size", "-A", str(elf)]).stdout)
    build = AvrBuild(
        elf=elf,
        hex=hex_path,
        text_bytes=sizes.get(".text", 0),
        data_bytes=sizes.get(".data", 0),
        bss_bytes=sizes.get(".bss", 0),
    )
    if build.flash_bytes > AVR_FLASH_BYTES:
        raise BuildError(f"firmware needs {build.flash_bytes} B of flash > {AVR_FLASH_BYTES}")
    if build.ram_bytes > AVR_RAM_BYTES // 2:
        raise BuildError(f"static RAM {build.ram_bytes} B leaves too little stack of 8 KiB")
    return build


def _section_sizes(text: str) -> dict[str, int]:
    out = {}
    for line in text.splitlines():
        m = re.match(r"^(\.\w+)\s+(\d+)\s+\d+", line)
        if m:
            out[m.group(1)] = int(m.group(2))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m hw.firmware.build", description=__doc__)
    ap.add_argument("target", choices=("host", "avr"))
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT)
    args = ap.parse_args(argv)
    try:
        if args.target == "host":
            exe = build_host_harness(args.out)
            proc = run_host_harness(exe)
            sys.stdout.write(proc.stdout)
            sys.stderr.write(proc.stderr)
            return proc.returncode
        b = build_avr(args.out)
        print(f"{b.hex}: flash {b.flash_bytes} B, RAM {b.ram_bytes} B (static)")
        return 0
    except BuildError as exc:
        print(exc, file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
