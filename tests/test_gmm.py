"""EM recovers known mixtures; free-space sampling respects clearance and separation."""

import numpy as np
import pytest

from swarmdiff_planner.gmm import GMM, _em, fit_gmm, sample_free

TRUE = GMM(
    weights=np.array([0.5, 0.3, 0.2]),
    means=np.array([[0.0, 0.0], [12.0, 0.0], [6.0, 10.0]]),
    covs=np.array([[[1.0, 0.0], [0.0, 1.0]], [[2.0, 0.6], [0.6, 1.0]], [[0.5, 0.0], [0.0, 1.5]]]),
)


def match(fit: GMM) -> np.ndarray:
    """Index of the fitted component nearest each true one."""
    d = np.linalg.norm(fit.means[None] - TRUE.means[:, None], axis=-1)
    return d.argmin(axis=1)


def test_em_recovers_three_components_by_bic():
    x = TRUE.sample(3000, np.random.default_rng(0))
    fit = fit_gmm(x, seed=1)
    assert fit.k == 3
    idx = match(fit)
    assert len(set(idx)) == 3
    np.testing.assert_allclose(fit.weights[idx], TRUE.weights, atol=0.03)
    np.testing.assert_allclose(fit.means[idx], TRUE.means, atol=0.15)
    np.testing.assert_allclose(fit.covs[idx], TRUE.covs, atol=0.25)


def test_em_fixed_count_and_determinism():
    x = TRUE.sample(500, np.random.default_rng(3))
    a, b = fit_gmm(x, k=2, seed=5), fit_gmm(x, k=2, seed=5)
    assert a.k == 2
    np.testing.assert_array_equal(a.means, b.means)
    assert a.weights.sum() == pytest.approx(1.0)


def test_restarts_side_by_side_are_the_best_of_separate_runs():
    """The batched restarts end where each would alone (each stopping at its own
    iteration), and the best of them is returned."""
    x = TRUE.sample(400, np.random.default_rng(4))
    rng = np.random.default_rng(9)
    alone = [_em(x, 4, rng, 1, 100, 1e-6, 1e-4) for _ in range(3)]
    gmm, ll = _em(x, 4, np.random.default_rng(9), 3, 100, 1e-6, 1e-4)
    assert len({round(r[1], 6) for r in alone}) > 1  # the starts differ
    best = max(alone, key=lambda r: r[1])
    assert ll == best[1]
    np.testing.assert_array_equal(gmm.means, best[0].means)
    np.testing.assert_array_equal(gmm.covs, best[0].covs)


def test_em_rejects_bad_points():
    with pytest.raises(ValueError, match="NaN"):
        fit_gmm(np.array([[0.0, np.nan], [1.0, 1.0]]))
    with pytest.raises(ValueError, match="shape"):
        fit_gmm(np.zeros((4, 3)))


def test_sample_free_clearance_and_separation():
    wall_x = 0.5  # everything left of x = 0.5 is "obstacle"

    def clearance(p: np.ndarray) -> np.ndarray:
        return p[:, 0] - wall_x

    pts = sample_free(TRUE, 200, seed=9, clearance=clearance, min_clearance=0.3,
                      min_separation=0.45)
    assert pts.shape == (200, 2)
    assert np.all(clearance(pts) >= 0.3)
    d = np.linalg.norm(pts[:, None] - pts[None], axis=-1) + np.eye(200) * 1e9
    assert d.min() >= 0.45
    again = sample_free(TRUE, 200, seed=9, clearance=clearance, min_clearance=0.3,
                        min_separation=0.45)
    np.testing.assert_array_equal(pts, again)


def test_sample_free_reports_a_full_mixture():
    tiny = GMM(np.array([1.0]), np.zeros((1, 2)), np.array([0.01 * np.eye(2)]))
    with pytest.raises(ValueError, match="could place only"):
        sample_free(tiny, 100, seed=0, clearance=lambda p: np.ones(len(p)), min_clearance=0.1,
                    min_separation=0.5)
