"""OnnxPolicy: loading, the signature and metadata checks, every bad-model error, inference."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import onnx
import pytest
from onnx import helper, numpy_helper

from runtime.controllers.onnx_policy import (
    INPUT_NAME,
    OUTPUT_NAME,
    REQUIRED_METADATA,
    OnnxPolicy,
    PolicyLoadError,
    default_model_path,
)

REPO = Path(__file__).resolve().parents[3]


def good_metadata() -> dict[str, str]:
    return {
        "cf_format_version": "1",
        "input_name": INPUT_NAME,
        "input_columns": "spacing_m,follower_speed_mps,relative_speed_mps",
        "input_units": "m,m/s,m/s",
        "output_name": OUTPUT_NAME,
        "output_units": "m/s^2",
        "dt_s": "0.1",
        "accel_min_mps2": "-3.0",
        "accel_max_mps2": "3.0",
        "project_version": "0.1.0",
    }


def linear_model(weights=(0.01, 0.1, 0.5), *, in_shape=("N", 3), out_shape=("N", 1), dtype=np.float32,
                 in_name=INPUT_NAME, out_name=OUTPUT_NAME, metadata=None, clip=True) -> onnx.ModelProto:
    """state @ w, clipped to [-3, 3]: a small real model whose signature each test bends."""
    elem = helper.np_dtype_to_tensor_dtype(np.dtype(dtype))
    w = np.asarray(weights, dtype=dtype)
    w = w.reshape(-1, 1) if w.ndim == 1 else w
    inits = [numpy_helper.from_array(w, "w")]
    nodes = [helper.make_node("MatMul", [in_name, "w"], ["y" if clip else out_name])]
    if clip:
        inits += [numpy_helper.from_array(np.array(-3.0, dtype), "lo"), numpy_helper.from_array(np.array(3.0, dtype), "hi")]
        nodes.append(helper.make_node("Clip", ["y", "lo", "hi"], [out_name]))
    graph = helper.make_graph(nodes, "g", [helper.make_tensor_value_info(in_name, elem, list(in_shape))],
                              [helper.make_tensor_value_info(out_name, elem, list(out_shape))], initializer=inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)], ir_version=8)
    helper.set_model_props(model, good_metadata() if metadata is None else metadata)
    onnx.checker.check_model(model, full_check=True)
    return model


def save(model: onnx.ModelProto, path: Path) -> Path:
    path.write_bytes(model.SerializeToString())
    return path


def test_loads_a_good_model_and_acts(tmp_path):
    p = OnnxPolicy(save(linear_model(), tmp_path / "good.onnx"))
    assert p.dt_s == 0.1 and p.accel_min_mps2 == -3.0 and p.accel_max_mps2 == 3.0
    assert set(REQUIRED_METADATA) <= set(p.metadata)
    obs = np.array([[10.0, 5.0, 1.0], [100.0, 0.0, 0.0], [0.0, 20.0, -40.0]], np.float32)
    a = p.act(obs)
    assert a.shape == (3,) and a.dtype == np.float32
    np.testing.assert_allclose(a, np.clip(obs @ np.array([0.01, 0.1, 0.5], np.float32), -3, 3), rtol=1e-6)
    assert p.act_one(10.0, 5.0, 1.0) == pytest.approx(float(a[0]), rel=1e-6)
    # act_one reuses its buffer: a second, different call is not contaminated by the first
    assert p.act_one(0.0, 20.0, -40.0) == pytest.approx(-3.0)
    assert p.act_one(10.0, 5.0, 1.0) == pytest.approx(float(a[0]), rel=1e-6)
    assert p.act(obs.astype(np.float64)).dtype == np.float32  # float64 input is converted
    assert p.act(np.zeros((0, 3), np.float32)).shape == (0,)
    assert len(p.model_sha256) == 64 and p.describe()["model_sha256"] == p.model_sha256


@pytest.mark.parametrize("content, match", [
    (b"this is not an onnx model\n" * 10, "not a loadable ONNX model"),
    (b"\x00\x01\x02\xff" * 100, "not a loadable ONNX model"),
    (b"", "empty"),
])
def test_not_an_onnx_file(tmp_path, content, match):
    path = tmp_path / "bad.onnx"
    path.write_bytes(content)
    with pytest.raises(PolicyLoadError, match=match) as err:
        OnnxPolicy(path)
    assert str(path) in str(err.value)


def test_truncated_file(tmp_path):
    blob = linear_model().SerializeToString()
    for cut in (len(blob) // 2, len(blob) // 5, len(blob) - 7):
        path = tmp_path / f"cut{cut}.onnx"
        path.write_bytes(blob[:cut])
        with pytest.raises(PolicyLoadError) as err:
            OnnxPolicy(path)
        assert str(path) in str(err.value)


def test_missing_file(tmp_path):
    with pytest.raises(PolicyLoadError, match="not found") as err:
        OnnxPolicy(tmp_path / "nope.onnx")
    assert "nope.onnx" in str(err.value)


@pytest.mark.parametrize("kwargs, match", [
    (dict(weights=(0.1, 0.1, 0.1, 0.1), in_shape=("N", 4)), r"shape \[N, 3\]"),
    (dict(in_shape=(1, 3)), "dynamic batch"),
    (dict(dtype=np.float64), "float32"),
    (dict(in_name="obs"), "expected input 'state'"),
    (dict(out_name="action"), "output 'accel_mps2'"),
    (dict(weights=np.full((3, 2), 0.1), out_shape=("N", 2)), r"shape \[N, 1\]"),
])
def test_wrong_signature(tmp_path, kwargs, match):
    path = save(linear_model(**kwargs), tmp_path / "sig.onnx")
    with pytest.raises(PolicyLoadError, match=match) as err:
        OnnxPolicy(path)
    assert str(path) in str(err.value)


@pytest.mark.parametrize("key", REQUIRED_METADATA)
def test_missing_metadata(tmp_path, key):
    md = good_metadata()
    del md[key]
    path = save(linear_model(metadata=md), tmp_path / "md.onnx")
    with pytest.raises(PolicyLoadError, match=f"missing model metadata {key}") as err:
        OnnxPolicy(path)
    assert str(path) in str(err.value)


def test_no_metadata_at_all(tmp_path):
    path = save(linear_model(metadata={}), tmp_path / "none.onnx")
    with pytest.raises(PolicyLoadError, match="missing model metadata cf_format_version, input_name"):
        OnnxPolicy(path)


@pytest.mark.parametrize("change, match", [
    ({"input_columns": "follower_speed_mps,spacing_m,relative_speed_mps"}, "input columns"),
    ({"input_units": "ft,mph,mph"}, "units"),
    ({"cf_format_version": "2"}, "format version"),
    ({"dt_s": "fast"}, "control period 'fast' is not a plain decimal"),
    ({"accel_max_mps2": "5.0"}, "out of range"),
    ({"dt_s": "0"}, "control period 0.0 s is out of range"),
    ({"dt_s": "inf"}, "control period 'inf' is not"),
    ({"dt_s": "nan"}, "control period 'nan' is not"),
    ({"dt_s": "1e-6"}, r"control period '1e-6' is not a plain decimal number of seconds within \[0.001, 1.0\]"),
    ({"dt_s": "3600"}, "control period 3600.0 s is out of range"),
])
def test_bad_metadata_values(tmp_path, change, match):
    path = save(linear_model(metadata=good_metadata() | change), tmp_path / "mdv.onnx")
    with pytest.raises(PolicyLoadError, match=match):
        OnnxPolicy(path)


def test_output_outside_declared_bounds_is_refused(tmp_path):
    path = save(linear_model(weights=(1.0, 1.0, 1.0), clip=False), tmp_path / "unbounded.onnx")
    with pytest.raises(PolicyLoadError, match="not finite within"):
        OnnxPolicy(path)


def test_session_is_single_threaded_and_deterministic(tmp_path):
    p = OnnxPolicy(save(linear_model(), tmp_path / "good.onnx"))
    so = p._session.get_session_options()
    assert so.intra_op_num_threads == 1 and so.inter_op_num_threads == 1
    assert p._session.get_providers() == ["CPUExecutionProvider"]
    obs = np.random.default_rng(0).uniform([0, 0, -20], [200, 40, 20], size=(5000, 3)).astype(np.float32)
    assert np.array_equal(p.act(obs), OnnxPolicy(tmp_path / "good.onnx").act(obs))


def test_shipped_model_loads(tmp_path):
    path = default_model_path()
    assert path.is_file(), f"shipped model missing at {path}"
    p = OnnxPolicy()
    assert p.path == path
    a = p.act(np.array([[20.0, 10.0, 0.0], [0.0, 0.0, 0.0], [200.0, 40.0, 40.0]], np.float32))
    assert np.isfinite(a).all() and (np.abs(a) <= 3.0).all()
    assert (path.parent / "MODEL_CARD.md").is_file()


def test_default_model_loads_from_another_cwd_without_torch(tmp_path):
    code = textwrap.dedent("""
        import sys
        from runtime.controllers import make_controller
        p = make_controller("ddpg")
        a = p.act_one(20.0, 10.0, 0.0)
        assert -3.0 <= a <= 3.0, a
        assert "torch" not in sys.modules, "the runtime policy imported torch"
        print(p.path)
    """)
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert Path(out.stdout.strip()).resolve() == default_model_path().resolve()


def test_act_one_equals_batch_over_many_states(tmp_path):
    p = OnnxPolicy()
    obs = np.random.default_rng(2).uniform([0, 0, -30], [200, 40, 30], size=(2000, 3)).astype(np.float32)
    one = np.array([p.act_one(*map(float, row)) for row in obs], dtype=np.float32)
    np.testing.assert_array_equal(one, p.act(obs))


def test_float32_io_with_float64_inside_is_accepted(tmp_path):
    """The exporter's graph layout: float32 state -> Cast(double) -> ... -> Cast(float) -> float32
    accel. The signature checks see only the float32 ends; the output is the float64 value
    rounded once to float32."""
    w = np.array([[0.0123], [0.1], [0.4999]])
    graph = helper.make_graph(
        [helper.make_node("Cast", [INPUT_NAME], ["x64"], to=onnx.TensorProto.DOUBLE),
         helper.make_node("MatMul", ["x64", "w"], ["y64"]),
         helper.make_node("Clip", ["y64", "lo", "hi"], ["c64"]),
         helper.make_node("Cast", ["c64"], [OUTPUT_NAME], to=onnx.TensorProto.FLOAT)],
        "g", [helper.make_tensor_value_info(INPUT_NAME, onnx.TensorProto.FLOAT, ["N", 3])],
        [helper.make_tensor_value_info(OUTPUT_NAME, onnx.TensorProto.FLOAT, ["N", 1])],
        initializer=[numpy_helper.from_array(w, "w"), numpy_helper.from_array(np.array(-3.0), "lo"),
                     numpy_helper.from_array(np.array(3.0), "hi")])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)], ir_version=8)
    helper.set_model_props(model, good_metadata())
    onnx.checker.check_model(model, full_check=True)
    p = OnnxPolicy(save(model, tmp_path / "f64.onnx"))
    obs = np.random.default_rng(3).uniform([0, 0, -40], [200, 40, 40], size=(1000, 3)).astype(np.float32)
    expected = np.clip(obs.astype(np.float64) @ w, -3, 3).astype(np.float32).ravel()
    np.testing.assert_array_equal(p.act(obs), expected)
    assert p.act_one(*map(float, obs[0])) == float(expected[0])


def test_shipped_model_is_float32_throughout():
    from train.export.graph import non_float32_parts

    model = onnx.load(str(default_model_path()))
    onnx.checker.check_model(model, full_check=True)
    (inp,), (out,) = model.graph.input, model.graph.output
    assert inp.type.tensor_type.elem_type == onnx.TensorProto.FLOAT == out.type.tensor_type.elem_type
    assert model.graph.node[0].input[0] == INPUT_NAME and model.graph.node[-1].output[0] == OUTPUT_NAME
    assert "Cast" not in {n.op_type for n in model.graph.node}
    assert non_float32_parts(model) == []
