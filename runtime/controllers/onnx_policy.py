"""The learned controller at run time: an exported actor run by onnxruntime (no torch).

The model contract (written by ``train/export/`` (cf-export), checked here on load):

* one input ``state``: float32 [N, 3], columns (spacing_m, follower_speed_mps,
  relative_speed_mps), the runtime's order and SI units; N is dynamic;
* one output ``accel_mps2``: float32 [N, 1], bounded to [-3, 3] m/s^2 inside the graph;
* metadata_props with at least ``REQUIRED_METADATA`` (the column order, the control
  period, the bounds, the project version); the rest (reward, training run, data
  hashes, test metrics) is provenance, exposed as ``OnnxPolicy.metadata``.

Loading runs the model once on probe states, in a worker thread under a deadline
(``PROBE_TIMEOUT_S``): a model that would compute forever (an ONNX ``Loop`` with no end) is
stopped through onnxruntime's ``RunOptions.terminate`` and refused, and Ctrl-C (or SIGTERM)
while it runs stops it the same way.

The session runs on the CPU provider with one intra-op and one inter-op thread,
sequentially and with deterministic compute, so a command sequence is bit-reproducible
and one control step never competes with itself for the 10 Hz loop's core.
"""

from __future__ import annotations

import hashlib
import json
import threading
from pathlib import Path
from typing import Any

import numpy as np

from runtime import constants as C
from runtime.common.assets_path import asset_path
from runtime.contracts import ControllerBase
from runtime.control_period import DT_MAX_S, DT_MIN_S, PeriodError, parse_dt_s  # noqa: F401 (DT_*: the range)

INPUT_NAME = "state"
OUTPUT_NAME = "accel_mps2"
STATE_COLUMNS = ("spacing_m", "follower_speed_mps", "relative_speed_mps")
STATE_UNITS = ("m", "m/s", "m/s")
OUTPUT_UNITS = "m/s^2"
FORMAT_VERSION = "1"
"""Bumped when the contract above changes incompatibly."""

REQUIRED_METADATA: tuple[str, ...] = (
    "cf_format_version",
    "input_name",
    "input_columns",
    "input_units",
    "output_name",
    "output_units",
    "dt_s",
    "accel_min_mps2",
    "accel_max_mps2",
    "project_version",
)

DEFAULT_MODEL = "ddpg_default.onnx"

PROBE_TIMEOUT_S = 5.0
"""Longest the load-time probe may run; the shipped model needs well under a millisecond."""
PROBE_STOP_GRACE_S = 10.0
"""How long a stopped probe is given to return after ``RunOptions.terminate`` is set. It returns
within milliseconds on an idle machine; the wait ends as soon as it does, so a long grace costs only
a loaded machine's delay, where a short one let the process exit with the thread still inside
onnxruntime, which aborts (SIGABRT instead of the signal's status)."""

# States that probe the loaded model once: zero speed, gap 0 and 200 m, large closing
# and opening speeds. A model whose output leaves its declared bounds is refused.
_PROBE_STATES = np.array(
    [[0.0, 0.0, 0.0], [200.0, 0.0, 0.0], [0.0, 40.0, -40.0], [200.0, 40.0, 40.0], [30.0, 15.0, 0.0],
     [5.0, 30.0, -30.0], [1000.0, 60.0, 60.0], [-10.0, 0.0, 0.0]],
    dtype=np.float32,
)


class PolicyLoadError(ValueError):
    """The file is not a model this runtime can run; the message names the file and why."""


def default_model_path() -> Path:
    """The shipped model, runtime/assets/ddpg_default.onnx."""
    return asset_path(DEFAULT_MODEL)


def personality_model_path(personality: str) -> Path:
    """The shipped model of a driving personality (``runtime.scoring.reward.PERSONALITIES``):
    ``ddpg_<personality>.onnx``; "paper" (the paper's reward) is the default model."""
    from runtime.scoring.reward import PAPER_PERSONALITY, PERSONALITIES

    if personality not in PERSONALITIES:
        raise ValueError(f"unknown personality {personality!r}; choose from {', '.join(PERSONALITIES)}")
    return default_model_path() if personality == PAPER_PERSONALITY else asset_path(f"ddpg_{personality}.onnx")


def _session_options():
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.use_deterministic_compute = True
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.log_severity_level = 3  # errors only: warnings would go to stderr of the runtime
    return so


class OnnxPolicy(ControllerBase):
    """An exported actor as a runtime controller: ``act`` for a batch, ``act_one`` per tick."""

    name = "ddpg"

    def __init__(self, path: str | Path | None = None, name: str | None = None,
                 probe_timeout_s: float | None = None) -> None:
        import onnxruntime as ort

        self.path = Path(path) if path is not None else default_model_path()
        self.probe_timeout_s = PROBE_TIMEOUT_S if probe_timeout_s is None else probe_timeout_s
        if name:
            self.name = name
        try:
            blob = self.path.read_bytes()
        except FileNotFoundError:
            raise PolicyLoadError(f"{self.path}: model file not found") from None
        except OSError as exc:
            raise PolicyLoadError(f"{self.path}: cannot read model file: {exc}") from None
        if not blob:
            raise PolicyLoadError(f"{self.path}: model file is empty")
        self.model_sha256 = hashlib.sha256(blob).hexdigest()
        try:
            self._session = ort.InferenceSession(blob, sess_options=_session_options(),
                                                 providers=["CPUExecutionProvider"])
        except Exception as exc:  # onnxruntime raises its own pybind exception types
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise PolicyLoadError(
                f"{self.path}: not a loadable ONNX model (not an ONNX file, or truncated/corrupt): {first}") from None
        self._check_signature()
        self.metadata: dict[str, str] = dict(self._session.get_modelmeta().custom_metadata_map)
        self._check_metadata()
        self.dt_s = parse_dt_s(self.metadata["dt_s"])
        self.accel_min_mps2 = float(self.metadata["accel_min_mps2"])
        self.accel_max_mps2 = float(self.metadata["accel_max_mps2"])
        # The per-tick path: the input row and the output cell are preallocated and bound
        # once (IOBinding over OrtValues that share the numpy buffers), so act_one only
        # writes three floats and runs: ~4 us instead of ~7 us for session.run with a feed
        # dict, which builds and converts its arguments every call.
        self._one = np.zeros((1, 3), dtype=np.float32)
        self._one_out = np.zeros((1, 1), dtype=np.float32)
        self._binding = self._session.io_binding()
        self._one_value = ort.OrtValue.ortvalue_from_numpy(self._one)
        self._one_out_value = ort.OrtValue.ortvalue_from_numpy(self._one_out)
        self._binding.bind_ortvalue_input(INPUT_NAME, self._one_value)
        self._binding.bind_ortvalue_output(OUTPUT_NAME, self._one_out_value)
        self._run_bound = self._session.run_with_iobinding
        self._run_options = ort.RunOptions()
        self._run_options.log_severity_level = 4  # an interrupted run logs an error; the loop counts it
        # "no graph capture", said explicitly: onnxruntime's Python wrapper looks this entry up on every run
        # with options, and a missing entry costs a C++ exception, ~10x the 3-30-1 MLP's own time
        self._run_options.add_run_config_entry("gpu_graph_id", "-1")
        self._outputs = [OUTPUT_NAME]
        self._run = self._session.run
        self._probe()

    # --- checks -------------------------------------------------------------------------
    def _check_signature(self) -> None:
        inputs, outputs = self._session.get_inputs(), self._session.get_outputs()
        if len(inputs) != 1 or len(outputs) != 1:
            raise PolicyLoadError(f"{self.path}: expected 1 input and 1 output, got "
                                  f"{[i.name for i in inputs]} -> {[o.name for o in outputs]}")
        inp, out = inputs[0], outputs[0]
        if inp.name != INPUT_NAME or out.name != OUTPUT_NAME:
            raise PolicyLoadError(f"{self.path}: expected input {INPUT_NAME!r} and output {OUTPUT_NAME!r}, "
                                  f"got {inp.name!r} and {out.name!r}")
        for what, arg, width in (("input", inp, 3), ("output", out, 1)):
            if arg.type != "tensor(float)":
                raise PolicyLoadError(f"{self.path}: {what} {arg.name!r} must be float32 (tensor(float)), got {arg.type}")
            shape = list(arg.shape)
            # the batch dimension must be symbolic (dynamic) on the input; the output's follows from it
            if len(shape) != 2 or shape[1] != width or (what == "input" and isinstance(shape[0], int)):
                raise PolicyLoadError(f"{self.path}: {what} {arg.name!r} must have shape [N, {width}] with a "
                                      f"dynamic batch N, got {shape}")

    def _check_metadata(self) -> None:
        md = self.metadata
        missing = [k for k in REQUIRED_METADATA if k not in md]
        if missing:
            raise PolicyLoadError(f"{self.path}: missing model metadata {', '.join(missing)} "
                                  f"(export it with cf-export)")
        if md["cf_format_version"] != FORMAT_VERSION:
            raise PolicyLoadError(f"{self.path}: model format version {md['cf_format_version']!r}, "
                                  f"this runtime reads {FORMAT_VERSION!r}")
        if md["input_columns"] != ",".join(STATE_COLUMNS):
            raise PolicyLoadError(f"{self.path}: model input columns {md['input_columns']!r}, "
                                  f"expected {','.join(STATE_COLUMNS)!r}")
        if md["input_units"] != ",".join(STATE_UNITS) or md["output_units"] != OUTPUT_UNITS:
            raise PolicyLoadError(f"{self.path}: model units {md['input_units']!r} -> {md['output_units']!r}, "
                                  f"expected {','.join(STATE_UNITS)!r} -> {OUTPUT_UNITS!r}")
        try:
            parse_dt_s(md["dt_s"], f"{self.path}: model metadata dt_s")
        except PeriodError as exc:
            raise PolicyLoadError(str(exc)) from None
        try:
            lo, hi = (float(md[k]) for k in ("accel_min_mps2", "accel_max_mps2"))
        except ValueError as exc:
            raise PolicyLoadError(f"{self.path}: bad numeric model metadata: {exc}") from None
        if not C.ACCEL_MIN_MPS2 <= lo < hi <= C.ACCEL_MAX_MPS2:
            raise PolicyLoadError(f"{self.path}: model metadata out of range: accel bounds [{lo}, {hi}] "
                                  f"(must lie within [{C.ACCEL_MIN_MPS2}, {C.ACCEL_MAX_MPS2}])")

    def _run_bounded(self, feeds: dict[str, np.ndarray], timeout_s: float) -> np.ndarray:
        """``session.run`` in a worker thread, stopped through ``RunOptions.terminate`` when it
        overruns ``timeout_s`` or the waiting thread is interrupted (onnxruntime releases the
        GIL while it computes, so the main thread keeps receiving Ctrl-C and SIGTERM)."""
        import onnxruntime as ort

        options = ort.RunOptions()
        options.log_severity_level = 4  # a terminated run logs an error; ours is the one line raised below
        result: dict[str, Any] = {}
        done = threading.Event()  # not Thread.join: an interrupted join can leave is_alive() wrong

        def work() -> None:
            try:
                result["out"] = self._session.run(self._outputs, feeds, options)[0]
            except Exception as exc:  # onnxruntime's pybind exception types
                result["error"] = exc
            finally:
                done.set()

        worker = threading.Thread(target=work, name="cf-onnx-probe", daemon=True)
        worker.start()
        try:
            done.wait(timeout_s)
        finally:  # overran, or Ctrl-C/SIGTERM while waiting: stop the computation either way
            if not done.is_set():
                options.terminate = True
                done.wait(PROBE_STOP_GRACE_S)
            # and let it leave onnxruntime: a process that exits while a thread is still inside
            # it aborts ("terminate called without an active exception")
            worker.join(PROBE_STOP_GRACE_S)
        if "out" in result:
            return result["out"]
        if "error" in result and not options.terminate:
            first = (str(result["error"]).strip().splitlines() or [type(result["error"]).__name__])[0]
            raise PolicyLoadError(f"{self.path}: model fails on a probe batch: {first}")
        raise PolicyLoadError(f"{self.path}: model did not finish a probe batch of {len(_PROBE_STATES)} states within "
                              f"{timeout_s:g} s (stopped); a controller must answer within a control period")

    def _probe(self) -> None:
        out = self._run_bounded({INPUT_NAME: _PROBE_STATES}, self.probe_timeout_s)
        if out.shape != (len(_PROBE_STATES), 1) or not np.isfinite(out).all() or \
                out.min() < self.accel_min_mps2 - 1e-6 or out.max() > self.accel_max_mps2 + 1e-6:
            raise PolicyLoadError(f"{self.path}: model output {out.ravel().tolist()} (shape {out.shape}) is not "
                                  f"finite within [{self.accel_min_mps2}, {self.accel_max_mps2}] on probe states")

    # --- inference ----------------------------------------------------------------------
    def act(self, obs: np.ndarray) -> np.ndarray:
        """(N, 3) rows (spacing_m, follower_speed_mps, relative_speed_mps) -> (N,) m/s^2, float32."""
        x = np.ascontiguousarray(obs, dtype=np.float32).reshape(-1, 3)
        return self._run(self._outputs, {INPUT_NAME: x})[0].reshape(-1)

    def act_one(self, spacing_m: float, follower_speed_mps: float, relative_speed_mps: float) -> float:
        """One state -> acceleration in m/s^2 (the runtime's per-tick path; not reentrant:
        one OnnxPolicy per thread)."""
        one = self._one
        one[0, 0] = spacing_m
        one[0, 1] = follower_speed_mps
        one[0, 2] = relative_speed_mps
        options = self._run_options
        try:
            self._run_bound(self._binding, options)
        except Exception:
            options.terminate = False  # an interrupted call ends here; the next one runs
            raise
        if options.terminate:  # the interrupt came as the call finished: it must not stop the next one
            options.terminate = False
        return float(self._one_out[0, 0])

    def interrupt(self) -> None:
        """Stop the ``act_one`` in progress in another thread, or the next one if it has not
        started yet (it raises there), as soon as onnxruntime next checks (between nodes, and
        between iterations of a ``Loop``): the runtime loop abandons a call at its deadline and
        stops it so. One flag, never swapped, so an interrupt cannot miss a call that is just
        starting; a call that ends normally clears it (only an interrupt in the instant between
        its end and that check makes the next call raise instead)."""
        self._run_options.terminate = True

    # --- provenance ---------------------------------------------------------------------
    def metadata_json(self, key: str, default: Any = None) -> Any:
        """A metadata value that the exporter stored as JSON (e.g. ``test_metrics``), parsed."""
        if key not in self.metadata:
            return default
        try:
            return json.loads(self.metadata[key])
        except json.JSONDecodeError:
            return self.metadata[key]

    def describe(self) -> dict[str, Any]:
        """What a log or summary should record about the model that ran."""
        return {"controller": self.name, "model_path": str(self.path), "model_sha256": self.model_sha256,
                "dt_s": self.dt_s, "training_preset": self.metadata.get("training_preset"),
                "training_seed": self.metadata.get("training_seed"),
                "project_version": self.metadata.get("project_version")}


def make_ddpg(model_path: str | None = None, **kwargs) -> OnnxPolicy:
    """Registry factory (``cf.controllers``: ddpg): the shipped model unless ``model_path`` names another."""
    return OnnxPolicy(model_path or default_model_path(), **kwargs)
