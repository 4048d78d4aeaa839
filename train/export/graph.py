"""The actor as an ONNX graph: float32 end to end, the model contract of ``runtime.controllers.onnx_policy``.

The graph is built with ``onnx.helper`` from the weights rather than traced with
``torch.onnx.export``: the actor is eight operators (Sub, Div, Gemm, Relu, Gemm, Tanh,
Mul, Clip); building them by hand names every tensor, keeps the graph free of exporter
scaffolding (shape ops and casts, which differ between the TorchScript and dynamo
exporters of torch 2.x), needs no onnxscript, and gives the same bytes for the same
weights (no timestamps), so a model's sha256 is reproducible.

Every tensor and operator is float32 (``assert_float32_only``): embedded engines (tract)
and FPUs without double precision (a Cortex-M4F) run it as it is, and the C generator
(``train.export.codegen_c``) computes the same operations in the same order.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from runtime import __version__
from runtime import constants as C
from runtime.common.atomic import write_bytes_atomic
from runtime.controllers.onnx_policy import (
    FORMAT_VERSION,
    INPUT_NAME,
    OUTPUT_NAME,
    OUTPUT_UNITS,
    STATE_COLUMNS,
    STATE_UNITS,
)
from train.export import weights as W
from train.export.weights import ActorWeights

OPSET = 17
IR_VERSION = 8
"""IR 8 is the version of opset 17, readable by every onnxruntime since 1.11."""
PRODUCER = "cf-velocity-control train.export"


class GraphError(ValueError):
    """A graph that breaks the export's own rules (opset, precision)."""


def contract_metadata(opset: int = OPSET) -> dict[str, str]:
    """The metadata keys of the model contract (``runtime.controllers.onnx_policy.REQUIRED_METADATA`` and more)."""
    return {
        "cf_format_version": FORMAT_VERSION,
        "input_name": INPUT_NAME,
        "input_columns": ",".join(STATE_COLUMNS),
        "input_units": ",".join(STATE_UNITS),
        "output_name": OUTPUT_NAME,
        "output_units": OUTPUT_UNITS,
        "dt_s": repr(C.DT_S),
        "accel_min_mps2": repr(C.ACCEL_MIN_MPS2),
        "accel_max_mps2": repr(C.ACCEL_MAX_MPS2),
        "project_version": __version__,
        "onnx_opset": str(opset),
        "onnx_precision": "float32",
        "exporter": "train.export (onnx.helper float32 graph from the actor weights)",
    }


def build_model(weights: ActorWeights, metadata: dict[str, str], opset: int = OPSET):
    """The actor as an ``onnx.ModelProto``: state [N,3] -> accel_mps2 [N,1] in [-3, 3], float32."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    if opset < 17:
        raise GraphError(f"--opset {opset}: must be >= 17")
    initializers = [numpy_helper.from_array(np.asarray(v, dtype=np.float32), name)
                    for name, v in weights.arrays().items()]
    nodes = [
        # the same operations, in the same order, as train.rl.networks.Actor.forward
        helper.make_node("Sub", [INPUT_NAME, W.OBS_OFFSET], ["state_centred"], name="scale_sub"),
        helper.make_node("Div", ["state_centred", W.OBS_SCALE], ["state_scaled"], name="scale_div"),
        helper.make_node("Gemm", ["state_scaled", W.HIDDEN_WEIGHT, W.HIDDEN_BIAS], ["hidden_pre"], name="hidden",
                         transB=1),  # (H, 3), torch Linear layout
        helper.make_node("Relu", ["hidden_pre"], ["hidden_act"], name="hidden_relu"),
        helper.make_node("Gemm", ["hidden_act", W.OUT_WEIGHT, W.OUT_BIAS], ["out_pre"], name="out", transB=1),
        helper.make_node("Tanh", ["out_pre"], ["out_tanh"], name="out_tanh"),
        helper.make_node("Mul", ["out_tanh", W.ACCEL_BOUND], ["accel_raw"], name="out_scale"),
        # tanh * 3 is already in [-3, 3]; the Clip states the bound in the graph itself
        helper.make_node("Clip", ["accel_raw", W.ACCEL_MIN, W.ACCEL_MAX], [OUTPUT_NAME], name="bound"),
    ]
    graph = helper.make_graph(
        nodes, "cf_ddpg_actor",
        [helper.make_tensor_value_info(INPUT_NAME, TensorProto.FLOAT, ["N", 3])],
        [helper.make_tensor_value_info(OUTPUT_NAME, TensorProto.FLOAT, ["N", 1])],
        initializer=initializers,
    )
    graph.input[0].doc_string = "rows (" + ", ".join(STATE_COLUMNS) + ") in " + ", ".join(STATE_UNITS)
    graph.output[0].doc_string = (f"acceleration command in {OUTPUT_UNITS}, bounded to "
                                  f"[{C.ACCEL_MIN_MPS2}, {C.ACCEL_MAX_MPS2}]")
    model = helper.make_model(graph, producer_name=PRODUCER, producer_version=__version__,
                              opset_imports=[helper.make_opsetid("", opset)], ir_version=IR_VERSION,
                              doc_string="DDPG car-following actor (Zhu et al. 2020)")
    helper.set_model_props(model, {k: str(v) for k, v in sorted(metadata.items())})
    onnx.checker.check_model(model, full_check=True)
    assert_float32_only(model)
    return model


def non_float32_parts(model) -> list[str]:
    """Every tensor, value and operator of ``model`` that is not float32 (empty: none).

    Looks at the initializers, the graph's inputs and outputs, every intermediate value
    (after shape inference, so nothing inside escapes), tensor attributes and the
    target type of Casts."""
    import onnx
    from onnx import TensorProto

    found = []
    for t in model.graph.initializer:
        if t.data_type != TensorProto.FLOAT:
            found.append(f"initializer {t.name}: {TensorProto.DataType.Name(t.data_type)}")
    inferred = onnx.shape_inference.infer_shapes(model, strict_mode=True)
    values = list(inferred.graph.input) + list(inferred.graph.output) + list(inferred.graph.value_info)
    for v in values:
        elem = v.type.tensor_type.elem_type
        if elem != TensorProto.FLOAT:
            found.append(f"value {v.name}: {TensorProto.DataType.Name(elem)}")
    for node in model.graph.node:
        for a in node.attribute:
            if a.type == onnx.AttributeProto.TENSOR and a.t.data_type != TensorProto.FLOAT:
                found.append(f"node {node.name} attribute {a.name}: {TensorProto.DataType.Name(a.t.data_type)}")
            if node.op_type == "Cast" and a.name == "to" and a.i != TensorProto.FLOAT:
                found.append(f"node {node.name}: Cast to {TensorProto.DataType.Name(a.i)}")
    return found


def assert_float32_only(model) -> None:
    parts = non_float32_parts(model)
    if parts:
        raise GraphError("graph is not float32 throughout: " + "; ".join(parts))


def write_model(model, out: str | Path) -> Path:
    """Serialise atomically (temporary file, then rename)."""
    return write_bytes_atomic(out, model.SerializeToString())
