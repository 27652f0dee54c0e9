"""Gaussian math against independent references: scipy sqrtm, Monte-Carlo, known cases."""

import numpy as np
import pytest
import scipy.linalg as sl
import torch

from swarmdiff_planner.gaussian import (
    cov_to_state,
    cvar_collision,
    cvar_factor,
    mccann_interpolate,
    ot_map,
    sqrtm_spd,
    state_to_cov,
    w2_distance,
    w2_squared,
    w2_states,
)


def random_spd(rng: np.random.Generator, n: int) -> np.ndarray:
    a = rng.normal(size=(n, 2, 2))
    return a @ a.transpose(0, 2, 1) + 0.05 * np.eye(2)


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(42)


def test_state_cov_round_trip(rng):
    states = np.column_stack([rng.normal(size=(50, 2)), rng.uniform(0.1, 3, (50, 2)),
                              rng.uniform(-0.9, 0.9, 50)])
    mean, cov = state_to_cov(states)
    assert cov.shape == (50, 2, 2)
    np.testing.assert_allclose(cov[:, 0, 1], states[:, 4] * states[:, 2] * states[:, 3])
    np.testing.assert_allclose(cov_to_state(mean, cov), states, atol=1e-12)


def test_sqrtm_matches_scipy(rng):
    m = random_spd(rng, 20)
    root = sqrtm_spd(m)
    for i in range(20):
        np.testing.assert_allclose(root[i], sl.sqrtm(m[i]).real, atol=1e-10)


def test_sqrtm_and_ot_map_hold_at_every_scale(rng):
    # Standard deviations from 0.3 mm to 10 m: a lab's 2 mm prior Gaussians used to get an
    # OT map wrong by orders of magnitude (the root of S1^1/2 S2 S1^1/2, det ~ sigma^8).
    scale = 10.0 ** rng.uniform(-7.0, 2.0, size=(30, 1, 1))
    s1 = random_spd(rng, 30) * scale
    s2 = random_spd(rng, 30) * scale * 10.0 ** rng.uniform(-0.5, 0.5, size=(30, 1, 1))
    root = sqrtm_spd(s1)
    np.testing.assert_allclose(root @ root, s1, rtol=1e-9, atol=1e-12 * scale.max())
    a = ot_map(s1, s2)
    pushed = a @ s1 @ a.transpose(0, 2, 1)
    for i in range(30):
        np.testing.assert_allclose(pushed[i], s2[i], rtol=1e-6, atol=1e-9 * s2[i].max())
    # Halfway along the geodesic between two 2-4 mm Gaussians the covariance stays between.
    _, small = state_to_cov(np.array([[0.0, 0.0, 0.004, 0.004, 0.856],
                                      [0.03, 0.03, 0.002, 0.002, 0.855]]))
    _, mid = mccann_interpolate(np.zeros(2), small[0], np.ones(2), small[1], 0.5)
    assert 4e-6 < mid[0, 0] < 1.6e-5


def test_w2_matches_direct_sqrtm_formula(rng):
    # Standard deviations from 0.3 mm (below an 8 m lab's smallest Gaussians, 2 mm) to 10 m.
    scale = 10.0 ** rng.uniform(-7.0, 2.0, size=(30, 1, 1))
    s1 = random_spd(rng, 30) * scale
    s2 = random_spd(rng, 30) * scale * 10.0 ** rng.uniform(-0.5, 0.5, size=(30, 1, 1))
    m1, m2 = rng.normal(size=(30, 2)), rng.normal(size=(30, 2))
    got = w2_squared(m1, s1, m2, s2)
    bures_got = w2_squared(m1, s1, m1, s2)
    for i in range(30):
        r = sl.sqrtm(s1[i]).real
        bures = np.trace(s1[i] + s2[i] - 2 * sl.sqrtm(r @ s2[i] @ r).real)
        ref = np.sum((m1[i] - m2[i]) ** 2) + bures
        assert got[i] == pytest.approx(ref, rel=1e-9, abs=1e-12)
        assert bures_got[i] == pytest.approx(bures, rel=1e-6, abs=1e-9 * scale[i, 0, 0])


def test_w2_known_cases():
    eye = np.eye(2)
    # Same covariance: W2 is the distance of the means.
    assert w2_distance(np.zeros(2), eye, np.array([3.0, 4.0]), eye) == pytest.approx(5.0)
    # Isotropic, same mean: W2^2 = 2 (s1 - s2)^2 in 2-D.
    assert w2_squared(np.zeros(2), eye, np.zeros(2), 9 * eye) == pytest.approx(8.0)
    # Commuting diagonal covariances: sum of squared std differences.
    a, b = np.diag([1.0, 4.0]), np.diag([9.0, 1.0])
    assert w2_squared(np.zeros(2), a, np.zeros(2), b) == pytest.approx(4.0 + 1.0)
    # A state against itself.
    s = np.array([1.0, 2.0, 0.5, 1.5, 0.3])
    assert w2_states(s, s) == pytest.approx(0.0, abs=1e-5)


def test_ot_map_pushes_forward_exactly(rng):
    s1, s2 = random_spd(rng, 25), random_spd(rng, 25)
    a = ot_map(s1, s2)
    np.testing.assert_allclose(a @ s1 @ a.transpose(0, 2, 1), s2, atol=1e-10)
    np.testing.assert_allclose(a, a.transpose(0, 2, 1), atol=1e-10)  # OT maps are symmetric
    assert np.all(np.linalg.eigvalsh(a) > 0)
    # Samples pushed through T have the target moments.
    x = rng.multivariate_normal([1.0, -2.0], s1[0], size=200_000)
    y = np.array([5.0, 3.0]) + (x - [1.0, -2.0]) @ a[0].T
    np.testing.assert_allclose(np.cov(y.T), s2[0], rtol=0.02, atol=0.02)


def test_mccann_endpoints_and_constant_speed(rng):
    s1, s2 = random_spd(rng, 5), random_spd(rng, 5)
    m1, m2 = rng.normal(size=(5, 2)), rng.normal(size=(5, 2))
    for t, (m, s) in ((0.0, (m1, s1)), (1.0, (m2, s2))):
        mean, cov = mccann_interpolate(m1, s1, m2, s2, np.full(5, t))
        np.testing.assert_allclose(mean, m, atol=1e-10)
        np.testing.assert_allclose(cov, s, atol=1e-10)
    mid_m, mid_s = mccann_interpolate(m1, s1, m2, s2, np.full(5, 0.3))
    total = w2_distance(m1, s1, m2, s2)
    # Geodesic: W2(start, t) = t * W2(start, end).
    np.testing.assert_allclose(w2_distance(m1, s1, mid_m, mid_s), 0.3 * total, rtol=1e-6)


def test_cvar_against_monte_carlo(rng):
    alpha = 0.1
    mean, cov = np.array([0.0, 0.0]), np.array([[0.5, 0.2], [0.2, 0.3]])
    normal = np.array([0.6, 0.8])
    distance = 1.2  # a half-plane obstacle: s(p) = distance + n.(p - mean), exactly linear
    s = distance + (rng.multivariate_normal(mean, cov, size=2_000_000) - mean) @ normal
    eta = -s
    var_level = np.quantile(eta, 1 - alpha)
    mc = eta[eta >= var_level].mean()
    got = cvar_collision(np.array(distance), normal, cov, alpha)
    assert got == pytest.approx(mc, abs=5e-3)
    # The standard deviation, not the variance (design.md section 5).
    assert cvar_factor(alpha) == pytest.approx(1.7549833, rel=1e-6)


def test_torch_path_is_differentiable_and_matches_numpy(rng):
    s1, s2 = random_spd(rng, 4), random_spd(rng, 4)
    m1, m2 = rng.normal(size=(4, 2)), rng.normal(size=(4, 2))
    tm1 = torch.tensor(m1, requires_grad=True)
    got = w2_squared(tm1, torch.tensor(s1), torch.tensor(m2), torch.tensor(s2))
    np.testing.assert_allclose(got.detach().numpy(), w2_squared(m1, s1, m2, s2))
    got.sum().backward()
    np.testing.assert_allclose(tm1.grad.numpy(), 2 * (m1 - m2), atol=1e-10)
    assert torch.autograd.gradcheck(
        lambda a: w2_squared(a, torch.tensor(s1), torch.tensor(m2), torch.tensor(s2)),
        (torch.tensor(m1, requires_grad=True),),
    )
    with pytest.raises(ValueError, match="alpha"):
        cvar_factor(1.5)
