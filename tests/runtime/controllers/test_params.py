"""runtime.controllers.params: the one dict/JSON round trip of the ACC, IDM and MPC parameter classes."""

from __future__ import annotations

import json

import pytest

from runtime.controllers.acc import AccParams
from runtime.controllers.idm import IdmParams
from runtime.controllers.mpc import MpcParams

CLASSES = [(AccParams, "ACC"), (IdmParams, "IDM"), (MpcParams, "MPC")]


@pytest.mark.parametrize("cls,kind", CLASSES)
def test_round_trip_through_dict_and_both_json_layouts(tmp_path, cls, kind):
    p = cls.from_dict({"time_gap_s" if cls is not IdmParams else "time_headway_s": 1.7})
    body = p.to_dict()
    assert all(type(v) is (int if k == "horizon_steps" else float) for k, v in body.items())
    assert cls.from_dict(body) == p
    flat, nested = tmp_path / "flat.json", tmp_path / "nested.json"
    flat.write_text(json.dumps(body))
    nested.write_text(json.dumps({"controller": kind.lower(), "params": body, "wall_s": 3.0}))
    assert cls.from_json(flat) == p and cls.from_json(nested) == p


@pytest.mark.parametrize("cls,kind", CLASSES)
def test_unknown_fields_and_bad_files_name_the_problem(tmp_path, cls, kind):
    with pytest.raises(ValueError, match=f"unknown {kind} parameter\\(s\\): bogus; expected some of"):
        cls.from_dict({"bogus": 1.0})
    for name, text in (("notjson.json", "{oops"), ("list.json", "[1, 2]"), ("typo.json", '{"bogus": 1}'),
                       ("word.json", json.dumps({"params": {f: "fast" for f in list(cls().to_dict())[:1]}}))):
        (tmp_path / name).write_text(text)
        with pytest.raises(ValueError, match=f"{name}: not an {kind} parameter file"):
            cls.from_json(tmp_path / name)
    with pytest.raises(ValueError, match="missing.json: not an"):
        cls.from_json(tmp_path / "missing.json")


def test_each_class_keeps_its_own_validation():
    """Each through runtime.common.config_checks: one wording of a field's refusal for every config."""
    with pytest.raises(ValueError, match=r"AccParams.time_gap_s must be >= 0, got -1"):
        AccParams.from_dict({"time_gap_s": -1})
    assert AccParams.from_dict({"time_gap_s": 0}).time_gap_s == 0  # >= 0: zero is a value
    with pytest.raises(ValueError, match="AccParams.gap_gain_per_s2 must be a finite number, got nan"):
        AccParams.from_dict({"gap_gain_per_s2": float("nan")})
    with pytest.raises(ValueError, match="IdmParams.min_gap_m must be > 0, got 0"):
        IdmParams.from_dict({"min_gap_m": 0})
    with pytest.raises(ValueError, match="IdmParams.accel_exponent must be a finite number, got inf"):
        IdmParams.from_dict({"accel_exponent": float("inf")})
    with pytest.raises(ValueError, match="MpcParams.jerk_max_mps3 must be > 0, got 0"):
        MpcParams.from_dict({"jerk_max_mps3": 0})
    with pytest.raises(ValueError, match="MpcParams.time_gap_s must be >= 0, got -0.5"):
        MpcParams.from_dict({"time_gap_s": -0.5})
    with pytest.raises(ValueError, match="MpcParams.accel_min_mps2 must be a finite number, got nan"):
        MpcParams.from_dict({"accel_min_mps2": float("nan")})
    with pytest.raises(ValueError, match="accel_min_mps2 must be below accel_max_mps2"):
        MpcParams.from_dict({"accel_min_mps2": 3.0})
    with pytest.raises(ValueError, match=r"MpcParams.horizon_steps must be an integer within 1\.\.1000"):
        MpcParams.from_dict({"horizon_steps": 0})
    assert MpcParams.from_dict({"horizon_steps": 5.0}).horizon_steps == 5


def test_deeply_nested_json_is_one_error_naming_the_file(tmp_path):
    from runtime.scoring.reward import RewardConfig

    deep = tmp_path / "deep.json"
    deep.write_text("[" * 100_000 + "]" * 100_000)
    for reader in (IdmParams.from_json, RewardConfig.from_json):
        with pytest.raises(ValueError, match="deep.json"):
            reader(deep)
