"""Training of the trajectory diffusion models on the SwarmPRM dataset.

One loop for every variant (`VARIANTS`): AdamW, linear warm-up then cosine learning rate,
gradient clipping, an exponential moving average (EMA) of the weights (the EMA is what is
validated and shipped), validation loss on held-out maps (a seeded choice of whole maps,
so no validation map is seen in training), checkpoints with full state (model, EMA,
optimiser, data order, RNG) written atomically so an interrupted run resumes exactly
where it stopped, a tqdm bar, `history.json` and `loss.png`.

Determinism: with the same config and seed a run (and a resumed run) is bit-identical on
one CPU process with the same thread count. Under `torchrun` (WORLD_SIZE set) each rank
gets its share of every epoch through `DistributedSampler`, gradients are averaged by
DistributedDataParallel (NCCL on GPUs, gloo on CPUs) and rank 0 writes the files;
`batch_size` is per rank.
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from torch import nn
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data.distributed import DistributedSampler
from tqdm import tqdm

from swarmdiff_planner.dataset import Dataset, load_dataset
from swarmdiff_planner.diffusion import (
    LOCAL_FIELD_SIZE,
    Batch,
    ConditionedDenoiser,
    DiffusionConfig,
    NoiseSchedule,
    context_vector,
    encode_states,
    local_field,
    save_weights,
    scene_features,
    training_loss,
)
from swarmdiff_planner.geometry import Obstacles
from swarmdiff_planner.models import build_model, count_parameters
from swarmdiff_planner.world import World

CHECKPOINT_FORMAT = "swarmdiff-train-state"

# variant -> (default model size, scene conditioning, local field at every state, scene
# tokens). The shipped U-Net was trained before the local field existed (models/unet.py
# reads it too); scene tokens are the DiT's (models/dit.py).
VARIANTS: dict[str, tuple[str, bool, bool, bool]] = {
    "swarmdiff": ("DiT-XS/4", True, True, True),
    "swarmdiff-a": ("DiT-XS/4", False, False, False),
    "swarmdiff-b": ("UNet-XS", True, False, False),
}


@dataclass(frozen=True)
class TrainConfig:
    """One training run. `model=None` takes the variant's default size (`VARIANTS`)."""

    data: str
    out: str
    variant: str = "swarmdiff"
    model: str | None = None
    steps: int = 6000
    batch_size: int = 64
    lr: float = 1e-3
    weight_decay: float = 0.01
    warmup_steps: int = 300
    min_lr_ratio: float = 0.05  # the cosine ends at lr * min_lr_ratio
    grad_clip: float = 1.0
    ema_decay: float = 0.999
    val_fraction: float = 0.05  # share of maps held out
    val_trajectories: int = 512  # fixed validation set size (all if fewer)
    eval_every: int = 250
    checkpoint_every: int = 500
    seed: int = 0
    threads: int = 2
    time_limit_s: float | None = None  # stop (checkpointed, resumable) after this wall time
    diffusion: DiffusionConfig = field(default_factory=DiffusionConfig)

    def __post_init__(self) -> None:
        if self.variant not in VARIANTS:
            raise ValueError(f"variant: unknown {self.variant!r}; one of {', '.join(VARIANTS)}")
        for name in ("steps", "batch_size", "eval_every", "checkpoint_every", "threads",
                     "val_trajectories"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}: must be positive, got {getattr(self, name)}")
        if not 0.0 < self.val_fraction < 1.0:
            raise ValueError(f"val_fraction: must lie in (0, 1), got {self.val_fraction}")

    @property
    def model_name(self) -> str:
        return self.model or VARIANTS[self.variant][0]

    @property
    def scene(self) -> bool:
        return VARIANTS[self.variant][1]

    @property
    def local(self) -> bool:
        return VARIANTS[self.variant][2]

    @property
    def tokens(self) -> bool:
        return VARIANTS[self.variant][3]


# ------------------------------------------------------------------ data


@dataclass
class TrainData:
    """A dataset as tensors. Per trajectory (M): x0 (M, 256, 5) normalised, context
    (M, 12), map_row (M,) row into the per-map arrays. Per map (N): scene (N, 3, 64, 64),
    bounds (N, 4) metres, map_ids (N,), and for local models local_fields (N, 3, S, S)
    (`diffusion.local_field`, from the map's polygons)."""

    x0: torch.Tensor
    context: torch.Tensor
    map_row: torch.Tensor
    scene: torch.Tensor
    bounds: torch.Tensor
    map_ids: np.ndarray
    local_fields: torch.Tensor | None = None

    @staticmethod
    def from_dataset(ds: Dataset, local: bool = False) -> TrainData:
        row = np.searchsorted(ds.map_ids, ds.map_index)
        bounds = torch.as_tensor(ds.bounds, dtype=torch.float32)
        per_traj = bounds[row]
        traj = torch.as_tensor(ds.trajectories, dtype=torch.float32)
        return TrainData(
            x0=encode_states(traj, per_traj),
            context=context_vector(torch.as_tensor(ds.starts), torch.as_tensor(ds.goals),
                                   per_traj),
            map_row=torch.as_tensor(row),
            scene=scene_features(torch.as_tensor(ds.esdf, dtype=torch.float32), bounds),
            bounds=bounds,
            map_ids=ds.map_ids,
            local_fields=torch.as_tensor(np.stack([_map_field(ds, r)
                                                   for r in range(ds.n_maps)]))
            if local else None,
        )

    def batch(self, index: torch.Tensor, scene: bool, device: torch.device) -> Batch:
        rows = self.map_row[index]
        return Batch(x0=self.x0[index].to(device), context=self.context[index].to(device),
                     scene=self.scene[rows].to(device) if scene else None,
                     bounds=self.bounds[rows].to(device),
                     field=None if self.local_fields is None
                     else self.local_fields[rows].to(device))


def _map_field(ds: Dataset, row: int) -> np.ndarray:
    """The local field (3, S, S) of a dataset map, from its polygons on a grid of S cells
    per side (a planner computes it from its World the same way)."""
    bounds = tuple(float(v) for v in ds.bounds[row])
    size = max(bounds[1] - bounds[0], bounds[3] - bounds[2])
    world = World.from_obstacles(bounds, Obstacles(ds.obstacles(row)), size / LOCAL_FIELD_SIZE)
    return local_field(world.distance, bounds)


def split_maps(map_ids: np.ndarray, val_fraction: float, seed: int) -> np.ndarray:
    """Sorted ids of the held-out maps: a seeded choice of ceil(fraction * N) maps."""
    count = max(1, math.ceil(val_fraction * len(map_ids)))
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x5A11]))
    return np.sort(rng.choice(map_ids, size=count, replace=False))


# ------------------------------------------------------------------ schedule and EMA


def lr_factor(step: int, config: TrainConfig) -> float:
    """Linear warm-up to 1, then a cosine down to `min_lr_ratio` at `steps`."""
    if step < config.warmup_steps:
        return (step + 1) / config.warmup_steps
    progress = (step - config.warmup_steps) / max(config.steps - config.warmup_steps, 1)
    cosine = 0.5 * (1.0 + math.cos(math.pi * min(progress, 1.0)))
    return config.min_lr_ratio + (1.0 - config.min_lr_ratio) * cosine


@torch.no_grad()
def update_ema(ema: nn.Module, model: nn.Module, step: int, decay: float) -> None:
    """ema = d ema + (1 - d) model, with d = min(decay, (1 + step) / (10 + step)) so the
    average does not remember the random initialisation for long."""
    d = min(decay, (1.0 + step) / (10.0 + step))
    for e, p in zip(ema.parameters(), model.parameters(), strict=True):
        e.mul_(d).add_(p.detach(), alpha=1.0 - d)


# ------------------------------------------------------------------ distributed


@dataclass(frozen=True)
class Dist:
    """Process group facts; world 1 and rank 0 without torchrun."""

    world: int
    rank: int
    device: torch.device

    @property
    def main(self) -> bool:
        return self.rank == 0


def init_distributed() -> Dist:
    """Join the torchrun process group when WORLD_SIZE is set; CPU single process else."""
    if "WORLD_SIZE" not in os.environ:
        return Dist(1, 0, torch.device("cpu"))
    cuda = torch.cuda.is_available()
    dist.init_process_group("nccl" if cuda else "gloo")
    local = int(os.environ.get("LOCAL_RANK", 0))
    device = torch.device(f"cuda:{local}") if cuda else torch.device("cpu")
    if cuda:
        torch.cuda.set_device(device)
    return Dist(dist.get_world_size(), dist.get_rank(), device)


# ------------------------------------------------------------------ files


def _atomic_save(obj: dict, path: Path) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    torch.save(obj, tmp)
    with open(tmp, "rb") as f:
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _plot_history(history: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    train = np.array(history["train"]) if history["train"] else np.zeros((0, 4))
    val = np.array(history["val"]) if history["val"] else np.zeros((0, 4))
    if len(train):
        ax.plot(train[:, 0], train[:, 1], lw=0.8, label="train loss (mean over interval)")
    if len(val):
        ax.plot(val[:, 0], val[:, 1], "o-", ms=3, label="validation loss (EMA, held-out maps)")
        ax.plot(val[:, 0], val[:, 2], "--", lw=0.8, label="validation noise MSE")
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    ax.grid(alpha=0.3)
    if len(train) or len(val):
        ax.legend(fontsize=8)
    fig.tight_layout()
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    os.replace(tmp, path)


# ------------------------------------------------------------------ the loop


@dataclass
class TrainResult:
    """What `train` did. Losses are the last validation (EMA) values; wall seconds of
    this call; `completed` is False when it stopped at the time limit."""

    step: int
    completed: bool
    wall_s: float
    history: dict
    weights: Path | None
    parameters: int


@torch.no_grad()
def validation_loss(net: nn.Module, schedule: NoiseSchedule, config: DiffusionConfig,
                    data: TrainData, index: torch.Tensor, scene: bool, batch_size: int,
                    seed: int, device: torch.device) -> dict[str, float]:
    """Loss and its parts over the fixed validation trajectories, with fixed noise."""
    gen = torch.Generator(device=device).manual_seed(seed)
    totals = {"loss": 0.0, "mse": 0.0, "w2": 0.0}
    for chunk in index.split(batch_size):
        loss, parts = training_loss(net, schedule, config, data.batch(chunk, scene, device), gen)
        for key, value in (("loss", float(loss)), *parts.items()):
            totals[key] += value * len(chunk)
    return {k: v / len(index) for k, v in totals.items()}


def train(config: TrainConfig, progress: bool = True) -> TrainResult:
    """Train (or resume, if `out/last.pt` exists) per `config`; writes into `config.out`:
    `last.pt` (full state), `weights.pt` (EMA weights for the planner, at the end),
    `history.json`, `loss.png`."""
    torch.set_num_threads(config.threads)
    # AdamW's second moments of the zero-initialised adaLN layers go denormal, which is
    # several times slower on CPUs.
    torch.set_flush_denormal(True)
    ctx = init_distributed()
    out = Path(config.out)
    if ctx.main:
        out.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()

    data = TrainData.from_dataset(load_dataset(config.data), config.local)
    # Held-out maps are drawn among the maps that hold trajectories.
    val_maps = split_maps(np.unique(data.map_ids[data.map_row.numpy()]), config.val_fraction,
                          config.seed)
    is_val = torch.as_tensor(np.isin(data.map_ids, val_maps))[data.map_row]
    train_idx = torch.nonzero(~is_val).squeeze(1)
    val_idx = torch.nonzero(is_val).squeeze(1)
    pick = torch.randperm(len(val_idx), generator=torch.Generator().manual_seed(config.seed))
    val_idx = val_idx[pick[: config.val_trajectories]].sort().values
    if len(train_idx) < config.batch_size * ctx.world:
        raise ValueError(f"{config.data}: {len(train_idx)} training trajectories after "
                         f"holding out {len(val_maps)} maps, fewer than one batch")

    torch.manual_seed(config.seed)
    model = build_model(config.model_name, config.scene, config.local,
                        config.tokens).to(ctx.device)
    ema = build_model(config.model_name, config.scene, config.local,
                      config.tokens).to(ctx.device)
    ema.load_state_dict(model.state_dict())
    ema.requires_grad_(False)
    net: nn.Module = ConditionedDenoiser(model)
    if ctx.world > 1:
        net = DistributedDataParallel(net, device_ids=[ctx.device.index] if ctx.device.type
                                      == "cuda" else None)
    optimizer = torch.optim.AdamW(model.parameters(), lr=config.lr,
                                  weight_decay=config.weight_decay)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda s: lr_factor(s, config))
    schedule = NoiseSchedule(config.diffusion)
    sampler = DistributedSampler(range(len(train_idx)), num_replicas=ctx.world, rank=ctx.rank,
                                 shuffle=True, seed=config.seed, drop_last=True)
    noise_gen = torch.Generator(device=ctx.device).manual_seed(config.seed * 1000 + ctx.rank)
    step, epoch, offset = 0, 0, 0
    history: dict = {"train": [], "val": [], "wall_s": 0.0}

    last = out / "last.pt"
    if last.exists():
        state = torch.load(last, map_location=ctx.device, weights_only=True)
        if state.get("format") != CHECKPOINT_FORMAT or \
                _what_matters(state["train_config"]) != _what_matters(_jsonable(config)):
            raise ValueError(f"{last}: was written by another configuration; use another --out")
        model.load_state_dict(state["model"])
        ema.load_state_dict(state["ema"])
        optimizer.load_state_dict(state["optimizer"])
        scheduler.load_state_dict(state["scheduler"])
        noise_gen.set_state(state["noise_rng"][ctx.rank].cpu())
        step, epoch, offset = state["step"], state["epoch"], state["offset"]
        history = state["history"]
    wall_before = history["wall_s"]

    def save() -> None:
        state = noise_gen.get_state()
        rngs = [state]
        if ctx.world > 1:
            local = state.to(ctx.device)
            rngs = [torch.empty_like(local) for _ in range(ctx.world)]
            dist.all_gather(rngs, local)
            rngs = [r.cpu() for r in rngs]
        history["wall_s"] = wall_before + time.perf_counter() - started
        if ctx.main:
            _atomic_save({"format": CHECKPOINT_FORMAT, "train_config": _jsonable(config),
                          "model": model.state_dict(), "ema": ema.state_dict(),
                          "optimizer": optimizer.state_dict(),
                          "scheduler": scheduler.state_dict(), "noise_rng": rngs,
                          "step": step, "epoch": epoch, "offset": offset,
                          "history": history}, last)
            tmp = out / f".history.json.{os.getpid()}.tmp"
            tmp.write_text(json.dumps(history, indent=1) + "\n")
            os.replace(tmp, out / "history.json")
            _plot_history(history, out / "loss.png")

    def out_of_time() -> bool:
        over = (config.time_limit_s is not None
                and time.perf_counter() - started > config.time_limit_s)
        if ctx.world > 1:  # every rank must stop at the same step
            flag = torch.tensor([int(over)], device=ctx.device)
            dist.broadcast(flag, 0)
            over = bool(flag.item())
        return over

    bar = tqdm(total=config.steps, initial=step, disable=not (progress and ctx.main),
               desc=f"train {config.variant} ({config.model_name})", unit="step")
    window: list[float] = []
    completed = True
    while step < config.steps:
        sampler.set_epoch(epoch)
        order = torch.as_tensor(list(iter(sampler)))
        batches = order[: len(order) // config.batch_size * config.batch_size]
        batches = batches.reshape(-1, config.batch_size)
        while offset < len(batches) and step < config.steps:
            batch = data.batch(train_idx[batches[offset]], config.scene, ctx.device)
            loss, _ = training_loss(net, schedule, config.diffusion, batch, noise_gen)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            nn.utils.clip_grad_norm_(model.parameters(), config.grad_clip)
            optimizer.step()
            scheduler.step()
            update_ema(ema, model, step, config.ema_decay)
            window.append(float(loss.detach()))
            step += 1
            offset += 1
            bar.update(1)
            if step % config.eval_every == 0 or step == config.steps:
                val = validation_loss(ConditionedDenoiser(ema), schedule, config.diffusion, data,
                                      val_idx, config.scene, 4 * config.batch_size,
                                      config.seed + 1, ctx.device)
                history["train"].append([step, float(np.mean(window)),
                                         scheduler.get_last_lr()[0]])
                history["val"].append([step, val["loss"], val["mse"], val["w2"]])
                window = []
                bar.set_postfix(train=f"{history['train'][-1][1]:.4f}",
                                val=f"{val['loss']:.4f}", refresh=False)
            if step % config.checkpoint_every == 0 and step < config.steps:
                save()
            if out_of_time():
                completed = step >= config.steps
                break
        if not completed:
            break
        if offset >= len(batches):
            epoch, offset = epoch + 1, 0
    bar.close()
    save()
    weights = None
    if completed and ctx.main:
        weights = out / "weights.pt"
        save_weights(weights, ema, config.model_name, config.scene, config.variant,
                     config.diffusion, {"steps": step, "wall_s": history["wall_s"],
                                        "val_maps": val_maps.tolist(),
                                        "history": history, "train_config": _jsonable(config)},
                     local=config.local, tokens=config.tokens)
    if ctx.world > 1:
        dist.barrier()
        dist.destroy_process_group()
    return TrainResult(step, completed, time.perf_counter() - started, history, weights,
                       count_parameters(model))


def _jsonable(config: TrainConfig) -> dict:
    return json.loads(json.dumps(asdict(config)))


def _what_matters(config: dict) -> dict:
    """The config without run control (a resumed run may change its time limit and
    threads)."""
    return {k: v for k, v in config.items() if k not in ("time_limit_s", "threads")}
