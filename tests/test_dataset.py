"""Training dataset: shard round trip, determinism, resume, corrupt shards, report, CLI."""

import dataclasses
import hashlib
import json
import shutil
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from swarmdiff_planner import cli
from swarmdiff_planner.dataset import (
    DEFAULT_MIX,
    LAB_KINDS,
    DatasetConfig,
    DatasetError,
    _assemble,
    _exactly_safe,
    _make_map,
    dataset_report,
    exact_margins,
    generate_dataset,
    load_dataset,
    load_shard,
    shard_name,
)
from swarmdiff_planner.gaussian import cvar_factor
from swarmdiff_planner.generators import generate
from swarmdiff_planner.geometry import Obstacles
from swarmdiff_planner.world import World

# Six maps in three shards: arenas and 200 m maps, coarse grids and small roadmaps.
CFG = DatasetConfig(maps=6, pairs_per_map=5, seed=3, shard_maps=2,
                    mix=(("scatter", 1.0), ("maze", 1.0), ("env1_sparse", 1.0)),
                    sim_resolution=0.5, lab_resolution=0.05, sim_nodes=1500, lab_nodes=1200)


def _digests(directory: Path) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(directory.glob("shard_*.npz"))}


@pytest.fixture(scope="module")
def full(tmp_path_factory) -> Path:
    directory = tmp_path_factory.mktemp("full")
    generate_dataset(directory, CFG, workers=1, progress=False)
    return directory


def test_round_trip_shapes_dtypes_endpoints(full):
    ds = load_dataset(full)
    m = len(ds)
    assert 0 < m <= CFG.maps * CFG.pairs_per_map
    assert ds.trajectories.shape == (m, 256, 5) and ds.trajectories.dtype == np.float32
    assert ds.starts.shape == ds.goals.shape == (m, 5) and ds.starts.dtype == np.float32
    assert ds.map_index.shape == (m,) and ds.map_index.dtype == np.int32
    assert ds.esdf.shape == (CFG.maps, 64, 64) and ds.esdf.dtype == np.float32
    np.testing.assert_array_equal(ds.map_ids, np.arange(CFG.maps))
    np.testing.assert_array_equal(ds.trajectories[:, 0], ds.starts)
    np.testing.assert_array_equal(ds.trajectories[:, -1], ds.goals)
    assert np.all(np.isfinite(ds.trajectories)) and np.all(ds.lengths > 0)
    assert np.bincount(ds.map_index).max() <= CFG.pairs_per_map
    assert set(ds.kinds) & set(LAB_KINDS) and "env1_sparse" in set(ds.kinds)
    # Means stay in the workspace; sigmas positive; |rho| < 1.
    b = ds.bounds[ds.map_index]
    xy = ds.trajectories[..., :2]
    assert np.all((xy[..., 0] >= b[:, None, 0]) & (xy[..., 0] <= b[:, None, 1]))
    assert np.all((xy[..., 1] >= b[:, None, 2]) & (xy[..., 1] <= b[:, None, 3]))
    assert np.all(ds.trajectories[..., 2:4] > 0) and np.all(np.abs(ds.trajectories[..., 4]) < 1)
    # The normalised ESDF: metres / max(W, H), walls included (<= 0.5 everywhere).
    assert np.all(ds.esdf <= 0.5) and ds.esdf.min() < 0.05
    meta = json.loads((full / "metadata.json").read_text())
    assert meta["complete"] and meta["counts"]["trajectories"] == m
    assert meta["counts"]["maps"] == CFG.maps and len(meta["shards"]) == CFG.shards == 3
    assert DatasetConfig.from_json(meta["config"]) == CFG
    # The generator seeds are known without making the maps (held-out checks need them).
    np.testing.assert_array_equal(ds.map_seeds, CFG.generator_seeds())
    other = dataclasses.replace(CFG, seed=1).generator_seeds()
    assert not set(CFG.generator_seeds()) & set(other)


def test_shard_holds_exactly_what_was_generated(full):
    shard = load_shard(full / shard_name(1))
    expected = _assemble([_make_map(CFG, i) for i in CFG.shard_range(1)])
    for name, array in shard.arrays().items():
        np.testing.assert_array_equal(array, expected[name], err_msg=name)
        assert array.dtype == expected[name].dtype, name


def test_obstacles_and_exact_safety(full):
    ds = load_dataset(full)
    for row in range(ds.n_maps):
        polygons = ds.obstacles(row)
        assert len(polygons) == ds.obstacle_counts[row] > 0
        states = ds.trajectories[ds.map_index == row].reshape(-1, 5)
        assert len(states), f"map {row} ({ds.kinds[row]}) has no trajectories"
        margins = exact_margins(states, Obstacles(polygons), tuple(ds.bounds[row]),
                                float(ds.radius[row]), CFG.alpha)
        assert margins.min() >= 0.0, (ds.kinds[row], margins.min())


@pytest.mark.parametrize("env, resolution", [("env1", 0.5), ("maze", 0.05)])
def test_audit_shortcut_agrees_with_the_exact_check(env, resolution):
    scenario = generate(env, "dense" if env == "env1" else None, 1, 5)
    ws = scenario.workspace
    bounds = (ws.x_min, ws.x_max, ws.y_min, ws.y_max)
    world = World.from_obstacles(bounds, scenario.obstacles, resolution)
    rng = np.random.default_rng(0)
    n = 5000
    side = min(ws.width, ws.height)
    states = np.column_stack([rng.uniform([ws.x_min, ws.y_min], [ws.x_max, ws.y_max], (n, 2)),
                              np.exp(rng.uniform(np.log(0.002 * side), np.log(0.04 * side),
                                                 (n, 2))),
                              rng.uniform(-0.9, 0.9, n)])

    def exact(x):
        return exact_margins(x, scenario.obstacles, bounds, scenario.radius, 0.1)

    shortcut = _exactly_safe(states, world, exact, scenario.radius, cvar_factor(0.1))
    np.testing.assert_array_equal(shortcut, exact(states) >= 0)


def test_same_seed_same_bytes_whatever_the_workers(full, tmp_path):
    summary = generate_dataset(tmp_path / "two", CFG, workers=2, progress=False)
    assert summary.shards_made == (0, 1, 2)
    assert _digests(tmp_path / "two") == _digests(full)
    other = dataclasses.replace(CFG, seed=4, maps=2)
    generate_dataset(tmp_path / "other", other, workers=1, progress=False)
    assert not np.array_equal(load_dataset(tmp_path / "other").esdf, load_dataset(full).esdf[:2])


def test_resume_makes_only_missing_shards(full, tmp_path):
    part = tmp_path / "part"
    shutil.copytree(full, part)
    (part / shard_name(2)).unlink()
    (part / ".shard_00002.npz.999.tmp").write_bytes(b"half a shard")  # an interrupted write
    kept = {n: (part / n).stat().st_mtime_ns for n in (shard_name(0), shard_name(1))}
    summary = generate_dataset(part, CFG, workers=1, progress=False)
    assert summary.shards_made == (2,) and summary.maps_made == 2
    assert {n: (part / n).stat().st_mtime_ns for n in kept} == kept
    assert not list(part.glob(".*.tmp"))
    assert _digests(part) == _digests(full)
    again = generate_dataset(part, CFG, workers=1, progress=False)
    assert again.shards_made == () and len(again.metadata["runs"]) == 3


def test_other_parameters_in_the_same_directory_fail(full, tmp_path):
    shutil.copytree(full, tmp_path / "d")
    other = dataclasses.replace(CFG, pairs_per_map=7)
    with pytest.raises(DatasetError, match=r"metadata\.json: .*other parameters.*pairs_per_map"):
        generate_dataset(tmp_path / "d", other, workers=1, progress=False)


@pytest.mark.parametrize("damage", ["truncate", "flip_byte"])
def test_corrupt_shard_is_a_one_line_error_naming_the_file(full, tmp_path, damage):
    broken = tmp_path / "broken"
    shutil.copytree(full, broken)
    path = broken / shard_name(1)
    data = bytearray(path.read_bytes())
    if damage == "truncate":
        data = data[: len(data) // 2]
    else:
        data[len(data) // 3] ^= 0xFF  # inside the trajectories array
    path.write_bytes(bytes(data))
    with pytest.raises(DatasetError) as err:
        load_shard(path)
    assert str(path) in str(err.value) and "\n" not in str(err.value)
    for call in (lambda: load_dataset(broken),
                 lambda: generate_dataset(broken, CFG, workers=1, progress=False)):
        with pytest.raises(DatasetError, match=shard_name(1)):
            call()


def test_missing_metadata_and_missing_shard(full, tmp_path):
    with pytest.raises(DatasetError, match="metadata.json: missing"):
        load_dataset(tmp_path)
    shutil.copytree(full, tmp_path / "d")
    (tmp_path / "d" / shard_name(0)).unlink()
    with pytest.raises(DatasetError, match=f"{shard_name(0)}: shard file is missing"):
        load_dataset(tmp_path / "d")


def test_report_counts_and_histograms(full, tmp_path):
    report = dataset_report(full, tmp_path / "report", audit_stride=8)
    ds = load_dataset(full)
    assert sum(k["trajectories"] for k in report["kinds"].values()) == len(ds)
    assert sum(k["maps"] for k in report["kinds"].values()) == CFG.maps
    for kind in report["kinds"].values():
        assert kind["mean_path_length_m"]["mean"] > 0 and kind["detour_ratio"]["p5"] >= 1.0
        assert kind["exact_safety"]["unsafe_fraction"] == 0.0
    for name in ("report.json", "path_lengths.png", "sigmas.png"):
        assert (tmp_path / "report" / name).stat().st_size > 1000


def test_cli_generate_report_and_errors(tmp_path, capsys):
    out = tmp_path / "cli"
    argv = ["dataset", "--out", str(out), "--maps", "2", "--pairs-per-map", "3", "--seed", "1",
            "--mix", "maze=1", "--lab-nodes", "600", "--no-progress"]
    assert cli.main(argv) == 0
    assert "2 maps, 6 trajectories in 1 shards" in capsys.readouterr().out
    assert cli.main(["dataset-report", str(out), "--audit-stride", "0"]) == 0
    assert "maze: 2 maps" in capsys.readouterr().out
    assert cli.main(argv[:-1] + ["--pairs-per-map", "4", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "other parameters (pairs_per_map)" in err
    assert cli.main(["dataset-report", str(tmp_path / "nothing")]) == 2
    assert "metadata.json: missing" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli.main(["dataset", "--out", str(out), "--maps", "2", "--mix", "env9=1"])


def test_config_validation_and_kind_mix():
    with pytest.raises(ValueError, match="mix: unknown kind 'env9'"):
        DatasetConfig(maps=1, mix=(("env9", 1.0),))
    with pytest.raises(ValueError, match="pairs_per_map: must be a positive integer"):
        DatasetConfig(maps=1, pairs_per_map=0)
    cfg = DatasetConfig(maps=500)
    counts = Counter(cfg.kind(i) for i in range(cfg.maps))
    for kind, weight in DEFAULT_MIX:
        assert abs(counts[kind] - weight * cfg.maps) <= 3, (kind, counts[kind])
