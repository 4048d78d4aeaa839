"""The string-stability term of the actor's loss (train/rl/string_penalty.py): its gain is the platoon
instrument's exact sampled gain, its equilibria and gains are those of the policy, its gradient makes an
amplifying law string stable, and the learner charges it to the agents that ask for it only."""

from __future__ import annotations

import csv
import dataclasses
import warnings

import numpy as np
import pytest
import torch

from runtime.data.events import write_tidy
from runtime.platoon import measures as M
from train.rl import cli
from train.rl import string_penalty as S
from train.rl.config import preset
from train.rl.ddpg import PopulationDDPG
from train.rl.model_selection import STRING_SELECT_TOLERANCE, string_gated_score


def ctg_policy(kp: torch.Tensor, kd: torch.Tensor, h: torch.Tensor, s0_m: float = 4.0):
    """The constant-time-gap law a = k_p (s - s0 - h v) + k_d dv for K agents (parameters [K])."""
    def policy(obs: torch.Tensor) -> torch.Tensor:
        s, v, dv = obs.unbind(-1)
        return (kp[:, None] * (s - s0_m - h[:, None] * v) + kd[:, None] * dv)[..., None]
    return policy


def ctg_jacobian(kp: torch.Tensor, kd: torch.Tensor, h: torch.Tensor):
    """The same law's partial derivatives (k_p, -k_p h, k_d) at every state."""
    def jacobian(obs: torch.Tensor) -> torch.Tensor:
        return torch.stack([kp, -kp * h, kd], -1)[:, None, :].expand(*obs.shape[:2], 3)
    return jacobian


def ctg(*params: torch.Tensor) -> tuple:
    """(policy, jacobian) of the law, as the term takes them."""
    return ctg_policy(*params), ctg_jacobian(*params)


def f64(*values: float) -> torch.Tensor:
    return torch.tensor(values, dtype=torch.float64)


def penalty(k: int = 2) -> S.StringPenalty:
    return S.StringPenalty([1.0] * k, 0.2, 0.3, torch.float64, torch.device("cpu"))


@pytest.mark.parametrize("kp,kd,h", [(0.5, 0.8, 1.3), (1.0, 1.5, 1.3), (0.2, 0.3, 1.9), (0.0, 0.3, 1.9)])
def test_gain_is_the_instruments_sampled_gain(kp, kd, h):
    """The real arithmetic of the term is the instrument's complex formula."""
    p, q = S.sampled_responses(0.2, 0.3)
    args = (f64(kp)[:, None], f64(-kp * h)[:, None], f64(kd)[:, None])
    ours = S.gain_squared(*args, *(torch.tensor(a) for a in (p.real, p.imag, q.imag)))[0].sqrt().numpy()
    np.testing.assert_allclose(ours, M.ctg_gain_sampled(np.array(S.FREQUENCIES_RADPS), kp, kd, h, 0.2, 0.3, 0.1),
                               rtol=1e-12)


def test_the_learners_jacobian_is_its_actors_slope():
    """``physical_jacobian`` (exact, for the network) equals central differences of ``physical_policy``."""
    learner = PopulationDDPG([dataclasses.replace(preset("default"), seed=s, string_weight=1.0) for s in (4, 5)],
                             dtype=torch.float64)
    rng = np.random.default_rng(0)
    states = torch.tensor(np.stack([rng.uniform(2, 60, (2, 50)), rng.uniform(0, 35, (2, 50)),
                                    rng.uniform(-3, 3, (2, 50))], -1))
    policy, eps = learner.physical_policy(), 1e-6
    steps = torch.eye(3, dtype=torch.float64) * eps
    fd = torch.stack([(policy(states + e) - policy(states - e))[..., 0] / (2 * eps) for e in steps], -1)
    np.testing.assert_allclose(learner.physical_jacobian()(states).detach(), fd.detach(), atol=1e-6)


def test_whole_periods_of_delay_only():
    with pytest.raises(ValueError, match="whole periods"):
        S.sampled_responses(0.15, 0.3)


def test_equilibria_and_probes_are_the_policys():
    term = penalty()
    policy = ctg_policy(f64(0.5, 1.0), f64(0.8, 1.5), f64(1.3, 1.6))
    eq = term.equilibrium_gaps(policy).numpy()
    np.testing.assert_allclose(eq, 4.0 + np.outer([1.3, 1.6], S.PROBE_SPEEDS_MPS), atol=1e-9)
    term.equilibria = torch.tensor(eq)
    states, valid = term.probes()
    assert valid.all() and states.shape == (2, len(S.PROBE_SPEEDS_MPS) * 9, 3)
    np.testing.assert_allclose(states[0, :9, 0].numpy(), eq[0, 0] + np.repeat(S.PROBE_GAP_OFFSETS_M, 3))
    np.testing.assert_allclose(states[0, :9, 2].numpy(), np.tile(S.PROBE_RELATIVE_SPEEDS_MPS, 3))


def test_no_equilibrium_is_left_out():
    term = penalty(1)
    # a law that brakes at every gap below 150 m at 20 m/s and above: no equilibrium there
    eq = term.equilibrium_gaps(ctg_policy(f64(0.5), f64(0.8), f64(7.0))).numpy()[0]
    speeds = np.array(S.PROBE_SPEEDS_MPS)
    assert np.isnan(eq[4.0 + 7.0 * speeds > S.GRID_GAPS_M[1]]).all() and np.isfinite(eq[speeds <= 20]).all()
    assert term.peak_gain(*ctg(f64(0.5), f64(0.8), f64(7.0))).shape == (1,)


def test_peak_gain_is_the_laws_peak():
    term = penalty()
    peaks = term.peak_gain(*ctg(f64(0.5, 1.0), f64(0.8, 1.5), f64(1.3, 1.3)))
    w = np.array(S.FREQUENCIES_RADPS)
    expected = [M.ctg_gain_sampled(w, kp, kd, 1.3, 0.2, 0.3, 0.1).max() for kp, kd in [(0.5, 0.8), (1.0, 1.5)]]
    np.testing.assert_allclose(peaks, expected, rtol=1e-9)
    assert peaks[0] <= 1.0 < peaks[1]


def test_its_gradient_makes_an_amplifying_law_string_stable():
    """Gradient descent on the term alone moves an amplifying law's gains (peak 1.5) to |Gamma| <= 1."""
    params = [torch.tensor([v], dtype=torch.float64, requires_grad=True) for v in (1.0, 1.5, 1.3)]
    term = S.StringPenalty([1.0], 0.2, 0.3, torch.float64, torch.device("cpu"))
    before = term.peak_gain(*ctg(*params))[0]
    opt = torch.optim.Adam(params, lr=0.01)
    for update in range(300):
        opt.zero_grad()
        loss = term.loss(*ctg(*params), update)
        loss.backward()
        opt.step()
    after = term.peak_gain(*ctg(*params))[0]
    assert before > 1.4 and after <= 1.001, (before, after)
    assert float(term.loss(*ctg(*params)).detach()) < 1e-5


def test_its_linear_hinge_holds_the_bound_against_a_pull():
    """The hinge is an exact penalty: against a pull towards an amplifying law (the reward's part), the linear
    hinge keeps |Gamma| <= 1, where a squared hinge of the same weight settles where the two gradients balance."""
    target = f64(1.0, 1.5, 1.3)  # the amplifying law of the test above (peak 1.5)

    def descend(hinge) -> float:
        params = [torch.tensor([v], dtype=torch.float64, requires_grad=True) for v in (0.5, 0.8, 1.3)]
        term = S.StringPenalty([1.0], 0.2, 0.3, torch.float64, torch.device("cpu"))
        opt = torch.optim.Adam(params, lr=0.01)
        for update in range(600):
            opt.zero_grad()
            (0.1 * (torch.cat(params) - target).square().sum() + hinge(term, params, update)).backward()
            opt.step()
        return float(term.peak_gain(*ctg(*(p.detach() for p in params)))[0])

    def squared(term: S.StringPenalty, params: list, update: int) -> torch.Tensor:
        if update % S.REFRESH_UPDATES == 0:
            term.equilibria = term.equilibrium_gaps(ctg_policy(*params))
        gain = term.gain(ctg_jacobian(*params), term.probes()[0])[0]
        return torch.relu(gain - term.bound).square().mean()

    assert descend(lambda term, params, update: term.loss(*ctg(*params), update)) <= 1.001
    assert descend(squared) > 1.1


def test_an_agent_without_equilibria_has_no_peak():
    """Its peak is NaN, the other agent's is its law's, and no all-NaN warning is raised."""
    term = penalty()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        peaks = term.peak_gain(*ctg(f64(0.5, 0.5), f64(0.8, 0.8), f64(1.3, 100.0)))
    assert np.isfinite(peaks[0]) and np.isnan(peaks[1])


def test_the_learner_charges_only_the_agents_that_ask():
    """Agent 0 (weight 0) learns bit for bit as alone; agent 1's actor moves otherwise than without the term."""
    base = dataclasses.replace(preset("default"), seed=5, string_weight=0.0)  # its first actor amplifies (peak ~100)
    torch.manual_seed(0)
    batch = torch.randn(2, 32, 11)
    with_term = PopulationDDPG([base, dataclasses.replace(base, string_weight=30.0)])
    without = PopulationDDPG([base, base])
    assert with_term.string is not None and without.string is None
    for _ in range(5):
        with_term.update(batch)
        without.update(batch)
    a, b = with_term.actor.flat().detach(), without.actor.flat().detach()
    assert torch.equal(a[0], b[0])
    assert not torch.equal(a[1], b[1])


def test_string_weight_needs_an_acceleration_actor():
    with pytest.raises(ValueError, match="string_weight needs action 'accel'"):
        preset("delta-accel", string_weight=1.0)
    with pytest.raises(ValueError, match="string_weight"):
        preset("default", string_weight=-1.0)


def test_selection_ranks_an_amplifying_model_below_every_stable_one():
    assert string_gated_score(0.3, 0.99, 10.0) == 0.3 and string_gated_score(0.3, 1.0005, 10.0) == 0.3
    assert string_gated_score(0.3, 1.2, 0.0) == 0.3  # without the term nothing changes
    assert string_gated_score(-0.8, float("nan"), 10.0) == -0.8  # no equilibrium to judge by
    worse, bad = string_gated_score(0.6, 1.5, 10.0), string_gated_score(0.6, 1.1, 10.0)
    assert worse < bad < -10.0 < string_gated_score(-5.0, 1.0, 10.0)


@pytest.mark.ngsim
def test_a_run_with_the_term_logs_its_gain_and_resumes_exactly(ngsim_events, tmp_path, capsys):
    """cf-train --preset string-stable: every evaluation row has the model's linearised peak gain and the gated
    selection score, and a run stopped after episode 1 and resumed ends with the uninterrupted run's weights."""
    events_file = write_tidy(list(ngsim_events)[:14], tmp_path / "events.csv")
    common = ["--preset", "string-stable", "--events", str(events_file), "--n-envs", "2", "--evals-per-episode", "2",
              "--replay-size", "2000", "--seed", "5", "--no-progress"]
    assert cli.main([*common, "--out", str(tmp_path / "whole"), "--episodes", "2"]) == 0
    assert cli.main([*common, "--out", str(tmp_path / "cut"), "--episodes", "1"]) == 0
    assert cli.main(["--out", str(tmp_path / "cut"), "--resume", "--episodes", "2", "--no-progress"]) == 0
    with open(tmp_path / "whole" / "metrics.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 4 and all(r["string_peak_gain"] for r in rows)
    peaks = [float(r["string_peak_gain"]) for r in rows]  # NaN: no equilibrium at any probe speed yet
    assert any(np.isfinite(p) for p in peaks)
    for r, peak in zip(rows, peaks):
        if np.isfinite(peak):  # an amplifying model ranks below -10, by how far it amplifies
            assert peak > 0
            if peak > 1.0 + STRING_SELECT_TOLERANCE:
                assert float(r["selection_score"]) <= -10.0 - (peak - 1.0) + 1e-9
    whole, cut = (torch.load(tmp_path / run / "last.pt", weights_only=True) for run in ("whole", "cut"))
    for key, value in whole["actor"].items():
        assert torch.equal(value, cut["actor"][key]), key
