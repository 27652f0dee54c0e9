"""Macroscopic planning helpers: making the fitted start and goal Gaussians safe."""

import numpy as np
import pytest

from swarmdiff_planner.macro import PlanningError, shrink_to_safe


class WallMargin:
    """Margin of a state against a wall at x = 0: x - 3 sigma_x; records what it saw."""

    def __init__(self) -> None:
        self.rows: list[int] = []

    def __call__(self, states: np.ndarray) -> np.ndarray:
        self.rows.append(len(states))
        return states[:, 0] - 3.0 * states[:, 2]


def test_shrink_to_safe_bisects_only_the_unsafe_components():
    states = np.array([[5.0, 0.0, 1.0, 2.0, 0.1],     # safe: kept as it is
                       [1.0, 0.0, 1.0, 0.5, -0.2],    # unsafe: sigmas scaled to 1 / 3
                       [2.0, 0.0, 1.0, 1.0, 0.0]])    # unsafe: scaled to 2 / 3
    margin = WallMargin()
    out = shrink_to_safe(states, margin)
    np.testing.assert_array_equal(out[0], states[0])
    np.testing.assert_array_equal(out[:, [0, 1, 4]], states[:, [0, 1, 4]])
    np.testing.assert_allclose(out[1:, 2:4] / states[1:, 2:4], [[1 / 3] * 2, [2 / 3] * 2],
                               atol=1e-6)
    assert np.all(margin(out) >= 0)
    assert margin.rows[0] == 3 and set(margin.rows[1:-1]) == {2}  # the safe one left out
    assert np.array_equal(shrink_to_safe(states[:1], margin), states[:1])


def test_shrink_to_safe_refuses_a_mean_in_the_wall():
    states = np.array([[5.0, 0.0, 1.0, 1.0, 0.0], [-0.5, 3.0, 1.0, 1.0, 0.0]])
    with pytest.raises(PlanningError, match=r"component\(s\) \[1\]"):
        shrink_to_safe(states, WallMargin())
