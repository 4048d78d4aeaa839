"""Shared fixtures. Tests that need the NGSIM files skip without them locally, and fail
in CI (CI=true), where .ci/run must have linked them into data/ngsim."""

from __future__ import annotations

import os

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
