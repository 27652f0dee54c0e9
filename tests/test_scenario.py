"""Scenario files, generators and the `scenario` CLI (design.md sections 2 and 3)."""

from __future__ import annotations

import argparse
import copy
import subprocess
import sys

import numpy as np
import pytest
import shapely
import yaml
from scipy.optimize import linear_sum_assignment
from scipy.sparse.csgraph import csgraph_from_dense, dijkstra
from scipy.spatial.distance import pdist

from swarmdiff_planner import scenario_cli
from swarmdiff_planner.generators import ENV1_COUNTS, generate
from swarmdiff_planner.paths import REPO_ROOT, SCENARIOS_DIR
from swarmdiff_planner.scenario import (
    SAMPLING_MARGIN,
    Scenario,
    ScenarioError,
    load_scenario,
    save_scenario,
    scenario_from_dict,
    scenario_to_dict,
)

# (file stem, generate() arguments) of every committed example; regenerate.sh uses seed 1.
COMMITTED = (
    [(f"env1_{d}_n{n}", ("env1", d, n, 1)) for d in ("sparse", "middle", "dense")
     for n in (20, 50, 100, 500)]
    + [(f"env2_n{n}", ("env2", None, n, 1)) for n in (20, 50, 100, 500)]
    + [("scatter_10", ("scatter", None, 10, 1)), ("maze_10", ("maze", None, 10, 1))]
)


def _check(paths: list) -> int:
    return scenario_cli.run(argparse.Namespace(scenario_command="check", files=paths))


def test_committed_scenarios_check_ok(capsys: pytest.CaptureFixture) -> None:
    paths = [SCENARIOS_DIR / f"{stem}.yaml" for stem, _ in COMMITTED]
    assert _check(paths) == 0
    out = capsys.readouterr().out.splitlines()
    assert len(out) == len(paths)
    assert all(line.startswith(f"OK {p}: ") for line, p in zip(out, paths, strict=True))


@pytest.mark.parametrize(("stem", "args"), COMMITTED, ids=[c[0] for c in COMMITTED])
def test_committed_scenario_is_valid_and_current(stem: str, args: tuple) -> None:
    s = load_scenario(SCENARIOS_DIR / f"{stem}.yaml")
    assert s.name == stem
    assert s.n_robots == args[2] and s.goals.shape == (args[2], 2)
    for pts in (s.starts, s.goals):
        assert np.all(s.clearance(pts) >= s.radius)
        assert pdist(pts).min() >= 2.0 * s.radius
    # The committed file is what the generator writes today (regenerate.sh is up to date).
    on_disk = yaml.safe_load((SCENARIOS_DIR / f"{stem}.yaml").read_text())
    assert scenario_to_dict(generate(*args)) == on_disk


def _ellipse_grid(mean: np.ndarray, cov: np.ndarray, sigmas: float) -> np.ndarray:
    """Points (M, 2) filling the `sigmas` ellipse of N(mean, cov)."""
    u = np.stack(np.meshgrid(np.linspace(-1, 1, 41), np.linspace(-1, 1, 41)), -1).reshape(-1, 2)
    u = u[np.sum(u**2, axis=1) <= 1.0]
    return mean + sigmas * u @ np.linalg.cholesky(cov).T


@pytest.mark.parametrize("stem", ["env1_dense_n500", "env2_n500"])
def test_simulation_swarm_regions_are_free_and_dense_enough(stem: str) -> None:
    s = load_scenario(SCENARIOS_DIR / f"{stem}.yaml")
    for gmm, pts in ((s.start_gmm, s.starts), (s.goal_gmm, s.goals)):
        assert 2 <= gmm.k <= 4
        for mean, cov in zip(gmm.means, gmm.covs, strict=True):
            grid = _ellipse_grid(mean, cov, 3.0)
            grid = grid[s.workspace.contains(grid)]
            assert np.all(s.obstacles.signed_distance(grid) > 0.0)
        assert np.all(s.clearance(pts) >= s.radius + SAMPLING_MARGIN)
        assert pdist(pts).min() >= 2.0 * s.radius + SAMPLING_MARGIN
    assert np.all(s.starts[:, 0] < 50.0) and np.all(s.goals[:, 0] > 150.0)


def test_densities_nest_and_grow() -> None:
    maps = {d: generate("env1", d, 20, 5).obstacle_vertices for d in ENV1_COUNTS}
    assert [len(maps[d]) for d in ("sparse", "middle", "dense")] == sorted(ENV1_COUNTS.values())
    for a, b in zip(maps["sparse"], maps["dense"], strict=False):
        np.testing.assert_array_equal(a, b)


def test_same_seed_same_scenario_other_seed_differs() -> None:
    a, b, c = (generate("env1", "middle", 50, seed) for seed in (3, 3, 4))
    assert scenario_to_dict(a) == scenario_to_dict(b)
    np.testing.assert_array_equal(a.starts, b.starts)
    np.testing.assert_array_equal(a.goals, b.goals)
    assert scenario_to_dict(a)["obstacles"] != scenario_to_dict(c)["obstacles"]
    assert not np.array_equal(a.starts, c.starts)
    m1, m2 = generate("maze", None, 10, 1), generate("maze", None, 10, 2)
    assert not np.array_equal(m1.starts, m2.starts)


@pytest.mark.parametrize(("env", "density"), [("env1", "sparse"), ("env2", None),
                                              ("scatter", None)])
def test_save_load_round_trip(tmp_path, env: str, density: str | None) -> None:
    s = generate(env, density, 30 if env.startswith("env") else 10, 7)
    save_scenario(s, tmp_path / "s.yaml")
    t = load_scenario(tmp_path / "s.yaml")
    np.testing.assert_array_equal(s.starts, t.starts)
    np.testing.assert_array_equal(s.goals, t.goals)
    assert scenario_to_dict(s) == scenario_to_dict(t)
    save_scenario(t, tmp_path / "t.yaml")
    assert (tmp_path / "s.yaml").read_text() == (tmp_path / "t.yaml").read_text()


def _geodesic_mean(s: Scenario) -> float:
    """Mean optimal-assignment shortest path (m) for robot centres: visibility graph around
    the obstacles inflated by the radius, inside the workspace shrunk by the radius."""
    r = s.radius
    inflated = [shapely.Polygon(v).buffer(r, quad_segs=4) for v in s.obstacle_vertices]
    room = shapely.box(s.workspace.x_min + r, s.workspace.y_min + r,
                       s.workspace.x_max - r, s.workspace.y_max - r)
    blocked = shapely.union_all(inflated).buffer(-1e-6)
    corners = np.concatenate([np.asarray(p.exterior.coords)[:-1] for p in inflated])
    corners = corners[shapely.contains_xy(room, *corners.T)
                      & ~shapely.contains_xy(blocked, *corners.T)]
    nodes = np.concatenate([s.starts, s.goals, corners])
    i, j = np.triu_indices(len(nodes), 1)
    segments = shapely.linestrings(np.stack([nodes[i], nodes[j]], axis=1))
    free = ~shapely.intersects(segments, blocked) & shapely.within(segments, room)
    weights = np.full((len(nodes), len(nodes)), np.inf)
    weights[i[free], j[free]] = np.linalg.norm(nodes[i[free]] - nodes[j[free]], axis=1)
    n = s.n_robots
    dist = dijkstra(csgraph_from_dense(weights, null_value=np.inf), directed=False,
                    indices=np.arange(n))[:, n:2 * n]
    rows, cols = linear_sum_assignment(dist)
    return float(dist[rows, cols].mean())


@pytest.mark.parametrize("stem", ["scatter_10", "maze_10"])
def test_lab_scenes_match_the_paper(stem: str) -> None:
    s = load_scenario(SCENARIOS_DIR / f"{stem}.yaml")
    assert s.model == "wheeltec_r550" and s.radius == s.robot.radius
    assert s.n_robots == 10 and s.workspace.width == 8.0 and s.workspace.height == 6.0
    assert 12.0 <= _geodesic_mean(s) <= 14.0  # paper, Table III: 12.6 m and 13.7 m


# ------------------------------------------------------------------ malformed files

BASE = {
    "name": "tiny",
    "workspace": {"x_min": 0.0, "x_max": 20.0, "y_min": 0.0, "y_max": 10.0},
    "obstacles": [[[9.0, 4.0], [11.0, 4.0], [11.0, 6.0], [9.0, 6.0]]],
    "robots": {
        "radius": 0.2,
        "model": "point",
        "start": {"gmm": {"weights": [0.5, 0.5], "means": [[3.0, 3.0], [3.0, 7.0]],
                          "covariances": [[[1.0, 0.0], [0.0, 1.0]], [[1.0, 0.2], [0.2, 1.0]]]},
                  "count": 5, "seed": 1},
    },
    "goal": {"positions": [[17.0, 2.0], [17.0, 4.0], [17.0, 6.0], [17.0, 8.0], [15.0, 5.0]]},
}


def _set(path: tuple, value: object) -> dict:
    data = copy.deepcopy(BASE)
    node = data
    for key in path[:-1]:
        node = node[key]
    if value is _DELETE:
        del node[path[-1]]
    else:
        node[path[-1]] = value
    return data


_DELETE = object()
_START = ("robots", "start")
_GMM = ("robots", "start", "gmm")

MALFORMED = {
    "missing field": (_set(("workspace",), _DELETE), "workspace", "missing"),
    "unknown field": (_set(("colour",), "red"), "colour", "unknown field"),
    "non-numeric vertex": (_set(("obstacles",), [[[0, 0], ["a", 2], [1, 1]]]),
                           "obstacles[0][1]", "two numbers"),
    "self-intersecting polygon": (_set(("obstacles",), [[[8, 4], [12, 6], [12, 4], [8, 6]]]),
                                  "obstacles[0]", "self-intersecting"),
    "NaN vertex": (_set(("obstacles",), [[[0, 0], [float("nan"), 2], [1, 1]]]),
                   "obstacles[0][1]", "finite"),
    "huge count": (_set((*_START, "count"), 10**12), "robots.start.count", "at most"),
    "two-vertex polygon": (_set(("obstacles",), [[[8, 4], [12, 6]]]), "obstacles[0]",
                           "at least 3"),
    "zero-area workspace": (_set(("workspace", "x_max"), 0.0), "workspace", "zero"),
    "non-SPD covariance": (_set((*_GMM, "covariances"),
                                [[[1.0, 2.0], [2.0, 1.0]], [[1.0, 0.0], [0.0, 1.0]]]),
                           "robots.start.gmm.covariances[0]", "positive definite"),
    "asymmetric covariance": (_set((*_GMM, "covariances"),
                                   [[[1.0, 0.0], [0.0, 1.0]], [[1.0, 0.1], [0.0, 1.0]]]),
                              "robots.start.gmm.covariances[1]", "symmetric"),
    "weights do not sum to 1": (_set((*_GMM, "weights"), [0.5, 0.6]),
                                "robots.start.gmm.weights", "sum to 1"),
    "negative weight": (_set((*_GMM, "weights"), [1.5, -0.5]), "robots.start.gmm.weights[1]",
                        "negative"),
    "means disagree with weights": (_set((*_GMM, "means"), [[3.0, 3.0]]),
                                    "robots.start.gmm.means", "1 means for 2 weights"),
    "counts disagree": (_set(("goal", "count"), 4), "goal.count", "robots.start.count"),
    "positions disagree with count": (_set(("goal", "positions"), BASE["goal"]["positions"][:4]),
                                      "goal.positions", "4 positions"),
    "goal inside an obstacle": (_set(("goal", "positions"), [[10.0, 5.0]] * 5),
                                "goal.positions[0]", "inside an obstacle"),
    "start inside an obstacle": (_set(_START, {"positions": [[10.0, 5.0], [1, 1], [1, 2],
                                                             [1, 3], [1, 4]]}),
                                 "robots.start.positions[0]", "obstacle"),
    "start closer than the radius": (_set(_START, {"positions": [[8.9, 5.0], [1, 1], [1, 2],
                                                                 [1, 3], [1, 4]]}),
                                     "robots.start.positions[0]", "from an obstacle, less than"),
    "start too close to a wall": (_set(_START, {"positions": [[0.1, 5.0], [1, 1], [1, 2],
                                                              [1, 3], [1, 4]]}),
                                  "robots.start.positions[0]", "from the workspace boundary"),
    "start outside the workspace": (_set(_START, {"positions": [[1, 1], [1, 2], [1, 3], [1, 4],
                                                                [25.0, 5.0]]}),
                                    "robots.start.positions[4]", "outside the workspace"),
    "robots too close": (_set(("goal", "positions"), [[17, 2], [17, 4], [17, 6], [17, 8],
                                                      [17.3, 8]]),
                         "goal.positions[4]", "2 * radius"),
    "unknown robot model": (_set(("robots", "model"), "hovercraft"), "robots.model",
                            "hovercraft"),
    "radius below the footprint": (_set(("robots", "model"), "wheeltec_r550"), "robots.radius",
                                   "footprint"),
    "GMM cannot hold the robots": (_set(_GMM, {"weights": [1.0], "means": [[10.0, 5.0]],
                                               "covariances": [[[0.01, 0.0], [0.0, 0.01]]]}),
                                   "robots.start.gmm", "could place only"),
    "negative seed": (_set((*_START, "seed"), -1), "robots.start.seed", "at least 0"),
    "positions and gmm": (_set((*_START, "positions"), [[1, 1]]), "robots.start",
                          "exactly one"),
    "top level not a mapping": ([1, 2], "top level", "mapping"),
}


@pytest.mark.parametrize("case", list(MALFORMED), ids=list(MALFORMED))
def test_malformed_file_names_the_field(tmp_path, case: str) -> None:
    data, field, problem = MALFORMED[case]
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(ScenarioError) as err:
        load_scenario(path)
    message = str(err.value)
    assert "\n" not in message
    assert message.startswith(f"{path}: {field}: "), message
    assert problem in message, message


def test_base_of_the_malformed_cases_is_valid() -> None:
    s = scenario_from_dict(BASE, "base")
    assert s.n_robots == 5 and len(s.obstacles) == 1


def test_bad_yaml_and_missing_file(tmp_path) -> None:
    path = tmp_path / "bad.yaml"
    path.write_text("name: x\nworkspace: {x_min: 0\nrobots: [\n")
    with pytest.raises(ScenarioError, match=r"bad\.yaml: line \d+, column \d+: not valid YAML"):
        load_scenario(path)
    with pytest.raises(ScenarioError, match="missing.yaml: file: cannot read"):
        load_scenario(tmp_path / "missing.yaml")


def test_generate_rejects_bad_arguments() -> None:
    with pytest.raises(ValueError, match="only env1 has densities"):
        generate("maze", "dense", 10, 1)
    with pytest.raises(ValueError, match="holds at most"):
        generate("scatter", None, 50, 1)
    with pytest.raises(ValueError, match="env: must be one of"):
        generate("env3", None, 10, 1)


# ------------------------------------------------------------------------------ CLI


def test_cli_generate_then_check(tmp_path, capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "g.yaml"
    args = argparse.Namespace(scenario_command="generate", env="env2", density=None, robots=12,
                              seed=2, output=out)
    assert scenario_cli.run(args) == 0
    assert load_scenario(out).n_robots == 12
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump(_set(("goal", "count"), 3)))
    assert _check([out, bad]) == 2
    captured = capsys.readouterr()
    lines = captured.out.splitlines()
    assert len(lines) == 2 and lines[0].startswith(f"wrote {out}: env2_n12, 12 robots")
    assert lines[1].startswith(f"OK {out}: env2_n12, 12 robots")
    assert captured.err.strip() == f"{bad}: goal.count: is 3 but robots.start.count gives 5 robots"


def test_cli_bad_file_exits_2_with_one_line(tmp_path) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump(_set(("obstacles",), [[[0, 0], ["a", 2], [1, 1]]])))
    proc = subprocess.run([sys.executable, "-m", "swarmdiff_planner.cli", "scenario", "check",
                           str(bad)], capture_output=True, text=True, cwd=REPO_ROOT, timeout=60)
    assert proc.returncode == 2
    assert proc.stdout == ""
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in proc.stderr
    assert lines[0].startswith(f"{bad}: obstacles[0][1]: ")
