"""`cf-bench`: benchmarks that print figures and ratios (the test suite runs each only in a tiny configuration).

    cf-bench train      the population trainer (K = 1, 16, 64) against Stable-Baselines3, env steps/s
    cf-bench quality    the learned controllers against the bars and the goal (classical controllers)
    cf-bench inference  onnxruntime against the torch actor, per-call latency
    cf-bench runtime    the 10 Hz loop on the virtual CAN bus, jitter and compute time
    cf-bench memory     peak RSS of cf-calibrate and cf-eval with one 1e5-step event added
    cf-bench c          the generated C controller's step time beside onnxruntime, and its Cortex-M4 sizes
    cf-bench fuzz       libFuzzer with AddressSanitizer and UBSan on the generated C controller's step
    cf-bench can-attacks  hostile CAN input against the CAN source, before/after any change
    cf-bench soak       hours of simulated driving over the CAN path, missed steps and memory
    cf-bench codegen-fuzz  hostile model metadata against the C generator (hypothesis, 10^4 examples)
    cf-bench mutation   mutants of the safety core against each module's own tests, surviving mutants
    cf-bench string-frontier  the lowest NGSIM minimum-TTC share of a string-stable constant-time-gap law per time gap
"""

from __future__ import annotations

import argparse
import importlib
import sys

from runtime.common.command_main import run_command

SUBCOMMANDS = {
    "train": ("train.bench.training", "population DDPG trainer at K = 1, 16, 64 vs Stable-Baselines3, env steps per second"),
    "quality": ("train.bench.quality", "learned controllers vs the quality bars and the goal (test split)"),
    "inference": ("train.bench.inference", "policy inference: onnxruntime vs torch, one-state latency and batch throughput"),
    "runtime": ("train.bench.runtime_loop", "runtime loop: real-time jitter, compute time, overruns, replay steps/s"),
    "memory": ("train.bench.memory", "peak RSS of cf-calibrate and cf-eval, NGSIM events with and without a long one"),
    "c": ("train.bench.c_controller", "generated C controller: step time inside C vs onnxruntime act_one, Cortex-M4 sizes"),
    "fuzz": ("train.bench.fuzz", "libFuzzer + ASan + UBSan on the generated C controller's step, 10^7 inputs"),
    "can-attacks": ("train.bench.can_attacks", "hostile CAN input: queued, flooded, replayed frames, impossible losses"),
    "soak": ("train.bench.soak", "24 h of simulated driving over the CAN path: missed steps, memory growth"),
    "codegen-fuzz": ("train.bench.codegen_fuzz", "C generator vs hostile model metadata: refused or same C tokens"),
    "mutation": ("train.bench.mutation", "mutants of the safety core against each module's own tests: survivors"),
    "string-frontier": ("train.bench.string_frontier",
                        "string-stable constant-time-gap laws: the lowest NGSIM minimum-TTC share per time gap"),
}


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = argparse.ArgumentParser(prog="cf-bench", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("benchmark", choices=sorted(SUBCOMMANDS), help="which benchmark to run")
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in SUBCOMMANDS:
        parser.parse_args(argv[:1])
        return 2
    module = importlib.import_module(SUBCOMMANDS[argv[0]][0])
    # each benchmark checks its --json first (runtime.common.output_paths); here: SIGTERM/SIGHUP like Ctrl-C, and an
    # unwritable output or a full disk as one line with status 2
    return run_command(f"cf-bench {argv[0]}", lambda: module.main(argv[1:]))


if __name__ == "__main__":
    sys.exit(main())
