"""The macroscopic plan: weighted Gaussian trajectories, one per used component pair."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

HORIZON = 256  # states per Gaussian trajectory (the paper's H)


@dataclass
class GmmTrajectory:
    """A GMM trajectory: P weighted Gaussian trajectories sharing one time axis.

    states: (P, 256, 5) float64, [x, y, sigma_x, sigma_y, rho] in metres.
    weights: (P,) mixture weights, sum 1.
    start_index, goal_index: (P,) start/goal GMM component of each trajectory.
    times: (256,) seconds from the plan's start, increasing.
    fallback: per trajectory, why it came from the fallback planner ("" if it did not).
    """

    states: np.ndarray
    weights: np.ndarray
    start_index: np.ndarray
    goal_index: np.ndarray
    times: np.ndarray
    fallback: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        p = len(self.weights)
        if self.states.shape != (p, HORIZON, 5):
            raise ValueError(f"states must be ({p}, {HORIZON}, 5), got {self.states.shape}")
        if self.times.shape != (HORIZON,):
            raise ValueError(f"times must be ({HORIZON},), got {self.times.shape}")
        if not self.fallback:
            self.fallback = [""] * p

    @property
    def pairs(self) -> int:
        return len(self.weights)

    def mean_path_lengths(self) -> np.ndarray:
        """(P,) length in metres of each trajectory's mean path."""
        return np.linalg.norm(np.diff(self.states[:, :, :2], axis=1), axis=-1).sum(-1)
