"""Scenario generators for the paper's environments (Section V), deterministic by seed.

- `env1`: Environment I. Workspace 200 m x 160 m, convex polygons (hulls of 5-8 random
  points, 4-15 m across) placed at random, at least `ENV1_GAP` apart and from the walls,
  outside the start and goal regions. Densities differ only in the count
  (`ENV1_COUNTS`); for one seed a denser map contains the sparser one.
- `env2`: Environment II. The same workspace crossed by 2-3 walls that span its whole
  height (they touch the workspace boundary), each with 3-5 passages 2-5 m wide, plus
  small scattered obstacles.
- `scatter`, `maze`: the lab scenes, 10 Wheeltec R550 robots in an 8 m x 6 m arena, with
  explicit start and goal formations (a grid of `LAB_SPACING`), laid out so that the
  shortest robot paths average 12-14 m (the paper's Table III). `scatter`: a row of boxes
  pushed together separates the start corner from the goal corner, so the swarm detours
  around its end past loose boxes; `maze`: thin walls making an S-shaped route.

In env1 and env2 the start swarm (left) and the goal swarm (right) are GMMs of 2-4
components whose covariances are sized so that `GMM_CAPACITY` robots fit at
`GMM_PEAK_DENSITY`; the map and the GMMs depend on the seed only, not on the robot count,
so the n20 ... n500 files of one seed share them (many more than `GMM_CAPACITY` robots
may not fit: a ScenarioError). Obstacles keep out of each component's
`KEEP_OUT_SIGMA` ellipse. Every value is rounded (millimetres, 1e-4 m^2, 1e-4 weights)
so files stay short and load back exactly.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely
from shapely import affinity

from swarmdiff_planner.robots import load_robot_spec
from swarmdiff_planner.scenario import Scenario, scenario_from_dict

ENVS = ("env1", "env2", "scatter", "maze")
DENSITIES = ("sparse", "middle", "dense")

# Environment I obstacle counts per density.
ENV1_COUNTS = {"sparse": 80, "middle": 150, "dense": 240}
ENV1_GAP = 2.0            # m, least distance between two obstacles and to the walls
ENV1_SIZE = (2.0, 7.5)    # m, range of the circumradius of an obstacle

# Environment II.
ENV2_WALL_THICKNESS = 2.0     # m
ENV2_PASSAGE_WIDTH = (2.0, 5.0)  # m
ENV2_SCATTER_COUNT = 40
ENV2_SCATTER_SIZE = (1.0, 3.0)   # m, circumradius of the small obstacles
ENV2_WALL_CLEAR = 4.0         # m, small obstacles keep this far from the walls

# Simulation swarms (env1, env2): point robots of 0.2 m (paper, Section V).
SIM_WORKSPACE = (0.0, 200.0, 0.0, 160.0)
SIM_MODEL = "point"
SIM_RADIUS = 0.2
GMM_CAPACITY = 500         # robots a start or goal GMM must hold
GMM_PEAK_DENSITY = 1.2     # robots / m^2 at a component's mean when holding its share
KEEP_OUT_SIGMA = 3.0       # obstacles stay out of each component's 3-sigma ellipse (+1 m)

# Lab scenes.
LAB_MODEL = "wheeltec_r550"
LAB_SPACING = 0.7          # m between neighbouring robots of a formation


def generate(env: str, density: str | None, robots: int, seed: int) -> Scenario:
    """A validated scenario of the given kind, deterministic by seed.

    Args:
        env: one of `ENVS`.
        density: `sparse`, `middle` or `dense` for env1 (None means dense, the paper's
            main setting); must be None for the other environments.
        robots: number of robots N >= 1.
        seed: any non-negative integer.

    Raises:
        ValueError: an unknown env or density, a density for an env without one, or
            more robots than the scene holds (ScenarioError, a ValueError).
    """
    if env not in ENVS:
        raise ValueError(f"env: must be one of {', '.join(ENVS)}, got {env!r}")
    if env != "env1" and density is not None:
        raise ValueError(f"density: only env1 has densities, not {env}")
    if density is not None and density not in DENSITIES:
        raise ValueError(f"density: must be one of {', '.join(DENSITIES)}, got {density!r}")
    if isinstance(robots, bool) or not isinstance(robots, int) or robots < 1:
        raise ValueError(f"robots: must be a positive integer, got {robots!r}")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ValueError(f"seed: must be a non-negative integer, got {seed!r}")
    if env == "env1":
        data = _env1(density or "dense", robots, seed)
    elif env == "env2":
        data = _env2(robots, seed)
    elif env == "scatter":
        data = _scatter(robots, seed)
    else:
        data = _maze(robots, seed)
    return scenario_from_dict(data, source=f"<generated {data['name']}>")


# ------------------------------------------------------------------ simulation swarms


@dataclass(frozen=True)
class _SwarmGMM:
    weights: list[float]
    means: list[list[float]]
    covariances: list[list[list[float]]]
    keep_out: shapely.Geometry


def _swarm_gmm(rng: np.random.Generator, x_center: float, y_lo: float, y_hi: float) -> _SwarmGMM:
    """A 2-4 component GMM stacked along y in [y_lo, y_hi] around x = x_center (metres)."""
    k = int(rng.integers(2, 5))
    w = rng.uniform(0.6, 1.4, k)
    w = np.round(w / w.sum(), 4)
    w[-1] = round(1.0 - float(w[:-1].sum()), 4)
    slot = (y_hi - y_lo) / k
    means = np.column_stack([
        x_center + rng.uniform(-4.0, 4.0, k),
        y_lo + slot * (np.arange(k) + 0.5 + rng.uniform(-0.15, 0.15, k)),
    ]).round(3)
    # sigma_1 * sigma_2 so that the component's share of GMM_CAPACITY has peak density
    # GMM_PEAK_DENSITY: n / (2 pi sigma_1 sigma_2).
    area = w * GMM_CAPACITY / (2.0 * np.pi * GMM_PEAK_DENSITY)
    aspect = rng.uniform(0.7, 1.4, k)
    theta = rng.uniform(0.0, np.pi, k)
    s1, s2 = np.sqrt(area * aspect), np.sqrt(area / aspect)
    c, s = np.cos(theta), np.sin(theta)
    rot = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)
    covs = np.einsum("kij,kj,klj->kil", rot, np.stack([s1**2, s2**2], -1), rot).round(4)
    covs[:, 1, 0] = covs[:, 0, 1]
    keep_out = shapely.union_all([
        affinity.rotate(affinity.scale(shapely.Point(m).buffer(1.0, quad_segs=16),
                                       KEEP_OUT_SIGMA * a + 1.0, KEEP_OUT_SIGMA * b + 1.0),
                        t, use_radians=True)
        for m, a, b, t in zip(means, s1, s2, theta, strict=True)
    ])
    return _SwarmGMM(w.tolist(), means.tolist(), covs.tolist(), keep_out)


def _random_convex(rng: np.random.Generator, center: np.ndarray, radius: float) -> shapely.Polygon:
    """Convex hull of 5-8 points at radius*[0.6, 1] around center, vertices rounded to mm."""
    m = int(rng.integers(5, 9))
    angle = rng.uniform(0.0, 2.0 * np.pi, m)
    rad = radius * rng.uniform(0.6, 1.0, m)
    pts = (center + rad[:, None] * np.column_stack([np.cos(angle), np.sin(angle)])).round(3)
    return shapely.MultiPoint(pts).convex_hull


def _place(rng: np.random.Generator, count: int, size: tuple[float, float],
           region: shapely.Polygon, avoid: shapely.Geometry, gap: float) -> list[shapely.Polygon]:
    """Place `count` random convex polygons (circumradius drawn from `size`, metres) inside
    `region`, outside `avoid`, pairwise at least `gap` metres apart, by rejection.
    Raises ValueError if they do not fit."""
    placed: list[shapely.Polygon] = []
    x0, y0, x1, y1 = region.bounds
    for _ in range(200 * count):
        if len(placed) == count:
            break
        poly = _random_convex(rng, rng.uniform([x0, y0], [x1, y1]), rng.uniform(*size))
        if poly.geom_type != "Polygon" or not region.contains(poly) or poly.intersects(avoid):
            continue
        if placed and np.any(shapely.dwithin(poly, np.array(placed, dtype=object), gap)):
            continue
        placed.append(poly)
    if len(placed) < count:
        raise ValueError(f"could place only {len(placed)} of {count} obstacles")
    return placed


def _vertices(poly: shapely.Polygon) -> list[list[float]]:
    """Exterior vertices (without the closing repeat), rounded to mm."""
    return np.asarray(poly.exterior.coords)[:-1].round(3).tolist()


def _sim_scenario(name: str, obstacles: list[shapely.Polygon], start: _SwarmGMM,
                  goal: _SwarmGMM, robots: int, rng: np.random.Generator) -> dict:
    x0, x1, y0, y1 = SIM_WORKSPACE
    seeds = rng.integers(0, 1_000_000, 2)

    def end(g: _SwarmGMM, seed: int) -> dict:
        return {"gmm": {"weights": g.weights, "means": g.means, "covariances": g.covariances},
                "count": robots, "seed": int(seed)}

    return {
        "name": name,
        "workspace": {"x_min": x0, "x_max": x1, "y_min": y0, "y_max": y1},
        "obstacles": [_vertices(p) for p in obstacles],
        "robots": {"radius": SIM_RADIUS, "model": SIM_MODEL, "start": end(start, seeds[0])},
        "goal": end(goal, seeds[1]),
    }


def _sim_swarms(rng: np.random.Generator) -> tuple[_SwarmGMM, _SwarmGMM]:
    """Start GMM on the left (x ~ 20 m), goal GMM on the right (x ~ 180 m)."""
    x0, x1, y0, y1 = SIM_WORKSPACE
    return (_swarm_gmm(rng, x0 + 20.0, y0 + 20.0, y1 - 20.0),
            _swarm_gmm(rng, x1 - 20.0, y0 + 20.0, y1 - 20.0))


def _env1(density: str, robots: int, seed: int) -> dict:
    rng = np.random.default_rng([seed, 1])
    start, goal = _sim_swarms(rng)
    x0, x1, y0, y1 = SIM_WORKSPACE
    region = shapely.box(x0 + ENV1_GAP, y0 + ENV1_GAP, x1 - ENV1_GAP, y1 - ENV1_GAP)
    # The densest map is drawn for every density and cut: a denser map extends a sparser one.
    obstacles = _place(np.random.default_rng([seed, 2]), ENV1_COUNTS["dense"], ENV1_SIZE,
                       region, start.keep_out.union(goal.keep_out), ENV1_GAP)
    return _sim_scenario(f"env1_{density}_n{robots}", obstacles[: ENV1_COUNTS[density]],
                         start, goal, robots, rng)


def _env2(robots: int, seed: int) -> dict:
    rng = np.random.default_rng([seed, 3])
    start, goal = _sim_swarms(rng)
    x0, x1, y0, y1 = SIM_WORKSPACE
    n_walls = int(rng.integers(2, 4))
    xs = np.linspace(55.0, 145.0, n_walls) + rng.uniform(-5.0, 5.0, n_walls)
    walls = []
    for x in xs.round(1):
        n_pass = int(rng.integers(3, 6))
        slot = (y1 - y0 - 10.0) / n_pass
        centers = y0 + 5.0 + slot * (np.arange(n_pass) + 0.5 + rng.uniform(-0.25, 0.25, n_pass))
        half = rng.uniform(*ENV2_PASSAGE_WIDTH, n_pass).round(1) / 2.0
        edges = np.concatenate([[y0], np.column_stack([centers - half, centers + half]).ravel(),
                                [y1]]).round(3).reshape(-1, 2)
        half_t = ENV2_WALL_THICKNESS / 2.0
        walls += [shapely.box(x - half_t, lo, x + half_t, hi) for lo, hi in edges]
    region = shapely.box(x0 + ENV1_GAP, y0 + ENV1_GAP, x1 - ENV1_GAP, y1 - ENV1_GAP)
    avoid = shapely.union_all([start.keep_out, goal.keep_out,
                               shapely.union_all(walls).buffer(ENV2_WALL_CLEAR)])
    scattered = _place(np.random.default_rng([seed, 4]), ENV2_SCATTER_COUNT, ENV2_SCATTER_SIZE,
                       region, avoid, ENV1_GAP)
    return _sim_scenario(f"env2_n{robots}", walls + scattered, start, goal, robots, rng)


# ------------------------------------------------------------------------ lab scenes


def _formation(rng: np.random.Generator, n: int, origin: tuple[float, float], cols: int,
               rows: int, step: tuple[float, float], name: str) -> list[list[float]]:
    """n robots on a cols x rows grid (row-major from origin, `step` metres apart per axis,
    signs giving the direction), each jittered by up to 5 cm; mm-rounded."""
    if n > cols * rows:
        raise ValueError(f"robots: the {name} scene holds at most {cols * rows}, got {n}")
    i = np.arange(n)
    pts = np.column_stack([origin[0] + step[0] * (i % cols), origin[1] + step[1] * (i // cols)])
    return (pts + rng.uniform(-0.05, 0.05, pts.shape)).round(3).tolist()


def _lab_scenario(name: str, size: tuple[float, float], obstacles: list[shapely.Polygon],
                  starts: list[list[float]], goals: list[list[float]]) -> dict:
    return {
        "name": name,
        "workspace": {"x_min": 0.0, "x_max": size[0], "y_min": 0.0, "y_max": size[1]},
        "obstacles": [_vertices(p) for p in obstacles],
        "robots": {"radius": load_robot_spec(LAB_MODEL).radius, "model": LAB_MODEL,
                   "start": {"positions": starts}},
        "goal": {"positions": goals},
    }


def _box(rng: np.random.Generator, cx: float, cy: float, w: float, h: float,
         tilt: float = 0.0) -> shapely.Polygon:
    """A w x h box (metres) centred at (cx, cy), turned by up to `tilt` radians."""
    box = shapely.box(cx - w / 2.0, cy - h / 2.0, cx + w / 2.0, cy + h / 2.0)
    return affinity.rotate(box, rng.uniform(-tilt, tilt), use_radians=True)


def _scatter(robots: int, seed: int) -> dict:
    """8 m x 6 m: start formation bottom-left, goal formation top-left, separated by a row
    of boxes pushed together (each overlapping the next by 5 cm) from the left wall to
    x ~ 6.8 m, so each robot detours around the row's end; loose boxes in the detour."""
    rng = np.random.default_rng([seed, 5])
    row_y = 3.0 + rng.uniform(-0.1, 0.1)
    widths = rng.uniform(1.0, 1.4, 5)
    widths *= 6.85 / (widths.sum() - 0.05 * (len(widths) - 1))
    lefts = np.concatenate([[0.0], np.cumsum(widths - 0.05)[:-1]])
    row = [_box(rng, x + w / 2.0, row_y + rng.uniform(-0.08, 0.08), w, 0.6)
           for x, w in zip(lefts, widths, strict=True)]
    loose = [
        _box(rng, 4.6 + rng.uniform(-0.1, 0.1), 1.0 + rng.uniform(-0.1, 0.1), 0.6, 0.6, 0.4),
        _box(rng, 4.6 + rng.uniform(-0.1, 0.1), 5.0 + rng.uniform(-0.1, 0.1), 0.6, 0.6, 0.4),
        _box(rng, 6.3 + rng.uniform(-0.1, 0.1), 1.9 + rng.uniform(-0.1, 0.1), 0.5, 0.5, 0.4),
        _box(rng, 6.3 + rng.uniform(-0.1, 0.1), 4.1 + rng.uniform(-0.1, 0.1), 0.5, 0.5, 0.4),
    ]
    starts = _formation(rng, robots, (0.6, 0.6), 4, 3, (LAB_SPACING, LAB_SPACING), "scatter")
    goals = _formation(rng, robots, (0.6, 5.4), 4, 3, (LAB_SPACING, -LAB_SPACING), "scatter")
    return _lab_scenario(f"scatter_{robots}", (8.0, 6.0), row + loose, starts, goals)


def _maze(robots: int, seed: int) -> dict:
    """8 m x 6 m: two 0.1 m walls across the arena at y ~ 2 m and y ~ 4 m with openings at
    alternate ends make an S-shaped route from the start formation (bottom channel, left)
    to the goal formation (top channel, right)."""
    rng = np.random.default_rng([seed, 6])
    t = 0.1
    ya, yb = 2.0 + rng.uniform(-0.05, 0.05), 4.0 + rng.uniform(-0.05, 0.05)
    open_a, open_b = rng.uniform(1.6, 1.9, 2)
    walls = [
        shapely.box(0.0, ya - t / 2, 8.0 - open_a, ya + t / 2),
        shapely.box(open_b, yb - t / 2, 8.0, yb + t / 2),
    ]
    starts = _formation(rng, robots, (0.6, 0.6), 6, 2, (LAB_SPACING, LAB_SPACING), "maze")
    goals = _formation(rng, robots, (6.0, 5.4), 6, 2, (-LAB_SPACING, -LAB_SPACING), "maze")
    return _lab_scenario(f"maze_{robots}", (8.0, 6.0), walls, starts, goals)
