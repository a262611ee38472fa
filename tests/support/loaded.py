"""Simulated sessions read back with their truth at the sample stamps; errors against that truth."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from estimator.config import Config
from estimator.core.samples import Samples
from estimator.io.session import read_session
from estimator.sim.metrics import horizontal_errors
from estimator.sim.simulate import load_truth

DRIFT_DURATION = 180.0  # s: the drift sessions of these tests (the scenario's own is 600 s)


@dataclass
class Loaded:
    """A simulated session read back, with its truth at the sample stamps."""

    folder: Path
    config: Config
    samples: Samples
    truth_footprint: np.ndarray  # (N, 4, 4)
    truth_X: np.ndarray  # (N, 4, 4)
    floor: np.ndarray  # (4,) the true floor


def load(folder: Path) -> Loaded:
    config = Config.from_yaml(folder / "config.yaml")
    samples = read_session(folder / "session", config)
    truth = load_truth(folder)
    idx = np.searchsorted(truth.stamps, samples.stamps)
    assert np.allclose(truth.stamps[idx], samples.stamps, atol=1e-6)
    floor = np.asarray(truth.scenario["floor_coef"], dtype=float)
    return Loaded(folder, config, samples, truth.map_T_footprint[idx], truth.mount_T_device[idx], floor)


def truth_errors(folder: Path, stamps: np.ndarray, T: np.ndarray) -> np.ndarray:
    """Horizontal footprint errors [m] against DIR/truth at the given device stamps."""
    truth = load_truth(folder)
    idx = np.clip(np.searchsorted(truth.stamps, stamps), 0, len(truth.stamps) - 1)
    assert np.allclose(truth.stamps[idx], stamps, atol=1e-6), "answers at stamps the truth does not have"
    return horizontal_errors(T, truth.map_T_footprint[idx], np.asarray(truth.scenario["floor_coef"]))
