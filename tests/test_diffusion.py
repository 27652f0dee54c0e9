"""Diffusion core: normalisation, schedule, loss, DDIM inpainting, training and resume."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from swarmdiff_planner.dataset import DatasetConfig, generate_dataset
from swarmdiff_planner.diffusion import (
    Batch,
    ConditionedDenoiser,
    DiffusionConfig,
    NoiseSchedule,
    SamplerConfig,
    context_vector,
    ddim_sample,
    ddim_timesteps,
    decode_states,
    encode_states,
    load_weights,
    native_bf16,
    scene_features,
    training_loss,
)
from swarmdiff_planner.models import build_model
from swarmdiff_planner.train import TrainConfig, train

torch.set_num_threads(1)
BOUNDS = torch.tensor([[0.0, 8.0, 0.0, 6.0]])


def straight_lines() -> torch.Tensor:
    """(4, 256, 5) metres: Gaussians moving linearly across an 8 m x 6 m arena."""
    s = torch.linspace(0, 1, 256)[None, :, None]
    a = torch.tensor([[1.0, 1.0, 0.3, 0.2, 0.0], [1.0, 5.0, 0.2, 0.2, 0.3],
                      [7.0, 1.0, 0.4, 0.3, -0.2], [2.0, 3.0, 0.3, 0.3, 0.0]])
    b = torch.tensor([[7.0, 5.0, 0.2, 0.3, 0.5], [7.0, 1.0, 0.3, 0.3, 0.0],
                      [1.0, 5.0, 0.3, 0.2, 0.0], [6.0, 3.0, 0.2, 0.4, 0.0]])
    return a[:, None] * (1 - s) + b[:, None] * s


def test_decoding_is_valid_for_any_output_and_inverts_encoding():
    gen = torch.Generator().manual_seed(0)
    z = torch.randn(64, 256, 5, generator=gen) * torch.tensor([1.0, 1.0, 1e3, 1e3, 1e3])
    z[0, 0] = torch.tensor([1e30, -1e30, 1e30, -1e30, -1e30])
    states = decode_states(z, BOUNDS.expand(64, 4))
    assert torch.isfinite(states).all()
    assert (states[..., 2:4] > 0).all()
    assert (states[..., 4].abs() < 1).all()
    traj = straight_lines()
    bounds = BOUNDS.expand(4, 4)
    torch.testing.assert_close(decode_states(encode_states(traj, bounds), bounds), traj,
                               rtol=1e-5, atol=1e-5)
    means = encode_states(traj, bounds)[..., :2]
    assert means.abs().max() <= 1.0


def test_context_and_scene_features():
    traj = straight_lines()
    ctx = context_vector(traj[:, 0], traj[:, -1], BOUNDS.expand(4, 4))
    assert ctx.shape == (4, 12)
    torch.testing.assert_close(ctx[0, 10:], torch.tensor([1.0, 0.75]))
    # A plane field d = x / L has gradient (1, 0) everywhere.
    xs = (torch.arange(64) + 0.5) * 8.0 / 64
    esdf = (xs[None, :].expand(64, 64) / 8.0)[None]
    feat = scene_features(esdf, BOUNDS)
    assert feat.shape == (1, 3, 64, 64)
    torch.testing.assert_close(feat[0, 1], torch.ones(64, 64))
    torch.testing.assert_close(feat[0, 2], torch.zeros(64, 64))


def test_schedule_and_timesteps():
    schedule = NoiseSchedule(DiffusionConfig(timesteps=100))
    ab = schedule.alphas_cumprod
    assert ab.shape == (100,) and np.all(np.diff(ab) < 0) and 0 < ab[-1] < 1e-3 < ab[0] < 1
    assert ddim_timesteps(schedule, 8) == [99, 85, 71, 57, 42, 28, 14, 0]
    assert ddim_timesteps(schedule, 8, start_abar=0.0035)[0] == 95
    assert schedule.posterior_variance(14, -1) == 0.0
    with pytest.raises(ValueError):
        ddim_timesteps(schedule, 0)
    with pytest.raises(ValueError, match="above the schedule's largest"):
        ddim_timesteps(schedule, 1, start_abar=0.99999)


def test_tiny_model_overfits_tiny_dataset():
    torch.manual_seed(0)
    traj = straight_lines()
    bounds = BOUNDS.expand(4, 4)
    batch = Batch(encode_states(traj, bounds), context_vector(traj[:, 0], traj[:, -1], bounds),
                  None, bounds)
    net = ConditionedDenoiser(build_model("DiT-T/4", scene=False))
    schedule, config = NoiseSchedule(DiffusionConfig()), DiffusionConfig()
    opt = torch.optim.AdamW(net.parameters(), lr=3e-3)
    gen = torch.Generator().manual_seed(0)

    def held_loss() -> float:
        fixed = torch.Generator().manual_seed(1)
        with torch.no_grad():
            return float(np.mean([training_loss(net, schedule, config, batch, fixed)[1]["mse"]
                                  for _ in range(8)]))

    before = held_loss()
    for _ in range(250):
        loss, parts = training_loss(net, schedule, config, batch, gen)
        assert parts["w2"] >= 0
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert held_loss() < before / 10


def test_ddim_holds_the_endpoints_exactly():
    torch.manual_seed(0)
    model = build_model("DiT-T/4", scene=False).eval()
    traj = straight_lines()
    bounds = BOUNDS.expand(4, 4)
    start, goal = encode_states(traj[:, 0], bounds), encode_states(traj[:, -1], bounds)
    cond = model.condition(context_vector(traj[:, 0], traj[:, -1], bounds), None)
    for eta in (0.0, 1.0):
        x = ddim_sample(model, NoiseSchedule(DiffusionConfig()), cond, start, goal,
                        SamplerConfig(steps=5, eta=eta), generator=torch.Generator().manual_seed(3))
        assert x.shape == (4, 256, 5)
        assert torch.equal(x[:, 0], start) and torch.equal(x[:, -1], goal)


def test_bf16_network_samples_what_float32_does():
    torch.manual_seed(0)
    model = build_model("DiT-T/4", scene=True, tokens=True).eval()
    for p in model.parameters():  # an untrained DiT predicts zero: give it outputs
        torch.nn.init.normal_(p, std=0.2)
    traj = straight_lines()
    bounds = BOUNDS.expand(4, 4)
    start, goal = encode_states(traj[:, 0], bounds), encode_states(traj[:, -1], bounds)
    cond = model.condition(context_vector(traj[:, 0], traj[:, -1], bounds),
                           torch.randn(1, 3, 64, 64))
    x = {bf16: ddim_sample(model, NoiseSchedule(DiffusionConfig()), cond, start, goal,
                           SamplerConfig(steps=5, bf16=bf16),
                           generator=torch.Generator().manual_seed(3))
         for bf16 in (False, True)}
    assert x[True].dtype == torch.float32
    assert torch.equal(x[True][:, 0], start) and torch.equal(x[True][:, -1], goal)
    error = (x[True] - x[False]).norm() / x[False].norm()
    assert 0.0 < error < 0.05
    assert native_bf16(torch.device("cpu")) == (
        "avx512_bf16" in Path("/proc/cpuinfo").read_text()
        or "amx_bf16" in Path("/proc/cpuinfo").read_text())


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("tiny_dataset")
    generate_dataset(out, DatasetConfig(maps=4, pairs_per_map=9, mix=(("scatter", 1.0),),
                                        lab_nodes=500, shard_maps=4), progress=False)
    return out


def test_training_resumes_bit_identically_and_exports(tiny_dataset, tmp_path):
    def config(out, **kw):
        return TrainConfig(data=str(tiny_dataset), out=str(out), model="DiT-T/4", steps=6,
                           batch_size=4, warmup_steps=2, eval_every=3, checkpoint_every=3,
                           threads=1, **kw)

    straight = train(config(tmp_path / "a"), progress=False)
    assert straight.completed and straight.weights is not None
    stopped = train(config(tmp_path / "b", time_limit_s=0.0), progress=False)
    assert not stopped.completed and stopped.step == 1
    resumed = train(config(tmp_path / "b", time_limit_s=0.0), progress=False)
    assert resumed.step == 2
    finished = train(config(tmp_path / "b"), progress=False)
    assert finished.completed and finished.step == 6
    a, b = load_weights(straight.weights), load_weights(finished.weights)
    for (name, pa), (_, pb) in zip(a.model.state_dict().items(), b.model.state_dict().items(),
                                   strict=True):
        assert torch.equal(pa, pb), name
    assert a.scene and a.local and a.variant == "swarmdiff" and a.info["steps"] == 6
    history = json.loads((tmp_path / "a" / "history.json").read_text())
    assert [v[0] for v in history["val"]] == [3, 6]
    assert (tmp_path / "a" / "loss.png").stat().st_size > 0
    with pytest.raises(ValueError, match="another configuration"):
        train(TrainConfig(data=str(tiny_dataset), out=str(tmp_path / "a"), model="DiT-T/4",
                          steps=7, batch_size=4, threads=1), progress=False)


def test_training_refuses_a_dataset_smaller_than_a_batch(tiny_dataset, tmp_path):
    with pytest.raises(ValueError, match="fewer than one batch"):
        train(TrainConfig(data=str(tiny_dataset), out=str(tmp_path), model="DiT-T/4",
                          batch_size=1000, threads=1), progress=False)
