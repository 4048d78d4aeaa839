"""`cf-bench fuzz`: libFuzzer on the generated controller's step, under AddressSanitizer and
UndefinedBehaviorSanitizer.

    cf-bench fuzz [--runs 10000000] [--max-len 256] [--seed 1] [--c-dir DIR] [--json FILE]

The target (``runtime/assets/firmware/checks/fuzz_step.c``) reads each input as a drive (the
options, then 16 bytes per period: three floats as raw bits, the flags, any fault code, a
reset) and aborts on any sanitizer report or any breach of the step's contract (the command
finite and bounded, a known mode and reason, NULL arguments refused). Built with clang
(``-fsanitize=fuzzer,address,undefined -fno-sanitize-recover=all -ffp-contract=off``).
Prints the inputs run, the time, the rate and whether anything was found (a finding: exit 1,
its input kept in the work folder, which is printed).
"""

from __future__ import annotations

import argparse
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from runtime.common.assets_path import asset_path
from runtime.common.atomic import write_json_atomic
from runtime.common.output_paths import check_outputs
from runtime.controllers.c_policy import source_files

CLANG = "clang"
FUZZ_TARGET = "fuzz_step.c"
FUZZ_FLAGS = ("-g", "-O1", "-ffp-contract=off", "-fsanitize=fuzzer,address,undefined", "-fno-sanitize-recover=all")
TARGET_RUNS = 10_000_000


class FuzzError(RuntimeError):
    pass


def build_fuzzer(c_dir: str | Path | None, out: Path) -> Path:
    header, source = source_files(c_dir)
    cc = shutil.which(CLANG)
    if cc is None:
        raise FuzzError("clang not found: install clang (Debian/Ubuntu: apt-get install clang libclang-rt-14-dev)")
    exe = out / "fuzz_step"
    res = subprocess.run([cc, *FUZZ_FLAGS, "-I", str(header.parent), str(asset_path("firmware") / "checks" / FUZZ_TARGET),
                          str(source), "-o", str(exe)], capture_output=True, text=True, timeout=600)
    if res.returncode != 0:
        raise FuzzError(f"the fuzz target does not build: {(res.stderr.strip().splitlines() or ['?'])[0]}")
    return exe


def fuzz(c_dir: str | Path | None, runs: int, max_len: int, seed: int, work: Path) -> dict[str, Any]:
    exe = build_fuzzer(c_dir, work)
    corpus = work / "corpus"
    corpus.mkdir(exist_ok=True)
    t0 = time.perf_counter()
    log_path = work / "fuzz.log"  # libFuzzer's progress lines, readable while it runs
    with open(log_path, "w") as log_file:
        res = subprocess.run([str(exe), f"-runs={runs}", f"-max_len={max_len}", f"-seed={seed}", "-print_final_stats=1",
                              f"-artifact_prefix={work}/", str(corpus)], stdout=log_file, stderr=subprocess.STDOUT)
    wall = time.perf_counter() - t0
    log = log_path.read_text(errors="replace")
    done = re.search(r"Done (\d+) runs in (\d+) second", log)
    cov = re.findall(r"cov: (\d+)", log)
    findings = sorted(str(p) for p in work.glob("crash-*")) + sorted(str(p) for p in work.glob("leak-*"))
    return {"runs": int(done.group(1)) if done else None, "wall_s": round(wall, 1),
            "inputs_per_s": round(int(done.group(1)) / wall, 1) if done else None, "max_len": max_len, "seed": seed,
            "exit_status": res.returncode, "findings": findings, "edges_covered": int(cov[-1]) if cov else None,
            "corpus_inputs": len(list(corpus.iterdir())), "work_dir": str(work),
            "last_lines": log.strip().splitlines()[-3:] if res.returncode else []}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="cf-bench fuzz", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--runs", type=int, default=TARGET_RUNS, help=f"inputs to run (default {TARGET_RUNS})")
    p.add_argument("--max-len", type=int, default=256, help="longest input in bytes (default 256: 15 periods)")
    p.add_argument("--seed", type=int, default=1, help="libFuzzer's seed (default 1)")
    p.add_argument("--c-dir", type=Path, default=None, help="the generated C (default: runtime/assets/c)")
    p.add_argument("--work-dir", type=Path, default=None, help="keep the corpus, findings and libFuzzer's log "
                                                                "(fuzz.log) here (default: a temporary folder, kept "
                                                                "only on a finding)")
    p.add_argument("--json", type=Path, default=None, help="also write the figures to this JSON file")
    args = p.parse_args(argv)
    if args.runs < 1 or args.max_len < 17:
        print("cf-bench fuzz: error: need --runs >= 1 and --max-len >= 17 (one period)", file=sys.stderr)
        return 2
    check_outputs({"--json": args.json})
    work = args.work_dir or Path(tempfile.mkdtemp(prefix="cf-fuzz-"))
    work.mkdir(parents=True, exist_ok=True)
    try:
        r = fuzz(args.c_dir, args.runs, args.max_len, args.seed, work)
    except FuzzError as exc:
        print(f"cf-bench fuzz: error: {exc}", file=sys.stderr)
        return 2
    found = bool(r["findings"]) or r["exit_status"] != 0
    print(f"libFuzzer + ASan + UBSan on cf_controller_step: {r['runs']} inputs in {r['wall_s']} s "
          f"({r['inputs_per_s']} inputs/s, max {args.max_len} bytes, seed {args.seed}); edges covered "
          f"{r['edges_covered']}, corpus {r['corpus_inputs']} inputs; findings: "
          f"{', '.join(r['findings']) or ('exit ' + str(r['exit_status']) if found else 'none')}")
    if args.json:
        write_json_atomic(args.json, r, indent=2)
    if not found and args.work_dir is None:
        shutil.rmtree(work, ignore_errors=True)
    return 1 if found else 0


if __name__ == "__main__":
    sys.exit(main())
