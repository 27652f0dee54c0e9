"""The diffusion pair planner: exact safety check, fallback with reasons, determinism."""

import numpy as np
import pytest
import torch

from swarmdiff_planner.dataset import exact_margins
from swarmdiff_planner.diffusion import (
    DiffusionConfig,
    LoadedModel,
    SamplerConfig,
    load_weights,
)
from swarmdiff_planner.diffusion_planner import (
    DiffusionPairPlanner,
    DiffusionPlannerConfig,
    SafetyCheck,
    default_weights,
)
from swarmdiff_planner.gaussian import cvar_factor, state_to_cov, w2_lengths
from swarmdiff_planner.geometry import Obstacles
from swarmdiff_planner.guidance import GuidanceConfig
from swarmdiff_planner.macro import SwarmPrmPlanner, plan_gmm_trajectory
from swarmdiff_planner.models import build_model
from swarmdiff_planner.swarmprm import RoadmapConfig
from swarmdiff_planner.world import World

torch.set_num_threads(1)
BOUNDS = (0.0, 20.0, 0.0, 15.0)
BLOCK = [np.array([[8.0, 4.0], [12.0, 4.0], [12.0, 11.0], [8.0, 11.0]])]
RADIUS = 0.2
STARTS = np.array([[2.0, 3.0, 0.5, 0.4, 0.0], [2.0, 12.0, 0.4, 0.4, 0.2]])
GOALS = np.array([[18.0, 3.0, 0.4, 0.5, 0.0], [18.0, 12.0, 0.4, 0.4, -0.2]])
NO_GUIDANCE = GuidanceConfig(collision=0.0, transport=0.0, smoothness=0.0)


@pytest.fixture(scope="module")
def world() -> World:
    return World.from_obstacles(BOUNDS, Obstacles(BLOCK), resolution=0.1)


def noise_model(seed: int) -> LoadedModel:
    """An untrained DiT (reading the local field, as the full model does) whose output
    layer is random: its 'denoising' is noise."""
    torch.manual_seed(seed)
    model = build_model("DiT-T/4", scene=True, local=True)
    torch.nn.init.normal_(model.final_layer.linear.weight, std=0.5)
    return LoadedModel(model.eval(), "DiT-T/4", True, "swarmdiff", DiffusionConfig(), {},
                       local=True)


def planner(world, config, seed=0) -> DiffusionPairPlanner:
    expert = SwarmPrmPlanner(world, RADIUS, RoadmapConfig.for_workspace(
        20.0, 15.0, RADIUS, n_nodes=400, seed=0))
    return DiffusionPairPlanner(noise_model(seed), world, RADIUS, config, expert=expert)


def exact_margin(states: np.ndarray) -> np.ndarray:
    obs = Obstacles(BLOCK)

    def sdf(p):
        walls = np.minimum.reduce([p[:, 0] - BOUNDS[0], BOUNDS[1] - p[:, 0],
                                   p[:, 1] - BOUNDS[2], BOUNDS[3] - p[:, 1]])
        return np.minimum(obs.signed_distance(p), walls)

    mu, h = states[:, :2], 1e-5
    grad = np.column_stack([sdf(mu + [h, 0]) - sdf(mu - [h, 0]),
                            sdf(mu + [0, h]) - sdf(mu - [0, h])])
    n = grad / np.linalg.norm(grad, axis=1, keepdims=True)
    std = np.sqrt(np.einsum("mi,mij,mj->m", n, state_to_cov(states)[1], n))
    return sdf(mu) - std * cvar_factor(0.1) - RADIUS


def test_safety_check_is_sound_against_the_exact_geometry(world):
    rng = np.random.default_rng(0)
    states = np.column_stack([rng.uniform(0, 20, 4000), rng.uniform(0, 15, 4000),
                              np.exp(rng.uniform(-3, 0.5, (4000, 2))),
                              rng.uniform(-0.9, 0.9, 4000)])
    check = SafetyCheck(world, RADIUS, 0.1, edge_step=0.05)
    ours, exact = check.margin(states), exact_margin(states)
    assert np.all(exact[ours >= 0] >= 0)
    # Not needlessly strict: it accepts nearly every state that is safe by a clear margin.
    assert np.mean(ours[exact > 0.5] >= 0) > 0.99


def test_safety_check_is_sound_next_to_features_the_grid_misses():
    """A needle thinner than a cell (no cell centre inside: the grid reads it up to 0.6 m
    too far, as on a held-out map) and an acute spike: the grid may not call a state near
    them safe that the exact geometry does not."""
    needle = np.array([[3.0, 3.0], [3.65, 3.54], [5.57, 5.18], [3.47, 3.56]])
    spike = np.array([[10.0, 10.0], [14.0, 10.6], [10.0, 10.3]])
    obstacles = Obstacles([needle, spike])
    world = World.from_obstacles(BOUNDS, obstacles, resolution=0.2)
    rng = np.random.default_rng(2)
    centre = np.concatenate([np.tile([4.3, 4.3], (3000, 1)), np.tile([12.0, 10.3], (3000, 1))])
    states = np.column_stack([centre + rng.uniform(-1.8, 1.8, (6000, 2)),
                              np.exp(rng.uniform(-3.5, -1.0, (6000, 2))),
                              rng.uniform(-0.9, 0.9, 6000)])
    ours = SafetyCheck(world, RADIUS, 0.1, edge_step=0.05).margin(states)
    exact = exact_margins(states, obstacles, BOUNDS, RADIUS, 0.1)
    assert np.all(exact[ours >= 0] >= 0)
    assert np.mean(ours[exact > 0.3] >= 0) > 0.99


def test_endpoint_margin_is_what_the_expert_accepts_too(world):
    """Endpoints shrunk with the planner's margin are ones a fallback query accepts: the
    margin is the smaller of the exact check's and SwarmPRM's (the same as its roadmap's,
    computed without building one)."""
    rng = np.random.default_rng(1)
    states = np.column_stack([rng.uniform(0, 20, 2000), rng.uniform(0, 15, 2000),
                              np.exp(rng.uniform(-3, 0.5, (2000, 2))),
                              rng.uniform(-0.9, 0.9, 2000)])
    p = planner(world, DiffusionPlannerConfig())
    assert p.expert._roadmap is None  # asking for the margin built no roadmap
    expert = p.expert.margin(states)
    assert p.expert._roadmap is None
    np.testing.assert_array_equal(expert, p.expert.roadmap.margin(states))
    ours = p.margin(states)
    np.testing.assert_array_equal(ours, np.minimum(p.check.margin(states), expert))
    assert np.any(p.check.margin(states) > expert)  # the expert is the stricter somewhere


def test_trajectory_check_sees_a_jump_across_an_obstacle(world):
    check = SafetyCheck(world, RADIUS, 0.1, edge_step=0.05)
    traj = np.zeros((1, 256, 5))
    traj[0, :, 2:4], traj[0, :, 1] = 0.3, 7.5
    traj[0, :128, 0] = np.linspace(2.0, 7.0, 128)
    traj[0, 128:, 0] = np.linspace(13.0, 18.0, 128)
    assert check.margin(traj[0]).min() > 0
    assert check.trajectory_margin(traj)[0] < 0
    detour = traj.copy()
    detour[0, :, 1] = 2.0
    detour[0, :, 0] = np.linspace(2.0, 18.0, 256)
    assert check.trajectory_margin(detour)[0] > 0


def test_noise_model_without_guidance_falls_back_to_the_expert_with_a_reason(world):
    config = DiffusionPlannerConfig(samples=2, sampler=SamplerConfig(steps=4),
                                    guidance=NO_GUIDANCE, retries=(2.0,))
    p = planner(world, config)
    trajs, costs = p.plan_pairs(STARTS, GOALS, np.zeros((2, 2)))
    assert p.expert._roadmap is not None
    assert trajs.shape == (2, 2, 256, 5) and p.last_fallback.shape == (2, 2)
    # Rounds: from noise, stronger guidance, from the geodesic prior.
    assert all(r.startswith("unsafe after 3 sampling rounds") and "SwarmPRM expert" in r
               for r in p.last_fallback.ravel())
    assert np.all(np.isfinite(costs))
    np.testing.assert_array_equal(trajs[:, :, 0], np.repeat(STARTS[:, None], 2, axis=1))
    np.testing.assert_array_equal(trajs[:, :, -1], np.repeat(GOALS[None], 2, axis=0))
    result = plan_gmm_trajectory(p, p.margin, np.array([[2.0, 3.0], [2.5, 3.5], [2.0, 12.0]]),
                                 np.array([[18.0, 3.0], [18.5, 3.5], [18.0, 12.0]]),
                                 speed=1.0, radius=RADIUS, k=1)
    assert result.trajectory.fallback[0].startswith("unsafe")


def test_sampled_pairs_keep_exact_endpoints_and_same_seed_same_plan(world):
    config = DiffusionPlannerConfig(samples=3, sampler=SamplerConfig(steps=4), retries=())
    a = planner(world, config)
    samples = a.sample(STARTS, GOALS, config.guidance, torch.Generator().manual_seed(0))
    assert samples.shape == (2, 3, 256, 5)
    assert np.array_equal(samples[:, :, 0], np.repeat(STARTS[:, None], 3, axis=1))
    assert np.array_equal(samples[:, :, -1], np.repeat(GOALS[:, None], 3, axis=1))
    assert np.all(samples[..., 2:4] > 0) and np.all(np.abs(samples[..., 4]) < 1)
    first = a.plan_pairs(STARTS, GOALS, np.zeros((2, 2)))
    again = planner(world, config).plan_pairs(STARTS, GOALS, np.zeros((2, 2)))
    np.testing.assert_array_equal(first[0], again[0])
    np.testing.assert_array_equal(first[1], again[1])
    other = planner(world, DiffusionPlannerConfig(samples=3, sampler=SamplerConfig(steps=4),
                                                  retries=(), seed=1))
    assert not np.array_equal(other.sample(STARTS, GOALS, config.guidance,
                                           torch.Generator().manual_seed(1)), samples)


def test_shortening_keeps_trajectories_safe_and_never_longer(world):
    """A safe zigzag below the block (22.4 m W2 against the 16 m line) is pulled nearly
    straight; the trajectories come back safe, with their endpoints, never longer; momentum
    shortens a wide bump more than twice as far as plain steps."""
    s = np.linspace(0.0, 1.0, 256)
    zigzag = np.column_stack([2.0 + 16.0 * s, 2.5 - np.abs((s * 8.0) % 1.0 * 2.0 - 1.0),
                              np.full(256, 0.4), np.full(256, 0.4), np.zeros(256)])
    straight = zigzag.copy()
    straight[:, 1] = 2.5
    trajs = np.stack([zigzag, straight])
    p = planner(world, DiffusionPlannerConfig())
    check = SafetyCheck(world, RADIUS, 0.1, 0.05)
    assert np.all(check.trajectory_margin(trajs) >= 0)
    before = w2_lengths(trajs)
    out, lengths = p.shorten(trajs, before)
    np.testing.assert_allclose(lengths, w2_lengths(out))
    assert lengths[0] < 16.5 < before[0]
    assert np.all(lengths <= before)
    assert np.all(p.check.trajectory_margin(out) >= 0)
    np.testing.assert_array_equal(out[:, [0, -1]], trajs[:, [0, -1]])
    # A wide bump (the long wavelength the flow shortens slowly): momentum goes farther.
    bump = straight.copy()
    bump[:, 1] -= 1.2 * np.sin(np.pi * s)
    gain = {m: w2_lengths(bump) - planner(world, DiffusionPlannerConfig(shorten_momentum=m))
            .shorten(bump[None], w2_lengths(bump[None]))[1][0] for m in (0.0, 0.8)}
    assert gain[0.8] > 2.0 * gain[0.0] > 0, gain
    unchanged, _ = planner(world, DiffusionPlannerConfig(shorten_steps=0)).shorten(trajs, before)
    np.testing.assert_array_equal(unchanged, trajs)


@pytest.mark.parametrize("variant", ["swarmdiff", "swarmdiff-a", "swarmdiff-b"])
def test_shipped_weights_load_plan_and_have_a_model_card(world, variant):
    path = default_weights(variant)
    assert path.stat().st_size <= 20 * 2**20
    card = path.with_suffix(".md").read_text()
    for section in ("## Data", "## Training", "## Losses", "Wall time"):
        assert section in card
    loaded = load_weights(path)
    assert loaded.variant == variant and loaded.scene == (variant != "swarmdiff-a")
    expert = SwarmPrmPlanner(world, RADIUS, RoadmapConfig.for_workspace(
        20.0, 15.0, RADIUS, n_nodes=400, seed=0))
    config = DiffusionPlannerConfig(sampler=SamplerConfig(steps=4, final_steps=4), retries=())
    p = DiffusionPairPlanner(loaded, world, RADIUS, config, expert=expert)
    trajs, costs = p.plan_pairs(STARTS, GOALS, np.zeros((2, 2)))
    assert np.all(np.isfinite(costs))
    assert np.array_equal(trajs[:, :, 0], np.repeat(STARTS[:, None], 2, axis=1))
    assert np.all(SafetyCheck(world, RADIUS, 0.1, 0.05).trajectory_margin(
        trajs.reshape(-1, 256, 5)) >= 0)


def test_prior_round_splits_the_samples_between_the_grids_priors():
    """On test_prior.py's door map the coarse grid's prior takes the wide door, the fine
    grid's the narrow one; a model that predicts no noise, started from the priors almost
    unnoised, keeps each sample on its grid's route: the first half wide, the second narrow."""
    from test_prior import BIG, BIG_GOAL, BIG_START, DOORS, crossing

    world = World.from_obstacles(BIG, Obstacles(DOORS), resolution=0.2)
    torch.manual_seed(0)
    model = build_model("DiT-T/4", scene=True, local=True).eval()  # adaLN-Zero: zero noise
    loaded = LoadedModel(model, "DiT-T/4", True, "swarmdiff", DiffusionConfig(), {}, local=True)
    config = DiffusionPlannerConfig(
        samples=4, prior_grids=(120, 240), guidance=NO_GUIDANCE,
        sampler=SamplerConfig(prior_abar=0.999, prior_steps=1, final_steps=0, repair_steps=0))
    p = DiffusionPairPlanner(loaded, world, RADIUS, config)
    samples = p.sample(BIG_START, BIG_GOAL, config.guidance, torch.Generator().manual_seed(0),
                       from_prior=True)
    ys = [crossing(samples[0, k, :, :2]) for k in range(4)]
    assert all(115.0 < y < 131.0 for y in ys[:2]), ys
    assert all(55.0 < y < 68.0 for y in ys[2:]), ys
