"""Fixtures of the solver tests: the swing and drift sessions, loaded once per module."""

from __future__ import annotations

import pytest

from tests.support.loaded import DRIFT_DURATION, Loaded, load


@pytest.fixture(scope="module")
def swing(simulated) -> Loaded:
    """The Pepper ``swing`` session (seed 0), read."""
    return load(simulated("pepper", "swing", 0))


@pytest.fixture(scope="module")
def drift(simulated) -> Loaded:
    """The Pepper ``drift`` session (seed 0, ``DRIFT_DURATION`` s), read."""
    return load(simulated("pepper", "drift", 0, duration=DRIFT_DURATION))
