"""Exact polygon geometry: signed distances, visibility semantics, polygon validity."""

import numpy as np
import pytest

from swarmdiff_planner.geometry import Obstacles, polygon_problem

SQUARE = np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 2.0], [0.0, 2.0]])
TRIANGLE = np.array([[5.0, 0.0], [7.0, 0.0], [6.0, 2.0]])


@pytest.fixture
def obstacles() -> Obstacles:
    return Obstacles([SQUARE, TRIANGLE])


def test_signed_distance_outside_inside_and_on(obstacles):
    pts = np.array([[-1.0, 1.0], [1.0, 1.0], [1.0, 0.3], [3.0, 3.0], [2.0, 1.0], [6.0, 0.5]])
    d = obstacles.signed_distance(pts)
    np.testing.assert_allclose(d[:5], [1.0, -1.0, -0.3, np.sqrt(2.0), 0.0], atol=1e-12)
    assert d[5] < 0
    assert Obstacles([]).signed_distance(pts[:2]).tolist() == [np.inf, np.inf]
    np.testing.assert_array_equal(obstacles.contains(pts), d <= 0)


def test_capped_signed_distance_is_the_exact_one_up_to_the_cap(obstacles):
    pts = np.random.default_rng(0).uniform(-3.0, 8.0, (400, 2))
    exact = obstacles.signed_distance(pts)
    np.testing.assert_allclose(obstacles.signed_distance(pts, cap=0.5), np.minimum(exact, 0.5),
                               atol=1e-12)
    assert Obstacles([]).signed_distance(pts[:2], cap=0.5).tolist() == [0.5, 0.5]


def test_normal_is_the_signed_distance_gradient_outside_and_inside():
    # Two overlapping squares: inside the overlap the deeper polygon's boundary counts.
    obstacles = Obstacles([SQUARE, SQUARE + [1.5, 0.5], TRIANGLE])
    pts = np.random.default_rng(1).uniform(-3.0, 8.0, (400, 2))
    d, n = obstacles.signed_distance_and_normal(pts)
    np.testing.assert_array_equal(d, obstacles.signed_distance(pts))
    assert (d < 0).sum() > 20
    h = 1e-6
    fd = np.column_stack([obstacles.signed_distance(pts + [h, 0.0])
                          - obstacles.signed_distance(pts - [h, 0.0]),
                          obstacles.signed_distance(pts + [0.0, h])
                          - obstacles.signed_distance(pts - [0.0, h])]) / (2 * h)
    # Off the medial axis (where the gradient jumps) the two agree.
    smooth = np.linalg.norm(fd, axis=1) > 0.999
    assert smooth.sum() > 390
    np.testing.assert_allclose(n[smooth], fd[smooth], atol=1e-5)
    np.testing.assert_allclose(obstacles.signed_distance_and_normal([[1.0, 0.3]])[1],
                               [[0.0, -1.0]], atol=1e-12)
    d0, n0 = Obstacles([]).signed_distance_and_normal(pts[:2])
    assert d0.tolist() == [np.inf, np.inf] and not n0.any()


def test_segments_graze_boundaries_but_not_interiors(obstacles):
    a = np.array([[-1.0, 1.0], [-1.0, -1.0], [-1.0, 2.0], [2.0, 2.0], [3.0, -1.0]])
    b = np.array([[3.0, 1.0], [3.0, 1.0], [3.0, 2.0], [6.0, 2.0], [3.0, 5.0]])
    # through the square; through its corner region; along its top edge; vertex to vertex
    # over open ground; clear of everything
    np.testing.assert_array_equal(obstacles.segments_blocked(a, b),
                                  [True, True, False, False, False])
    # A diagonal of the square crosses its interior even though both ends are vertices.
    assert obstacles.segments_blocked(SQUARE[:1], SQUARE[2:3])[0]


def test_polygon_problems():
    assert polygon_problem(SQUARE) is None
    assert polygon_problem(np.array([[0.0, 0.0], [1.0, 1.0], [1.0, 0.0], [0.0, 1.0]])) == (
        "is self-intersecting")
    assert polygon_problem(np.array([[0.0, 0.0], [1.0, 1.0], [2.0, 2.0]])) == "has zero area"
    assert "at least 3" in polygon_problem(SQUARE[:2])
    assert polygon_problem(np.array([[0.0, np.nan], [1.0, 0.0], [0.0, 1.0]])) == (
        "vertices must be finite numbers")


def test_touching_obstacles_leave_no_seam():
    left = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    right = left + [1.0, 0.0]
    seam = Obstacles([left, right]).segments_blocked(np.array([[1.0, -1.0]]),
                                                     np.array([[1.0, 2.0]]))
    assert seam[0]
