"""Scenario files (design.md section 2): workspace, polygonal obstacles, robot starts and goals.

A scenario gives each swarm end (start, goal) either as explicit positions or as a GMM
that is sampled once, deterministically by its seed. Sampled points keep a clearance of
at least `radius + SAMPLING_MARGIN` from every obstacle and workspace wall, and lie at
least `2 * radius + SAMPLING_MARGIN` from each other. Explicit positions are only
required to satisfy the bare contract: clearance >= radius, separation >= 2 * radius.

Beyond the example in design.md: an end with `gmm` needs `count` and `seed`; an end with
`positions` may repeat the `count`; the goal count must equal the start count.
`robots.radius` defaults to the robot model's footprint radius and may not be smaller.
A relative model file (`*.yaml`) is looked up next to the scenario file.

Every problem with a file raises `ScenarioError`, whose message is one line
`<file>: <field path>: <what is wrong>`, e.g.
`env1.yaml: robots.start.gmm.covariances[0]: must be symmetric positive definite ...`.

Floats are written with Python's shortest exact representation, so save -> load gives
back bit-identical parameters and therefore identical sampled points; files stay short
because the generators round what they create (millimetres, 1e-4 m^2).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import shapely
import yaml
from scipy.spatial import cKDTree

from swarmdiff_planner.geometry import Obstacles, polygon_problem
from swarmdiff_planner.gmm import GMM, sample_free
from swarmdiff_planner.robots import RobotModelError, RobotSpec, load_robot_spec

# Extra clearance and separation (metres) that GMM-sampled points keep beyond the contract
# (radius from obstacles and walls, 2 * radius between robots), so a point that sits exactly
# on the limit does not turn into a collision after one rounding or one control step.
SAMPLING_MARGIN = 0.05

# |sum(weights) - 1| allowed; generators write weights rounded to 1e-4 with an exact sum.
WEIGHT_TOLERANCE = 1e-6

# Relative asymmetry |c01 - c10| / max|c| allowed in a covariance matrix.
_SYMMETRY_TOLERANCE = 1e-9

_TOP_FIELDS = ("name", "workspace", "obstacles", "robots", "goal")
_WORKSPACE_FIELDS = ("x_min", "x_max", "y_min", "y_max")
_ROBOTS_FIELDS = ("radius", "model", "start")
_END_FIELDS = ("positions", "gmm", "count", "seed")
_GMM_FIELDS = ("weights", "means", "covariances")

# Most robots one scenario end may ask for (a guard against a typo allocating gigabytes).
MAX_ROBOTS = 100_000


class ScenarioError(ValueError):
    """A scenario file or dict is malformed or infeasible.

    The message is one line `<file>: <field path>: <what is wrong>`; the three parts are
    also kept as `source`, `field` and `problem`.
    """

    def __init__(self, source: str, field: str, problem: str) -> None:
        self.source, self.field, self.problem = source, field, problem
        one_line = " ".join(f"{source}: {field}: {problem}".split())
        super().__init__(one_line)


@dataclass(frozen=True)
class Workspace:
    """Axis-aligned rectangular workspace, metres."""

    x_min: float
    x_max: float
    y_min: float
    y_max: float

    @property
    def width(self) -> float:
        """Extent along x, metres."""
        return self.x_max - self.x_min

    @property
    def height(self) -> float:
        """Extent along y, metres."""
        return self.y_max - self.y_min

    @property
    def area(self) -> float:
        """Area in m^2."""
        return self.width * self.height

    def contains(self, points: np.ndarray) -> np.ndarray:
        """(N,) bool: point (N, 2) lies inside the workspace or on its boundary."""
        return self.wall_distance(points) >= 0.0

    def wall_distance(self, points: np.ndarray) -> np.ndarray:
        """(N,) distance in metres from points (N, 2) to the nearest wall; negative outside."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        return np.minimum.reduce(
            [p[:, 0] - self.x_min, self.x_max - p[:, 0], p[:, 1] - self.y_min, self.y_max - p[:, 1]]
        )


@dataclass(frozen=True, eq=False)
class Scenario:
    """A validated planning problem.

    starts, goals: (N, 2) robot positions in metres (robot i starts at starts[i]; which
    robot ends at which goal is for the planner to decide). start_gmm / goal_gmm (with
    their seeds) are set when that end was given as a GMM, None for explicit positions.
    radius: robot footprint radius in metres used by every planner and metric; model:
    the robot model name (or path) as written in the file, robot: that model loaded.
    """

    name: str
    workspace: Workspace
    obstacles: Obstacles
    obstacle_vertices: list[np.ndarray]
    radius: float
    model: str
    robot: RobotSpec
    starts: np.ndarray
    goals: np.ndarray
    start_gmm: GMM | None = None
    goal_gmm: GMM | None = None
    start_seed: int | None = None
    goal_seed: int | None = None
    source: Path | None = None

    @property
    def n_robots(self) -> int:
        """Number of robots N."""
        return len(self.starts)

    def clearance(self, points: np.ndarray, cap: float = np.inf) -> np.ndarray:
        """(M,) metres from points (M, 2) to the nearest obstacle or wall, negative if blocked,
        at most `cap` (faster: `Obstacles.signed_distance`)."""
        return _clearance(self.obstacles, self.workspace, cap)(points)


def _clearance(obstacles: Obstacles, workspace: Workspace, cap: float = np.inf
               ) -> Callable[[np.ndarray], np.ndarray]:
    """points (M, 2) -> (M,) distance to the nearest obstacle or wall, metres, at most `cap`."""
    return lambda p: np.minimum(obstacles.signed_distance(p, cap), workspace.wall_distance(p))


# ---------------------------------------------------------------------------- parsing


class _Reader:
    """Typed access to the raw YAML data with field paths for the error messages."""

    def __init__(self, source: str) -> None:
        self.source = source

    def fail(self, field: str, problem: str) -> ScenarioError:
        return ScenarioError(self.source, field, problem)

    def mapping(self, value: Any, field: str, allowed: tuple[str, ...]) -> dict:
        if not isinstance(value, dict):
            raise self.fail(field or "top level", f"must be a mapping with fields "
                                                  f"{', '.join(allowed)}, got {_show(value)}")
        for key in value:
            if key not in allowed:
                raise self.fail(_join(field, key),
                                f"unknown field (expected one of {', '.join(allowed)})")
        return value

    def need(self, data: dict, field: str, key: str) -> Any:
        if key not in data:
            raise self.fail(_join(field, key), "missing")
        return data[key]

    def number(self, value: Any, field: str) -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise self.fail(field, f"must be a number, got {_show(value)}")
        x = _finite(value)
        if x is None:
            raise self.fail(field, f"must be finite, got {_show(value)}")
        return x

    def positive(self, value: Any, field: str) -> float:
        x = self.number(value, field)
        if x <= 0.0:
            raise self.fail(field, f"must be positive, got {x}")
        return x

    def integer(self, value: Any, field: str, minimum: int, maximum: int | None = None) -> int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.fail(field, f"must be an integer, got {_show(value)}")
        if value < minimum:
            raise self.fail(field, f"must be at least {minimum}, got {value}")
        if maximum is not None and value > maximum:
            raise self.fail(field, f"must be at most {maximum}, got {_show(value)}")
        return value

    def sequence(self, value: Any, field: str, what: str) -> list:
        if not isinstance(value, list):
            raise self.fail(field, f"must be a list of {what}, got {_show(value)}")
        return value

    def point(self, value: Any, field: str) -> np.ndarray:
        if (not isinstance(value, list) or len(value) != 2
                or any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in value)):
            raise self.fail(field, f"must be a point [x, y] of two numbers, got {_show(value)}")
        p = [_finite(v) for v in value]
        if None in p:
            raise self.fail(field, f"must be finite, got {_show(value)}")
        return np.array(p)

    def points(self, value: Any, field: str, min_count: int = 0) -> np.ndarray:
        items = self.sequence(value, field, "points [x, y]")
        if len(items) < min_count:
            raise self.fail(field, f"needs at least {min_count} points, got {len(items)}")
        return np.array([self.point(v, f"{field}[{i}]") for i, v in enumerate(items)]
                        ).reshape(-1, 2)

    def matrix2(self, value: Any, field: str) -> np.ndarray:
        rows = self.sequence(value, field, "two rows [a, b]")
        if len(rows) != 2:
            raise self.fail(field, f"must be a 2x2 matrix [[a, b], [c, d]], got {_show(value)}")
        return np.array([self.point(r, f"{field}[{i}]") for i, r in enumerate(rows)])


def _finite(value: int | float) -> float | None:
    """value as a float, or None if it is infinite, NaN or too large for a float."""
    try:
        x = float(value)
    except OverflowError:
        return None
    return x if np.isfinite(x) else None


def _join(field: str, key: Any) -> str:
    return f"{field}.{key}" if field else str(key)


def _show(value: Any, limit: int = 60) -> str:
    """Short one-line rendering of a user value for an error message."""
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _parse_workspace(r: _Reader, value: Any) -> Workspace:
    data = r.mapping(value, "workspace", _WORKSPACE_FIELDS)
    ws = Workspace(*(r.number(r.need(data, "workspace", k), f"workspace.{k}")
                     for k in _WORKSPACE_FIELDS))
    if ws.width <= 0.0 or ws.height <= 0.0:
        raise r.fail("workspace", f"has zero or negative area (width {ws.width} m, "
                                  f"height {ws.height} m): need x_max > x_min and y_max > y_min")
    return ws


def _parse_obstacles(r: _Reader, value: Any) -> list[np.ndarray]:
    polygons = []
    for i, poly in enumerate(r.sequence(value, "obstacles", "polygons")):
        field = f"obstacles[{i}]"
        vertices = r.points(poly, field)
        problem = polygon_problem(vertices)
        if problem is not None:
            raise r.fail(field, problem)
        polygons.append(vertices)
    return polygons


def _parse_gmm(r: _Reader, value: Any, field: str) -> GMM:
    data = r.mapping(value, field, _GMM_FIELDS)
    raw_w = r.sequence(r.need(data, field, "weights"), f"{field}.weights", "numbers")
    if not raw_w:
        raise r.fail(f"{field}.weights", "needs at least one component")
    weights = np.array([r.number(w, f"{field}.weights[{i}]") for i, w in enumerate(raw_w)])
    k = len(weights)
    if np.any(weights < 0.0):
        i = int(np.flatnonzero(weights < 0.0)[0])
        raise r.fail(f"{field}.weights[{i}]", f"must not be negative, got {weights[i]}")
    if abs(weights.sum() - 1.0) > WEIGHT_TOLERANCE:
        raise r.fail(f"{field}.weights", f"must sum to 1, sum is {weights.sum():.9g}")
    means = r.points(r.need(data, field, "means"), f"{field}.means")
    if len(means) != k:
        raise r.fail(f"{field}.means", f"{len(means)} means for {k} weights")
    raw_c = r.sequence(r.need(data, field, "covariances"), f"{field}.covariances",
                       "2x2 matrices")
    if len(raw_c) != k:
        raise r.fail(f"{field}.covariances", f"{len(raw_c)} covariances for {k} weights")
    covs = np.array([r.matrix2(c, f"{field}.covariances[{i}]") for i, c in enumerate(raw_c)])
    for i, c in enumerate(covs):
        asym = abs(c[0, 1] - c[1, 0])
        eig = np.linalg.eigvalsh(0.5 * (c + c.T))
        if asym > _SYMMETRY_TOLERANCE * np.abs(c).max() or eig[0] <= 0.0:
            raise r.fail(f"{field}.covariances[{i}]",
                         f"must be symmetric positive definite, got {c.tolist()} "
                         f"(eigenvalues {eig[0]:.4g}, {eig[1]:.4g} m^2)")
    return GMM(weights, means, covs)


@dataclass(frozen=True)
class _End:
    """One parsed swarm end (start or goal)."""

    points: np.ndarray
    gmm: GMM | None
    seed: int | None


def _parse_end(r: _Reader, value: Any, field: str, count_from: tuple[str, int] | None,
               obstacles: Obstacles, workspace: Workspace, radius: float) -> _End:
    """Parse `robots.start` / `goal`; `count_from` is (field, N) the count must agree with."""
    data = r.mapping(value, field, _END_FIELDS)
    has_pos, has_gmm = "positions" in data, "gmm" in data
    if has_pos == has_gmm:
        raise r.fail(field, "give exactly one of positions or gmm")
    count = None
    if "count" in data:
        count = r.integer(data["count"], f"{field}.count", 1, MAX_ROBOTS)
    if count is not None and count_from is not None and count != count_from[1]:
        raise r.fail(f"{field}.count", f"is {count} but {count_from[0]} gives "
                                       f"{count_from[1]} robots")
    if has_pos:
        if "seed" in data:
            raise r.fail(f"{field}.seed", "only used with gmm (positions are explicit)")
        pts = r.points(data["positions"], f"{field}.positions", min_count=1)
        if len(pts) > MAX_ROBOTS:
            raise r.fail(f"{field}.positions", f"more than {MAX_ROBOTS} robots")
        expected = count if count is not None else (count_from[1] if count_from else None)
        if expected is not None and len(pts) != expected:
            source = f"{field}.count" if count is not None else count_from[0]
            raise r.fail(f"{field}.positions", f"{len(pts)} positions but {source} gives "
                                               f"{expected} robots")
        _check_explicit(r, pts, f"{field}.positions", obstacles, workspace, radius)
        return _End(pts, None, None)
    gmm = _parse_gmm(r, data["gmm"], f"{field}.gmm")
    if count is None:
        raise r.fail(f"{field}.count", "missing (required with gmm)")
    seed = r.integer(r.need(data, field, "seed"), f"{field}.seed", 0)
    try:
        pts = sample_free(gmm, count, seed, _clearance(obstacles, workspace),
                          min_clearance=radius + SAMPLING_MARGIN,
                          min_separation=2.0 * radius + SAMPLING_MARGIN)
    except ValueError as exc:
        raise r.fail(f"{field}.gmm", str(exc)) from None
    return _End(pts, gmm, seed)


def _check_explicit(r: _Reader, pts: np.ndarray, field: str, obstacles: Obstacles,
                    workspace: Workspace, radius: float) -> None:
    """Explicit positions (N, 2): inside the workspace, >= radius from obstacles and walls,
    >= 2 * radius from each other."""
    wall = workspace.wall_distance(pts)
    obst = obstacles.signed_distance(pts)
    bad = np.flatnonzero(np.minimum(wall, obst) < radius)
    if len(bad):
        i = int(bad[0])
        if wall[i] < 0.0:
            where = "outside the workspace"
        elif obst[i] <= 0.0:
            where = "inside an obstacle"
        elif obst[i] < wall[i]:
            where = f"only {obst[i]:.3f} m from an obstacle, less than the radius {radius} m"
        else:
            where = (f"only {wall[i]:.3f} m from the workspace boundary, less than the "
                     f"radius {radius} m")
        raise r.fail(f"{field}[{i}]", f"{pts[i].tolist()} is {where}")
    pairs = cKDTree(pts).query_pairs(2.0 * radius, output_type="ndarray")
    if len(pairs):
        d = np.linalg.norm(pts[pairs[:, 0]] - pts[pairs[:, 1]], axis=1)
        close = np.flatnonzero(d < 2.0 * radius)
        if len(close):
            i, j = sorted(pairs[close[np.argmin(d[close])]].tolist())
            raise r.fail(f"{field}[{j}]", f"is {d[close].min():.3f} m from {field}[{i}], "
                                          f"less than 2 * radius = {2.0 * radius} m")


def _parse_model(r: _Reader, value: Any, base: Path | None) -> tuple[str, RobotSpec]:
    if not isinstance(value, str) or not value:
        raise r.fail("robots.model", f"must be a robot model name or file, got {_show(value)}")
    model: str | Path = value
    if Path(value).suffix in (".yaml", ".yml") and base is not None:
        model = base / value  # a relative model file is looked up next to the scenario
    try:
        return value, load_robot_spec(model)
    except RobotModelError as exc:
        raise r.fail("robots.model", str(exc)) from None


def scenario_from_dict(data: Any, source: str | Path = "<scenario>") -> Scenario:
    """Validate a scenario given as the YAML structure of design.md section 2.

    Args:
        data: the parsed YAML (nested dicts, lists, numbers).
        source: file name used in error messages and kept as `Scenario.source` if a path.

    Raises:
        ScenarioError: one line naming the source, the field path and the problem.
    """
    src = Path(source) if isinstance(source, Path) else None
    r = _Reader(str(source))
    top = r.mapping(data, "", _TOP_FIELDS)
    name = r.need(top, "", "name")
    if not isinstance(name, str) or not name.strip():
        raise r.fail("name", f"must be a non-empty string, got {_show(name)}")
    workspace = _parse_workspace(r, r.need(top, "", "workspace"))
    polygons = _parse_obstacles(r, r.need(top, "", "obstacles"))
    obstacles = Obstacles(polygons)

    robots = r.mapping(r.need(top, "", "robots"), "robots", _ROBOTS_FIELDS)
    model, spec = _parse_model(r, r.need(robots, "robots", "model"),
                               src.parent if src is not None else None)
    radius = spec.radius
    if "radius" in robots:
        radius = r.positive(robots["radius"], "robots.radius")
        if radius < spec.radius:
            raise r.fail("robots.radius", f"{radius} m is smaller than the footprint radius "
                                          f"{spec.radius} m of robot model {model!r}")

    start = _parse_end(r, r.need(robots, "robots", "start"), "robots.start", None,
                       obstacles, workspace, radius)
    n = len(start.points)
    start_count_field = "robots.start.count" if start.gmm is not None else \
        "robots.start.positions"
    goal = _parse_end(r, r.need(top, "", "goal"), "goal", (start_count_field, n),
                      obstacles, workspace, radius)
    return Scenario(name=name, workspace=workspace, obstacles=obstacles,
                    obstacle_vertices=polygons, radius=radius, model=model, robot=spec,
                    starts=start.points, goals=goal.points, start_gmm=start.gmm,
                    goal_gmm=goal.gmm, start_seed=start.seed, goal_seed=goal.seed, source=src)


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario YAML file; raises ScenarioError (one line) if bad."""
    path = Path(path)
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise ScenarioError(str(path), "file", f"cannot read ({exc.__class__.__name__}: "
                                               f"{getattr(exc, 'strerror', None) or exc})"
                            ) from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"line {mark.line + 1}, column {mark.column + 1}" if mark else "file"
        problem = getattr(exc, "problem", None) or exc.__class__.__name__
        raise ScenarioError(str(path), where, f"not valid YAML ({problem})") from None
    return scenario_from_dict(data, path)


# ---------------------------------------------------------------------------- writing


def _end_to_dict(points: np.ndarray, gmm: GMM | None, seed: int | None) -> dict:
    if gmm is None:
        return {"positions": points.tolist()}
    return {
        "gmm": {"weights": gmm.weights.tolist(), "means": gmm.means.tolist(),
                "covariances": gmm.covs.tolist()},
        "count": len(points),
        "seed": seed,
    }


def scenario_to_dict(s: Scenario) -> dict:
    """The YAML structure of design.md section 2 (plain dicts, lists, floats) for `s`.

    An end made from a GMM is written as that GMM, count and seed (it samples back to the
    same points); explicit positions are written as positions.
    """
    robots = {"radius": float(s.radius), "model": s.model,
              "start": _end_to_dict(s.starts, s.start_gmm, s.start_seed)}
    return {
        "name": s.name,
        "workspace": {k: float(getattr(s.workspace, k)) for k in _WORKSPACE_FIELDS},
        "obstacles": [np.asarray(v, dtype=np.float64).tolist() for v in s.obstacle_vertices],
        "robots": robots,
        "goal": _end_to_dict(s.goals, s.goal_gmm, s.goal_seed),
    }


class _Flow(list):
    """A list the YAML writer puts on one line."""


class _FlowMap(dict):
    """A mapping the YAML writer puts on one line."""


class _Dumper(yaml.SafeDumper):
    pass


_Dumper.add_representer(
    _Flow, lambda d, v: d.represent_sequence("tag:yaml.org,2002:seq", v, flow_style=True))
_Dumper.add_representer(
    _FlowMap, lambda d, v: d.represent_mapping("tag:yaml.org,2002:map", v, flow_style=True))


def _styled(value: Any, key: str = "") -> Any:
    """Flow style for the workspace and numeric lists (a polygon, weights, means, covariances
    on one line each); positions one point per line."""
    if key == "workspace":
        return _FlowMap(value)
    if isinstance(value, dict):
        return {k: _styled(v, k) for k, v in value.items()}
    if isinstance(value, list):
        if key in ("obstacles", "positions"):
            return [_Flow(v) for v in value]
        return _Flow(value)
    return value


def save_scenario(s: Scenario, path: str | Path) -> None:
    """Write `s` as a scenario YAML file (design.md section 2) that loads back identically."""
    text = yaml.dump(_styled(scenario_to_dict(s)), Dumper=_Dumper, sort_keys=False, width=10_000,
                     default_flow_style=False)
    Path(path).write_text(text)


def obstacle_union_area(s: Scenario) -> float:
    """Area in m^2 of the workspace covered by obstacles (overlaps counted once)."""
    box = shapely.box(s.workspace.x_min, s.workspace.y_min, s.workspace.x_max, s.workspace.y_max)
    if not s.obstacle_vertices:
        return 0.0
    return float(shapely.union_all(s.obstacles.polygons).intersection(box).area)
