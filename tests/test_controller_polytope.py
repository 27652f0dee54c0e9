"""Free-space polygons: contain the robot, keep the radius from every obstacle."""

from __future__ import annotations

import numpy as np
import pytest
import shapely

from swarmdiff_controller.polytope import ObstacleEdges, PolytopeConfig, free_polytope
from swarmdiff_planner.geometry import Obstacles

CONFIG = PolytopeConfig(box_half_size=2.0, robot_radius=0.25)


def _random_map(seed: int) -> Obstacles:
    """60 random convex polygons and one non-convex U in a 20 m square."""
    rng = np.random.default_rng(seed)
    polygons = []
    for _ in range(60):
        centre = rng.uniform(0, 20, 2)
        pts = centre + rng.uniform(-0.8, 0.8, (int(rng.integers(3, 8)), 2))
        hull = shapely.MultiPoint(pts).convex_hull
        if hull.area > 0.05:
            polygons.append(np.asarray(hull.exterior.coords)[:-1])
    u_shape = [[8, 8], [12, 8], [12, 12], [11, 12], [11, 9], [9, 9], [9, 12], [8, 12]]
    polygons.append(np.array(u_shape, dtype=float))
    return Obstacles(polygons)


def _check(obstacles: Obstacles, position: np.ndarray, target: np.ndarray) -> float:
    """Asserts the polygon holds the robot; returns its smallest clearance to obstacles."""
    edges = ObstacleEdges.from_vertices(obstacles.vertices)
    planes = free_polytope(position, target, edges, CONFIG)
    assert planes.contains(position[None])[0]
    vertices = planes.polygon()
    assert len(vertices) >= 3
    # Vertices plus points sampled inside: the polygon's extreme points and its interior.
    rng = np.random.default_rng(0)
    box = rng.uniform(position - CONFIG.box_half_size, position + CONFIG.box_half_size, (3000, 2))
    points = np.concatenate([vertices, box[planes.contains(box)]])
    return float(obstacles.signed_distance(points).min())


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_polytope_contains_robot_and_keeps_radius_from_obstacles(seed: int) -> None:
    obstacles = _random_map(seed)
    rng = np.random.default_rng(100 + seed)
    tested = 0
    while tested < 60:
        position = rng.uniform(0, 20, 2)
        if obstacles.signed_distance(position[None])[0] < CONFIG.robot_radius + 0.02:
            continue
        target = position + rng.normal(0.0, 1.2, 2)
        assert _check(obstacles, position, target) >= CONFIG.robot_radius - 1e-9
        tested += 1


def test_polytope_inside_non_convex_obstacle_pocket() -> None:
    """Robot inside the U's pocket, reference through the U's wall: the polygon stays in
    the pocket."""
    u_shape = np.array(
        [[8, 8], [12, 8], [12, 12], [11, 12], [11, 9], [9, 9], [9, 12], [8, 12]], dtype=float
    )
    obstacles = Obstacles([u_shape])
    position = np.array([10.0, 10.0])
    clearance = _check(obstacles, position, np.array([10.0, 7.0]))
    assert clearance >= CONFIG.robot_radius - 1e-9
    planes = free_polytope(
        position, np.array([10.0, 7.0]), ObstacleEdges.from_vertices([u_shape]), CONFIG
    )
    vertices = planes.polygon()
    assert vertices[:, 0].min() >= 9.25 - 1e-9 and vertices[:, 0].max() <= 10.75 + 1e-9
    assert vertices[:, 1].min() >= 9.25 - 1e-9


def test_polytope_grows_along_the_reference() -> None:
    """A corridor between two walls: the polygon reaches the target along it."""
    walls = [
        np.array([[0.0, -1.0], [10.0, -1.0], [10.0, -0.5], [0.0, -0.5]]),
        np.array([[0.0, 0.5], [10.0, 0.5], [10.0, 1.0], [0.0, 1.0]]),
    ]
    planes = free_polytope(
        np.array([2.0, 0.0]), np.array([3.5, 0.0]), ObstacleEdges.from_vertices(walls), CONFIG
    )
    assert planes.contains(np.array([[3.5, 0.0], [2.0, 0.24], [2.0, -0.24]]), 1e-9).all()
    assert not planes.contains(np.array([[2.0, 0.26], [2.0, -0.26]])).any()


def test_no_obstacles_gives_the_box() -> None:
    planes = free_polytope(
        np.array([1.0, 2.0]), np.array([2.0, 2.0]), ObstacleEdges.from_vertices([]), CONFIG
    )
    assert len(planes) == 4
    np.testing.assert_allclose(
        np.sort(planes.polygon(), axis=0)[[0, -1]], [[-1.0, 0.0], [3.0, 4.0]]
    )


def test_robot_closer_than_radius_is_still_inside() -> None:
    square = np.array([[1.0, -1.0], [3.0, -1.0], [3.0, 1.0], [1.0, 1.0]])
    position = np.array([0.9, 0.0])  # 0.1 m from the obstacle, radius 0.25
    planes = free_polytope(
        position, np.array([2.0, 0.0]), ObstacleEdges.from_vertices([square]), CONFIG
    )
    assert planes.contains(position[None])[0]
    assert not planes.contains(np.array([[0.95, 0.0]]))[0]
