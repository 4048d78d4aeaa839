"""Build the PIL firmware: the generated controller, the firmware's own sources
(``runtime/assets/firmware``) and the generated ``cf_frames.h``, for QEMU's ``mps2-an386``
(Cortex-M4F) with ``arm-none-eabi-gcc`` and picolibc, hard float, no heap, its own linker
script and start-up code. The build is cached by the sources' and the compiler's hash.

Flash and RAM come from the ELF's sections (``arm-none-eabi-size -A``): flash = the code,
constants and exception tables (``.text``, ``.ARM.exidx``) plus the initial values of
``.data``; RAM = ``.data`` + ``.bss`` (the controller's ``cf_state`` and the firmware's
receiver live there) + the reserved ``.stack``.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path

from interfaces.pil.link import frames_header
from runtime.common.assets_path import asset_path
from runtime.controllers.c_policy import HEADER, SOURCE, cache_dir, source_files

CC = "arm-none-eabi-gcc"
SIZE = "arm-none-eabi-size"
NM = "arm-none-eabi-nm"
PICOLIBC_SPECS = "picolibc.specs"
CPU_FLAGS = ("-mcpu=cortex-m4", "-mthumb", "-mfpu=fpv4-sp-d16", "-mfloat-abi=hard")
"""The Cortex-M4F of the AN386 image: single-precision FPU, hard-float calling convention."""
C_FLAGS = ("-std=c99", "-O2", "-ffp-contract=off", "-Wall", "-Wextra", "-Werror", "-ffunction-sections",
           "-fdata-sections", "-ffreestanding")
"""-ffp-contract=off: the controller's contract (no fused multiply-add, the same bits as every other build)."""
LINK_FLAGS = ("-nostartfiles", "-Wl,--gc-sections")
LINKER_SCRIPT = "mps2_an386.ld"
FIRMWARE_SOURCES = ("startup.c", "pil_main.c")
FIRMWARE_HEADERS = ("board.h", "firmware.h")
FLASH_SECTIONS = (".text", ".ARM.exidx", ".data")
RAM_SECTIONS = (".data", ".bss", ".stack")


class FirmwareBuildError(RuntimeError):
    """The firmware cannot be built; the message says why and what to install."""


def firmware_dir() -> Path:
    return asset_path("firmware")


def require(tool: str) -> str:
    path = shutil.which(tool)
    if not path:
        raise FirmwareBuildError(f"{tool} not found: install gcc-arm-none-eabi and picolibc-arm-none-eabi "
                                 f"(Debian/Ubuntu: apt-get install gcc-arm-none-eabi picolibc-arm-none-eabi)")
    return path


@dataclass(frozen=True)
class Firmware:
    elf: Path
    sections: dict[str, int]
    """Section name -> size in bytes, from arm-none-eabi-size -A."""
    controller_functions: frozenset[str] = frozenset()
    """The functions of cf_controller.c (its object's text symbols): where the step's cost is counted."""

    @property
    def flash_bytes(self) -> int:
        return sum(self.sections.get(s, 0) for s in FLASH_SECTIONS)

    @property
    def ram_bytes(self) -> int:
        return sum(self.sections.get(s, 0) for s in RAM_SECTIONS)

    @property
    def stack_reserved_bytes(self) -> int:
        return self.sections.get(".stack", 0)


def section_sizes(elf: Path, size: str | None = None) -> dict[str, int]:
    """Section name -> bytes of an ELF or object file (``arm-none-eabi-size -A``)."""
    out = subprocess.run([size or require(SIZE), "-A", str(elf)], capture_output=True, text=True, timeout=60,
                         check=True)
    sizes: dict[str, int] = {}
    for line in out.stdout.splitlines():
        parts = line.split()
        if len(parts) >= 2 and parts[0].startswith(".") and parts[1].isdigit():
            sizes[parts[0]] = int(parts[1])
    return sizes


def has_picolibc(cc: str | None = None) -> bool:
    """Whether the compiler finds picolibc's specs file (gcc prints the bare name when it does not)."""
    cc = cc or shutil.which(CC)
    if not cc:
        return False
    out = subprocess.run([cc, f"-print-file-name={PICOLIBC_SPECS}"], capture_output=True, text=True, timeout=30)
    return out.stdout.strip() not in ("", PICOLIBC_SPECS)


def build_firmware(c_dir: str | Path | None = None, out_dir: str | Path | None = None) -> Firmware:
    """The firmware ELF for the generated C in ``c_dir`` (the shipped model's by default)."""
    header, source = source_files(c_dir)
    cc = require(CC)
    if not has_picolibc(cc):
        raise FirmwareBuildError(f"{PICOLIBC_SPECS} not found: install picolibc-arm-none-eabi (Debian/Ubuntu: apt-get "
                                 f"install picolibc-arm-none-eabi)")
    fw = firmware_dir()
    frames = frames_header().encode()
    version = subprocess.run([cc, "--version"], capture_output=True, text=True, timeout=30).stdout
    inputs = [header, source, *(fw / f for f in (*FIRMWARE_SOURCES, *FIRMWARE_HEADERS, LINKER_SCRIPT))]
    key = hashlib.sha256(b"\0".join([*(p.read_bytes() for p in inputs), frames, version.encode(),
                                     " ".join(CPU_FLAGS + C_FLAGS + LINK_FLAGS).encode()])).hexdigest()[:32]
    where = Path(out_dir) if out_dir is not None else cache_dir().parent / "firmware" / key
    elf = where / "cf_pil.elf"
    names = where / "controller_functions.txt"
    if elf.is_file() and names.is_file():
        return Firmware(elf, section_sizes(elf), frozenset(names.read_text().split()))
    where.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=where) as tmp:
        t = Path(tmp)
        (t / "cf_frames.h").write_bytes(frames)
        for f in (HEADER, SOURCE):
            shutil.copyfile(header.parent / f, t / f)
        cmd = [cc, *CPU_FLAGS, *C_FLAGS, f"--specs={PICOLIBC_SPECS}", *LINK_FLAGS, "-T", str(fw / LINKER_SCRIPT),
               "-I", str(t), "-I", str(fw), str(t / SOURCE), *(str(fw / f) for f in FIRMWARE_SOURCES),
               "-o", str(t / elf.name)]
        obj = t / "cf_controller.o"
        for step in (cmd, [cc, *CPU_FLAGS, *C_FLAGS, "-I", str(t), "-c", str(t / SOURCE), "-o", str(obj)]):
            out = subprocess.run(step, capture_output=True, text=True, timeout=300)
            if out.returncode != 0:
                first = (out.stderr.strip().splitlines() or ["(no message)"])[0]
                raise FirmwareBuildError(f"the PIL firmware does not build: {first}")
        nm = subprocess.run([require(NM), "--defined-only", str(obj)], capture_output=True, text=True, timeout=60,
                            check=True).stdout
        functions = sorted(p[2] for p in (line.split() for line in nm.splitlines()) if len(p) == 3 and p[1] in "tT")
        (t / names.name).write_text(" ".join(functions) + "\n")
        os.replace(t / names.name, names)
        os.replace(t / elf.name, elf)
    return Firmware(elf, section_sizes(elf), frozenset(functions))
