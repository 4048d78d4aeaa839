"""Baseline calibration on the training split: IDM spacing RMSE goes down, ACC reward goes up,
the parameter files are written and read back by the controller registry."""

from __future__ import annotations

import json

import numpy as np
import pytest

from runtime.controllers import make_controller
from runtime.controllers.acc import AccController, AccParams, load_acc_params
from runtime.controllers.idm import IdmController, IdmParams
from runtime.controllers.mpc import MpcController, MpcParams
from runtime.data.split import split_for
from runtime.simulation import Trajectories, rollout
from train.calibration import baselines as cb


@pytest.fixture(scope="module")
def train_events(ngsim_events):
    train, _ = split_for(ngsim_events).apply(ngsim_events)
    return list(train)


def test_spacing_rmse_charges_a_collision_for_the_rest_of_the_event():
    human = Trajectories(np.full((1, 5), 10.0), np.full((1, 5), 5.0), np.full((1, 5), 5.0), np.array([5]),
                         np.array([False]))
    same = Trajectories(np.full((1, 5), 10.0), np.full((1, 5), 5.0), np.full((1, 5), 5.0), np.array([5]),
                        np.array([False]))
    assert cb.closed_loop_spacing_rmse_m(same, human) == 0.0
    # collided at step 2 (spacing -1, padded): counts as 0 from there, error 10 m on 3 of 5 steps
    crashed = Trajectories(np.array([[10.0, 5.0, -1.0, -1.0, -1.0]]), np.full((1, 5), 5.0), np.full((1, 5), 5.0),
                           np.array([3]), np.array([True]))
    assert cb.closed_loop_spacing_rmse_m(crashed, human) == pytest.approx(np.sqrt((25 + 3 * 100) / 5))


def short(events, n_events=12, steps=150):
    """The first seconds of a few training events: the optimiser's cost is per step, so keep them short."""
    return [e.matrix[:steps] for e in events[:n_events]]


def test_idm_calibration_reduces_spacing_rmse_against_textbook_idm(train_events):
    events = short(train_events)
    fit = cb.calibrate_idm(events, maxiter=1, popsize=2, polish_iter=20, seed=0)
    assert fit.objective < fit.textbook_objective - 0.05
    calibrated = IdmParams.from_dict(fit.params)
    human = Trajectories.human(events)
    again = cb.closed_loop_spacing_rmse_m(rollout(IdmController(calibrated), events), human)
    assert again == pytest.approx(fit.objective)  # reproducible: same params, same rollout, same number


def test_acc_tuning_raises_the_reward_without_collisions(train_events):
    events = short(train_events)
    fit = cb.tune_acc(events, maxiter=1, popsize=2, polish_iter=20, seed=0)
    assert fit.objective < fit.textbook_objective
    _, m = cb.acc_objective(AccController(AccParams(**fit.params)), events)
    assert m["collisions"] == 0


def test_mpc_grid_picks_the_best_gap_policy(train_events):
    events = short(train_events, n_events=6, steps=100)
    fit = cb.tune_mpc(events, time_gaps_s=(1.0, 2.5), standstill_gaps_m=(1.0,))
    assert fit.params["time_gap_s"] in (1.0, 2.5) and fit.params["standstill_gap_m"] == 1.0
    chosen = cb.acc_objective(MpcController(MpcParams.from_dict(fit.params)), events)[0]
    other = MpcParams.from_dict(fit.params | {"time_gap_s": 3.5 - fit.params["time_gap_s"]})
    assert chosen == pytest.approx(fit.objective)
    assert chosen <= cb.acc_objective(MpcController(other), events)[0]


def test_main_writes_parameter_files_the_registry_reads(ngsim_files, tmp_path):
    for only in ("idm", "acc"):
        rc = cb.main(["--only", only, "--out-dir", str(tmp_path), "--max-events", "6", "--maxiter", "0",
                      "--polish-iter", "2"])
        assert rc == 0
    idm = json.loads((tmp_path / "idm_calibrated.json").read_text())
    assert idm["train_events"] == 6 and idm["train_spacing_rmse_m"] <= idm["textbook_train_spacing_rmse_m"]
    ctrl = make_controller("idm-calibrated", model_path=str(tmp_path / "idm_calibrated.json"))
    assert ctrl.name == "idm-calibrated" and ctrl.params == IdmParams.from_dict(idm["params"])
    acc = load_acc_params(tmp_path / "acc_tuned.json")
    assert make_controller("acc", model_path=str(tmp_path / "acc_tuned.json")).params == acc


def test_shipped_calibrated_idm_beats_textbook_on_training_events(train_events):
    events = train_events[::10]  # 34 of the 334, spread over the split
    human = Trajectories.human(events)
    shipped = make_controller("idm-calibrated")
    assert shipped.params != IdmParams()
    rmse = cb.closed_loop_spacing_rmse_m(rollout(shipped, events), human)
    textbook = cb.closed_loop_spacing_rmse_m(rollout(IdmController(IdmParams()), events), human)
    assert rmse < textbook


def test_bad_events_exit_2(tmp_path, capsys):
    bad = tmp_path / "bad.csv"
    bad.write_text("nope\n")
    assert cb.main(["--events", str(bad), "--out-dir", str(tmp_path)]) == 2
    assert "bad.csv" in capsys.readouterr().err
