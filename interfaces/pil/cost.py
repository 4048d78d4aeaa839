"""A cycles estimate of ``cf_controller_step`` on a Cortex-M4F, from the instructions the
firmware actually executes.

QEMU counts instructions, not cycles. To estimate cycles, the firmware runs a few periods
under ``qemu-system-arm -singlestep -d exec,nochain`` (one log line per instruction
executed, with its address); the addresses inside the controller's functions (from the
ELF's symbols of ``cf_controller.c``) are matched to ``arm-none-eabi-objdump``'s
disassembly, and each instruction is charged its Cortex-M4 cycle count (Arm Cortex-M4 TRM,
"Processor instruction timings", and the FPU's "FPU instruction set" table), with
zero-wait-state memory (the AN386's SSRAM) and a taken branch as 1 + 2 cycles (the
pipeline refill, P = 1..3 in the TRM, its middle value). It is an estimate: no
wait states, no write-buffer stalls, and register-dependency stalls of the FPU ignored.
"""

from __future__ import annotations

import re
import shutil
import subprocess
import tempfile
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

from interfaces.pil import device as dev

TAKEN_BRANCH_CYCLES = 3
"""1 + P, P (pipeline refill) 1..3 by the TRM: its middle value."""
CYCLES = (
    (re.compile(r"^v?(push|pop|ldm|stm|vpush|vpop|vldm|vstm)"), "list"),  # 1 + N registers
    (re.compile(r"^(vdiv|vsqrt)"), 14),
    (re.compile(r"^(sdiv|udiv)"), 12),  # 2..12 by the operands: the worst
    (re.compile(r"^(vmla|vmls|vnmla|vnmls|vfma|vfms)"), 3),
    (re.compile(r"^(ldrd|strd)"), 3),
    (re.compile(r"^(ldr|str|vldr|vstr|ldrb|strb|ldrh|strh|ldrsb|ldrsh)"), 2),
    (re.compile(r"^(mla|mls|smull|umull|smlal|umlal)"), 2),
    (re.compile(r"^vmov"), 1),
)
_BRANCH = re.compile(r"^(b|bl|bx|blx|cbz|cbnz)(eq|ne|cs|cc|hs|lo|mi|pl|vs|vc|hi|ls|ge|lt|gt|le|al)?(\.[nw])?$")


@dataclass(frozen=True)
class CycleEstimate:
    periods: int
    instructions_per_period: float
    cycles_per_period: float
    by_class: dict[str, int]

    @property
    def cycles_per_instruction(self) -> float:
        return self.cycles_per_period / self.instructions_per_period


def controller_ranges(elf: Path, names: set[str]) -> list[tuple[int, int]]:
    out = subprocess.run(["arm-none-eabi-nm", "-S", "--defined-only", str(elf)], capture_output=True, text=True,
                         check=True, timeout=60).stdout
    ranges = []
    for line in out.splitlines():
        p = line.split()
        if len(p) == 4 and p[2] in "tT" and p[3] in names:
            start = int(p[0], 16) & ~1
            ranges.append((start, start + int(p[1], 16)))
    return ranges


def disassembly(elf: Path) -> dict[int, tuple[int, str, str]]:
    """address -> (size in bytes, mnemonic, operands)."""
    out = subprocess.run(["arm-none-eabi-objdump", "-d", "--no-show-raw-insn", str(elf)], capture_output=True,
                         text=True, check=True, timeout=60).stdout
    rows = []
    for line in out.splitlines():
        m = re.match(r"^\s+([0-9a-f]+):\s+(\S+)\s*(.*)$", line)
        if m:
            rows.append((int(m.group(1), 16), m.group(2), m.group(3)))
    table = {}
    for (a, mn, ops), nxt in zip(rows, rows[1:] + [(rows[-1][0] + 2, "", "")]):
        table[a] = (nxt[0] - a, mn, ops)
    return table


def charge(mnemonic: str, operands: str, taken: bool) -> tuple[str, int]:
    if _BRANCH.match(mnemonic):
        return ("branch taken" if taken else "branch not taken"), (TAKEN_BRANCH_CYCLES if taken else 1)
    for pattern, cycles in CYCLES:
        if pattern.match(mnemonic):
            if cycles == "list":
                regs = operands[operands.find("{") + 1:operands.find("}")]
                n = sum(_span(r) for r in regs.split(",") if r.strip())
                return "load/store multiple", 1 + n
            return pattern.pattern.strip("^()").split("|")[0], int(cycles)
    if taken:  # an instruction that writes the pc (ldr pc, pop {pc} are above): a branch
        return "branch taken", TAKEN_BRANCH_CYCLES
    return ("fpu" if mnemonic.startswith("v") else "alu"), 1


def _span(reg: str) -> int:
    reg = reg.strip()
    if "-" in reg:
        a, b = reg.split("-")
        return int(re.sub(r"\D", "", b)) - int(re.sub(r"\D", "", a)) + 1
    return 1


def estimate_cycles(elf: Path, controller_functions: set[str], frames: list[bytes], timeout_s: float = 120.0
                    ) -> CycleEstimate:
    """Run ``frames`` (CF_SENSOR bytes, one per period) through the firmware under an instruction
    trace and charge each controller instruction its cycles."""
    if not shutil.which("arm-none-eabi-objdump"):
        raise dev.DeviceError("arm-none-eabi-objdump not found: install binutils-arm-none-eabi")
    ranges = controller_ranges(elf, controller_functions)
    table = disassembly(elf)
    with tempfile.TemporaryDirectory() as tmp:
        log = Path(tmp) / "exec.log"
        extra = ["-singlestep", "-d", "exec,nochain", "-D", str(log)]
        with dev.QemuDevice(elf, timeout_s=timeout_s, extra_args=extra) as d:
            d.reset()
            for f in frames:
                d.period(f)
        pcs = [int(m.group(1), 16) for m in re.finditer(r"Trace \d+: \S+ \[[0-9a-f]+/([0-9a-f]+)/", log.read_text())]
    inside = [any(a <= pc < b for a, b in ranges) for pc in pcs]
    classes: Counter[str] = Counter()
    cycles = n = 0
    for i, pc in enumerate(pcs):
        if not inside[i] or pc not in table:
            continue
        size, mn, ops = table[pc]
        nxt = pcs[i + 1] if i + 1 < len(pcs) else pc + size
        what, c = charge(mn, ops, nxt != pc + size)
        classes[what] += 1
        cycles += c
        n += 1
    periods = max(1, len(frames))
    return CycleEstimate(len(frames), n / periods, cycles / periods, dict(classes))
