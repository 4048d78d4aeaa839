"""Shared fixtures. Tests that need the NGSIM files skip without them locally, and fail
in CI (CI=true), where .ci/run must have linked them into data/ngsim. ``event_from_leader``
builds synthetic events for the controller tests."""

from __future__ import annotations

import os

import numpy as np
import pytest

from runtime.data import EventSet, load_events
from runtime.data.ngsim import NGSIM_FILES, default_data_dir, default_event_files


@pytest.fixture(scope="session")
def ngsim_files():
    files = default_event_files()
    if len(files) < len(NGSIM_FILES):
        msg = f"NGSIM event files not found in {default_data_dir()} (run `cf-data download`)"
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail(msg + "; CI must link them from ../shared/ngsim")
        pytest.skip(msg)
    return files


@pytest.fixture(scope="session")
def ngsim_events(ngsim_files) -> EventSet:
    return load_events(ngsim_files)


def _event_from_leader(leader_mps, follower_mps: float, spacing_m: float) -> np.ndarray:
    """An event matrix (spacing_m, follower_speed_mps, relative_speed_mps, leader_speed_mps), one
    row per leader speed in ``leader_mps``; the recorded follower columns are held at their start
    values (a closed-loop rollout uses only the first row and the leader's speeds)."""
    m = np.empty((len(leader_mps), 4))
    m[:, 0] = spacing_m
    m[:, 1] = follower_mps
    m[:, 3] = leader_mps
    m[:, 2] = m[:, 3] - m[:, 1]
    return m


@pytest.fixture
def event_from_leader():
    """``event_from_leader(leader_mps, follower_mps, spacing_m)`` -> an event matrix (a fixture, so
    test modules share it without importing each other)."""
    return _event_from_leader
