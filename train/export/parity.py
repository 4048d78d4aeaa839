"""Parity of an exported model against the torch actor evaluated in float64.

The reference is the actor's exact value (``copy.deepcopy(actor).double()``, the same
float32 weights widened exactly), not the float32 torch actor: far outside the operating
range the float32 evaluation of the same network is itself off its exact value by about
1.8e-5 m/s^2, so it measures the reference's rounding as much as the export's.

The float32 graph rounds after every operation, so each engine lands within a few 1e-5
of the exact value, and engines differ among themselves by their summation order. The
bound ``PARITY_TOL_MPS2`` holds for each of the three engines the tests run
(``ENGINES``: onnxruntime, onnx's reference evaluator, tract) over the same states:
every recorded state of the events plus ``PARITY_RANDOM_STATES`` states across and
beyond the operating range (``random_states``).
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from pathlib import Path

import numpy as np

PARITY_TOL_MPS2 = 2e-5
PARITY_RANDOM_STATES = 100_000
PARITY_SEED = 0
CHUNK = 65536

ENGINES = ("onnxruntime", "reference", "tract")
"""onnxruntime (the runtime's engine), onnx.reference.ReferenceEvaluator (the spec in
numpy), tract (an embedded Rust engine, PyPI ``tract``)."""


def random_states(n: int = PARITY_RANDOM_STATES, seed: int = PARITY_SEED) -> np.ndarray:
    """States across and beyond the operating range: gap 0-200 m, speed 0-40 m/s, relative
    speed -40..40 m/s, with exact zeros (zero gap, zero speed, zero relative speed) mixed in."""
    rng = np.random.default_rng(seed)
    s = rng.uniform([0.0, 0.0, -40.0], [200.0, 40.0, 40.0], size=(n, 3))
    k = n // 10
    s[:k, 1] = 0.0  # standing follower
    s[k:2 * k, 0] = 0.0  # zero gap
    s[2 * k:3 * k, 2] = 0.0  # equal speeds
    s[3 * k:4 * k] *= rng.uniform(0.0, 0.05, size=(k, 1))  # near the origin
    return s.astype(np.float32)


def event_states(events) -> np.ndarray:
    """Every recorded state (spacing, follower speed, relative speed) of the events."""
    return np.concatenate([e.matrix[:, :3] for e in events]).astype(np.float32)


def parity_states(events=None, n_random: int = PARITY_RANDOM_STATES) -> np.ndarray:
    """The parity check's states: the events' (when given), then the random ones."""
    rand = random_states(n_random)
    return rand if events is None else np.concatenate([event_states(events), rand])


def torch_reference(actor, states: np.ndarray, double: bool = True) -> np.ndarray:
    """The torch actor on ``states``, (N,) float64: evaluated in float64 (the reference), or
    as it is (float32) with ``double=False``."""
    import torch

    net = copy.deepcopy(actor).double().eval() if double else actor.eval()
    out = []
    with torch.no_grad():
        for i in range(0, len(states), CHUNK):
            x = torch.from_numpy(np.ascontiguousarray(states[i:i + CHUNK]))
            out.append(net(x.double() if double else x).numpy().astype(np.float64).reshape(-1))
    return np.concatenate(out) if out else np.zeros(0)


def _onnxruntime(model_path: Path) -> Callable[[np.ndarray], np.ndarray]:
    from runtime.controllers.onnx_policy import OnnxPolicy

    return OnnxPolicy(model_path).act


def _reference(model_path: Path) -> Callable[[np.ndarray], np.ndarray]:
    from onnx.reference import ReferenceEvaluator

    from runtime.controllers.onnx_policy import INPUT_NAME

    ev = ReferenceEvaluator(str(model_path))
    return lambda x: ev.run(None, {INPUT_NAME: x})[0].reshape(-1)


def _tract(model_path: Path) -> Callable[[np.ndarray], np.ndarray]:
    import tract  # the test extra; an embedded engine, not the runtime's

    runnable = tract.onnx().load(str(model_path)).into_model().into_runnable()
    return lambda x: runnable.run([x])[0].to_numpy().reshape(-1)


_ENGINE_LOADERS = {"onnxruntime": _onnxruntime, "reference": _reference, "tract": _tract}


def engine_available(engine: str) -> bool:
    """Whether ``engine``'s Python package is installed (tract comes with the test extra)."""
    import importlib.util

    return importlib.util.find_spec({"onnxruntime": "onnxruntime", "reference": "onnx", "tract": "tract"}[engine]) \
        is not None


def engine_outputs(model_path: str | Path, states: np.ndarray, engine: str = "onnxruntime") -> np.ndarray:
    """(N,) float32 outputs of the model file run by ``engine`` (one of ``ENGINES``)."""
    run = _ENGINE_LOADERS[engine](Path(model_path))
    x = np.ascontiguousarray(states, dtype=np.float32)
    return np.concatenate([np.asarray(run(x[i:i + CHUNK]), dtype=np.float32) for i in range(0, len(x), CHUNK)])


def max_abs_diff(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.max(np.abs(np.asarray(a, dtype=np.float64) - np.asarray(b, dtype=np.float64))))


def engine_parity(model_path: str | Path, reference: np.ndarray, states: np.ndarray,
                  engines: tuple[str, ...] = ENGINES) -> dict[str, float]:
    """engine -> max |engine - reference| over ``states`` (m/s^2), for the engines installed."""
    return {e: max_abs_diff(engine_outputs(model_path, states, e), reference)
            for e in engines if engine_available(e)}
