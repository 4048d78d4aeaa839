"""`cf-bench inference`: the exported policy under onnxruntime against the same actor in torch.

    cf-bench inference [--model FILE.onnx] [--calls N] [--json FILE]

Both sides run the same weights: the torch actor is rebuilt from the ONNX model's own
initializers (so no checkpoint is needed and the comparison cannot drift), on one
thread each (``torch.set_num_threads(1)``; the policy's session has one intra- and one
inter-op thread). Figures:

* one-state latency, p50 and p99 in microseconds, of the call the 10 Hz runtime makes:
  ``OnnxPolicy.act_one`` (preallocated, IOBinding) against the torch actor on a
  preallocated (1, 3) tensor under ``torch.inference_mode``, each call timed alone
  with ``time.perf_counter_ns``; for reference, also ``OnnxPolicy.act`` (session.run
  with a feed dict) on one row and ``IdmController.act_one``;
* batch-of-1000 throughput in states per second, both sides.

Target: one-state onnxruntime p99 <= 50 us. The figures depend on the machine
and on what else runs on it; run it on a quiet machine.
"""

from __future__ import annotations

import argparse
import platform
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from runtime.common.atomic import write_json_atomic
from runtime.common.output_paths import check_outputs

TARGET_P99_US = 50.0


def torch_actor_from_onnx(path: Path):
    """train.rl.networks.Actor with the weights stored in an exported model."""
    import onnx

    from train.export.weights import ActorWeights, WeightsError

    try:
        return ActorWeights.from_onnx(onnx.load(str(path)), str(path)).to_actor()
    except WeightsError as exc:
        raise ValueError(str(exc)) from None


def _latencies_us(fn, states: np.ndarray, warmup: int) -> np.ndarray:
    """Time each call fn(spacing, speed, rel_speed) on its own, in microseconds."""
    rows = [tuple(map(float, r)) for r in states]  # Python floats, as the runtime passes them
    for r in rows[:warmup]:
        fn(*r)
    out = np.empty(len(rows))
    clock = time.perf_counter_ns
    for i, (s, v, dv) in enumerate(rows):
        t0 = clock()
        fn(s, v, dv)
        out[i] = clock() - t0
    return out / 1000.0


def _throughput(fn, batch: np.ndarray, seconds: float) -> float:
    fn(batch)
    reps, t0 = 0, time.perf_counter()
    while (elapsed := time.perf_counter() - t0) < seconds:
        fn(batch)
        reps += 1
    return reps * len(batch) / elapsed


def run_benchmark(model: Path, calls: int = 20000, warmup: int = 2000, batch: int = 1000,
                  seconds: float = 2.0, seed: int = 0) -> dict[str, Any]:
    import onnxruntime as ort
    import torch

    from runtime.controllers.idm import IdmController
    from runtime.controllers.onnx_policy import OnnxPolicy

    torch.set_num_threads(1)
    policy = OnnxPolicy(model)
    actor = torch_actor_from_onnx(model)
    rng = np.random.default_rng(seed)
    states = rng.uniform([2.0, 0.0, -5.0], [80.0, 30.0, 5.0], size=(calls, 3)).astype(np.float32)

    buf = np.zeros((1, 3), dtype=np.float32)
    tbuf = torch.from_numpy(buf)  # shares buf's memory: filling buf fills the tensor

    def torch_one(s: float, v: float, dv: float) -> float:
        buf[0, 0], buf[0, 1], buf[0, 2] = s, v, dv
        with torch.inference_mode():
            return float(actor(tbuf)[0, 0])

    def onnx_run_one(s: float, v: float, dv: float) -> float:
        return float(policy.act(np.array([[s, v, dv]], dtype=np.float32))[0])

    idm = IdmController()
    lat = {
        "onnx": _latencies_us(policy.act_one, states, warmup),
        "torch": _latencies_us(torch_one, states, warmup),
        "onnx_run": _latencies_us(onnx_run_one, states, warmup),
        "idm": _latencies_us(idm.act_one, states, warmup),
    }
    big = rng.uniform([0.0, 0.0, -20.0], [200.0, 40.0, 20.0], size=(batch, 3)).astype(np.float32)

    def torch_batch(x: np.ndarray) -> np.ndarray:
        with torch.inference_mode():
            return actor(torch.from_numpy(x)).numpy()

    # the same outputs, so both sides computed the same thing (to float32 rounding: the two
    # evaluate in float32 in different orders, see train.export.parity)
    with torch.inference_mode():
        diff = float(np.abs(policy.act(big) - actor(torch.from_numpy(big)).numpy().ravel()).max())
    out: dict[str, Any] = {}
    for name, v in lat.items():
        out[f"{name}_p50_us"] = float(np.percentile(v, 50))
        out[f"{name}_p99_us"] = float(np.percentile(v, 99))
        out[f"{name}_max_us"] = float(v.max())
    out.update({
        "onnx_batch1000_states_per_s": _throughput(policy.act, big, seconds),
        "torch_batch1000_states_per_s": _throughput(torch_batch, big, seconds),
        "batch_size": batch,
        "calls": calls,
        "max_abs_diff_mps2": diff,
        "target_onnx_p99_us": TARGET_P99_US,
        "model": str(model),
        "model_sha256": policy.model_sha256,
        "onnxruntime_version": ort.__version__,
        "torch_version": torch.__version__,
        "machine": f"{platform.machine()} {platform.processor() or ''}".strip(),
        "python": platform.python_version(),
    })
    out["torch_over_onnx_p50"] = out["torch_p50_us"] / out["onnx_p50_us"]
    out["onnx_over_torch_batch1000"] = out["onnx_batch1000_states_per_s"] / out["torch_batch1000_states_per_s"]
    out["meets_target"] = out["onnx_p99_us"] <= TARGET_P99_US
    return out


def main(argv: list[str] | None = None) -> int:
    from runtime.controllers.onnx_policy import PolicyLoadError, default_model_path

    p = argparse.ArgumentParser(prog="cf-bench inference", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", type=Path, default=None, help="exported ONNX model (default: the shipped one)")
    p.add_argument("--calls", type=int, default=20000, help="one-state calls timed per variant (default 20000)")
    p.add_argument("--warmup", type=int, default=2000, help="untimed calls before timing (default 2000)")
    p.add_argument("--seconds", type=float, default=2.0,
                   help="seconds of repeated batch-of-1000 calls per side for the throughput (default 2)")
    p.add_argument("--json", type=Path, default=None, help="also write the figures to this JSON file")
    args = p.parse_args(argv)
    if args.calls < 100 or args.warmup < 0 or args.seconds <= 0:
        print("cf-bench inference: error: --calls must be >= 100, --warmup >= 0, --seconds > 0", file=sys.stderr)
        return 2
    model = args.model or default_model_path()
    check_outputs({"--json": args.json}, inputs={"--model": model})
    try:
        r = run_benchmark(model, args.calls, min(args.warmup, args.calls), seconds=args.seconds)
    except (PolicyLoadError, ValueError) as exc:
        print(f"cf-bench inference: error: {exc}", file=sys.stderr)
        return 2
    print(f"model {r['model']} (sha256 {r['model_sha256'][:16]}...), onnxruntime {r['onnxruntime_version']}, "
          f"torch {r['torch_version']}, one thread each, {r['calls']} one-state calls")
    print(f"{'one-state call':<44}{'p50 us':>9}{'p99 us':>9}{'max us':>9}")
    for key, label in (("onnx", "onnxruntime OnnxPolicy.act_one (IOBinding)"), ("torch", "torch actor, inference_mode"),
                       ("onnx_run", "onnxruntime OnnxPolicy.act, 1 row"), ("idm", "IDM act_one (reference)")):
        print(f"{label:<44}{r[key + '_p50_us']:>9.2f}{r[key + '_p99_us']:>9.2f}{r[key + '_max_us']:>9.1f}")
    print(f"torch / onnxruntime p50: {r['torch_over_onnx_p50']:.2f}x")
    print(f"batch of {r['batch_size']}: onnxruntime {r['onnx_batch1000_states_per_s']:.3g} states/s, "
          f"torch {r['torch_batch1000_states_per_s']:.3g} states/s ({r['onnx_over_torch_batch1000']:.2f}x)")
    print(f"target one-state p99 <= {TARGET_P99_US:.0f} us: {'met' if r['meets_target'] else 'NOT met'} "
          f"({r['onnx_p99_us']:.2f} us); max |onnx - torch float32| on the batch {r['max_abs_diff_mps2']:.2g} m/s^2")
    if args.json:
        write_json_atomic(args.json, r, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
