"""Closed-loop evaluation of a population's deterministic policies, all agents at once.

Every chosen agent drives every event of a split through ``runtime.simulation.rollout``
(one rollout over the events repeated per agent, the agents' actors batched) and is scored
by ``runtime.scoring.metrics.score``, the same code that scores the human drivers and every
controller of ``cf-eval``: with the agent's own reward (its personality, the paper's
weights) and its target gap.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from runtime.contracts import ControllerBase
from runtime.scoring.metrics import score
from runtime.scoring.reward import scoring_target_gap_s
from runtime.simulation import BatchSimulator, Trajectories, rollout
from train.rl.ddpg import PopulationDDPG


class PopulationPolicy(ControllerBase):
    """The deterministic policies mu(s) of ``agents`` (the learner's actors, or
    the rows of ``actor_flat``) as one controller over their events (the a-th of ``agents`` drives rows
    a * n_events ... (a + 1) * n_events - 1)."""

    name = "ddpg-population"

    def __init__(self, learner: PopulationDDPG, agents: Sequence[int], events: Sequence,
                 actor_flat: torch.Tensor | None = None) -> None:
        self.learner, self.n_agents, self.n_events = learner, len(agents), len(events)
        index = torch.as_tensor(list(agents), device=learner.device)
        flat = (learner.actor.flat() if actor_flat is None else actor_flat).detach()
        self.weights = learner.actor.weights(flat.index_select(0, index))
        # A "delta" actor acts on its previous acceleration: the events' recorded first one,
        # then its own commands (as the simulator realises them while the speed stays > 0).
        sim = BatchSimulator(events)
        sim.load_all()
        self.prev0 = np.tile(sim.accel_prev_mps2, self.n_agents)
        self.prev = self.prev0.copy()

    def reset(self, n: int) -> None:
        self.prev = self.prev0.copy()

    @torch.no_grad()
    def act(self, obs: np.ndarray) -> np.ndarray:
        lr = self.learner
        shape = (self.n_agents, self.n_events)
        x, prev = lr.inputs(obs, self.prev)
        accel = lr.policy(torch.from_numpy(x).to(lr.device).view(*shape, 3),
                          torch.from_numpy(prev).to(lr.device).view(*shape, 1), self.weights)
        accel = accel.reshape(-1).double().cpu().numpy()
        self.prev = accel.copy()
        return accel


def _events(traj: Trajectories, a: int, b: int) -> Trajectories:
    """The trajectories of events a .. b - 1 (their steps are consecutive in the flat arrays)."""
    steps = slice(traj.starts[a], traj.starts[a] + int(traj.lengths[a:b].sum()))
    cmd_start = traj.command_starts[a]
    commands = None if traj.command_steps is None else \
        traj.command_steps[cmd_start:cmd_start + int(np.maximum(traj.lengths[a:b] - 1, 0).sum())]
    return Trajectories.from_steps(traj.spacing_steps[steps], traj.follower_speed_steps[steps],
                                   traj.leader_speed_steps[steps], traj.lengths[a:b], traj.collided[a:b], commands,
                                   traj.width)


def evaluate_agents(learner: PopulationDDPG, agents: Sequence[int], events: Sequence,
                    human: Trajectories | None = None, actor_flat: torch.Tensor | None = None) -> list[dict]:
    """``runtime.scoring.metrics.score`` of each agent's deterministic policy (the learner's actors, or
    the rows of ``actor_flat``) on ``events``, with the agent's reward and target gap (``human`` adds
    the spacing RMSE), in the order of ``agents``."""
    agents = list(agents)
    if not agents:
        return []
    events = list(events)
    traj = rollout(PopulationPolicy(learner, agents, events, actor_flat), events * len(agents))
    n, out = len(events), []
    for i, k in enumerate(agents):
        cfg = learner.configs[k]
        out.append(score(_events(traj, i * n, (i + 1) * n), human, reward=cfg.eval_reward_config(),
                         target_gap_s=scoring_target_gap_s(cfg.personality)))
    return out
