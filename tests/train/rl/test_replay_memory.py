"""The replay memory D (train.rl.replay_memory): a ring buffer per agent that overwrites its oldest
transitions when full, samples uniformly what it holds, and saves and restores exactly."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from train.rl.replay_memory import COLS, PopulationReplay


def rows(k: int, first: int, n: int) -> torch.Tensor:
    """[k, n, COLS]: transition number t of agent a is the row filled with 1000 a + t."""
    t = torch.arange(first, first + n, dtype=torch.float32)
    agent = 1000.0 * torch.arange(k, dtype=torch.float32)[:, None]
    return (agent + t)[:, :, None].expand(k, n, COLS).clone()


def held(replay: PopulationReplay) -> list[set[int]]:
    """Per agent, the transition numbers its buffer holds."""
    view = replay.data.view(replay.k, replay.capacity, COLS)[:, : len(replay)]
    return [{int(v) - 1000 * a for v in view[a, :, 0].tolist()} for a in range(replay.k)]


def test_a_full_buffer_overwrites_its_oldest_transitions_across_the_end():
    replay = PopulationReplay(k=3, capacity=7)
    replay.add(rows(3, 0, 5))
    assert (len(replay), replay.pos) == (5, 5) and held(replay) == [set(range(5))] * 3
    replay.add(rows(3, 5, 4))  # 5, 6 fill the end; 7, 8 wrap to the front over 0, 1
    assert (len(replay), replay.pos) == (7, 2) and held(replay) == [set(range(2, 9))] * 3
    view = replay.data.view(3, 7, COLS)
    assert view[1, :, 3].tolist() == [1007, 1008, 1002, 1003, 1004, 1005, 1006]  # agent 1, column a
    replay.add(rows(3, 9, 6))  # across the end again, from the middle: the newest 7 remain
    assert (len(replay), replay.pos) == (7, 1) and held(replay) == [set(range(8, 15))] * 3


def test_sampling_draws_only_what_each_agent_holds():
    replay = PopulationReplay(k=2, capacity=7)
    replay.add(rows(2, 0, 3))
    u = np.array([[0.0, 0.34, 0.67, 0.9999], [0.0, 0.5, 0.99, 0.2]])
    batch = replay.sample(u)
    assert batch.shape == (2, 4, COLS)
    assert batch[0, :, 0].tolist() == [0, 1, 2, 2] and batch[1, :, 0].tolist() == [1000, 1001, 1002, 1000]
    replay.add(rows(2, 3, 6))  # wrapped: 2..8 held
    got = replay.sample(np.random.default_rng(0).uniform(size=(2, 500)))
    assert {int(v) for v in got[0, :, 0].tolist()} == set(range(2, 9))


def test_state_round_trip_after_a_wrap_and_refusals():
    replay = PopulationReplay(k=2, capacity=5)
    replay.add(rows(2, 0, 8))
    other = PopulationReplay(k=2, capacity=5)
    other.load_state_dict(replay.state_dict())
    assert (other.pos, len(other)) == (replay.pos, len(replay)) and torch.equal(other.data, replay.data)
    other.add(rows(2, 8, 1))
    replay.add(rows(2, 8, 1))
    assert torch.equal(other.data, replay.data)  # the write position came back too
    with pytest.raises(ValueError, match="expected 3 x 5"):
        PopulationReplay(k=3, capacity=5).load_state_dict(replay.state_dict())
    with pytest.raises(ValueError, match="expected 2 x 6"):
        PopulationReplay(k=2, capacity=6).load_state_dict(replay.state_dict())
    with pytest.raises(ValueError, match="capacity must be >= 1"):
        PopulationReplay(k=1, capacity=0)
