"""The transport LP: marginals, brute-force optimality, unusable pairs."""

import itertools

import numpy as np
import pytest

from swarmdiff_planner.transport import TransportError, transport_plan


def test_marginals_and_optimum_match_brute_force():
    rng = np.random.default_rng(0)
    # Uniform marginals over 4 x 4: an optimal plan is a permutation (Birkhoff).
    a = b = np.full(4, 0.25)
    cost = rng.uniform(1, 10, (4, 4))
    plan = transport_plan(a, b, cost)
    np.testing.assert_allclose(plan.sum(1), a, atol=1e-9)
    np.testing.assert_allclose(plan.sum(0), b, atol=1e-9)
    best = min(sum(cost[i, p[i]] for i in range(4)) for p in itertools.permutations(range(4)))
    assert (plan * cost).sum() == pytest.approx(best * 0.25, rel=1e-9)


def test_unequal_marginals_split_mass():
    a, b = np.array([0.7, 0.3]), np.array([0.4, 0.6])
    cost = np.array([[1.0, 2.0], [2.0, 1.0]])
    plan = transport_plan(a, b, cost)
    # Greedy on the cheap diagonal: 0.4 on (0,0), 0.3 on (1,1), the rest 0.3 on (0,1).
    np.testing.assert_allclose(plan, [[0.4, 0.3], [0.0, 0.3]], atol=1e-9)


def test_unusable_pairs_get_zero_weight_or_fail():
    cost = np.array([[1.0, np.inf], [1.0, 1.0]])
    plan = transport_plan([0.5, 0.5], [0.5, 0.5], cost)
    assert plan[0, 1] == 0.0
    np.testing.assert_allclose(plan, [[0.5, 0.0], [0.0, 0.5]], atol=1e-9)
    with pytest.raises(TransportError):
        transport_plan([0.5, 0.5], [0.5, 0.5], np.array([[np.inf, np.inf], [1.0, 1.0]]))
    with pytest.raises(ValueError, match="shape"):
        transport_plan([1.0], [1.0], np.ones((2, 2)))
