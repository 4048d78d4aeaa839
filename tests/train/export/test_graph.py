"""The float32-graph check of the exporter refuses every part that is not float32, and names it."""

from __future__ import annotations

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

from runtime.controllers.onnx_policy import INPUT_NAME, OUTPUT_NAME
from train.export import graph
from train.export.weights import ActorWeights


def widened_model():
    """state float32 -> Cast double -> MatMul with a float64 weight -> + an int64 Constant (cast) ->
    Cast float -> accel float32: float32 at both ends, float64 and int64 inside."""
    nodes = [
        helper.make_node("Cast", [INPUT_NAME], ["x64"], name="widen", to=TensorProto.DOUBLE),
        helper.make_node("MatMul", ["x64", "w64"], ["y64"], name="matmul"),
        helper.make_node("Constant", [], ["one_i64"], name="one", value=numpy_helper.from_array(np.array([1], np.int64))),
        helper.make_node("Cast", ["one_i64"], ["one64"], name="one_to_double", to=TensorProto.DOUBLE),
        helper.make_node("Add", ["y64", "one64"], ["z64"], name="add"),
        helper.make_node("Cast", ["z64"], [OUTPUT_NAME], name="narrow", to=TensorProto.FLOAT),
    ]
    g = helper.make_graph(nodes, "g", [helper.make_tensor_value_info(INPUT_NAME, TensorProto.FLOAT, ["N", 3])],
                          [helper.make_tensor_value_info(OUTPUT_NAME, TensorProto.FLOAT, ["N", 1])],
                          initializer=[numpy_helper.from_array(np.ones((3, 1)), "w64")])
    model = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)], ir_version=8)
    onnx.checker.check_model(model, full_check=True)
    return model


def test_every_part_that_is_not_float32_is_named():
    parts = graph.non_float32_parts(widened_model())
    assert "initializer w64: DOUBLE" in parts
    assert "value x64: DOUBLE" in parts and "value one_i64: INT64" in parts  # found by shape inference
    assert "node one attribute value: INT64" in parts
    assert "node widen: Cast to DOUBLE" in parts and "node one_to_double: Cast to DOUBLE" in parts
    assert not [p for p in parts if "narrow" in p or INPUT_NAME in p or OUTPUT_NAME in p]  # the float32 ends


def test_a_graph_with_any_of_them_is_refused():
    with pytest.raises(graph.GraphError, match=r"^graph is not float32 throughout: initializer w64: DOUBLE; "):
        graph.assert_float32_only(widened_model())


def test_the_exported_actor_passes_and_an_old_opset_is_refused():
    rng = np.random.default_rng(0)
    weights = ActorWeights(obs_offset=np.zeros(3), obs_scale=np.ones(3), hidden_weight=rng.normal(size=(4, 3)),
                           hidden_bias=rng.normal(size=4),
                           out_weight=rng.normal(size=(1, 4)), out_bias=rng.normal(size=1))
    model = graph.build_model(weights, graph.contract_metadata())
    graph.assert_float32_only(model)
    assert graph.non_float32_parts(model) == []
    with pytest.raises(graph.GraphError, match=r"--opset 16: must be >= 17"):
        graph.build_model(weights, graph.contract_metadata(16), opset=16)
