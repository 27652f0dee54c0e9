"""`swarmdiff train`: train a diffusion variant on a dataset (resumable).

    swarmdiff train --data DIR --out DIR [--variant {swarmdiff,swarmdiff-a,swarmdiff-b}]
                    [--model NAME] [--steps N] [--batch-size B] [--lr LR] [--seed S]
                    [--threads T] [--time-limit-min M] [--eval-every N]
                    [--checkpoint-every N] [--export DIR] [--no-progress]

Rerunning the same command resumes from `OUT/last.pt`. With `--export DIR` the finished
EMA weights are copied to `DIR/<variant>.pt` with a model card `DIR/<variant>.md`
(`swarmdiff_planner/weights/` is where `swarmdiff plan` looks). Multi-GPU:
`torchrun --nproc-per-node G -m swarmdiff_planner.cli train ...`.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
from pathlib import Path

from swarmdiff_planner.dataset import DatasetError
from swarmdiff_planner.diffusion import LOCAL_FIELD_SIZE
from swarmdiff_planner.train import VARIANTS, TrainConfig, TrainResult, train

_DEFAULTS = TrainConfig(data="", out="")


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    """Register `train` on the `swarmdiff` subparsers."""
    p = subparsers.add_parser("train", help="train a diffusion model variant on a dataset "
                              "(resumable, deterministic by seed)")
    p.add_argument("--data", required=True, type=Path, help="dataset directory")
    p.add_argument("--out", required=True, type=Path, help="run directory (checkpoints, logs)")
    p.add_argument("--variant", choices=tuple(VARIANTS), default=_DEFAULTS.variant)
    p.add_argument("--model", default=None,
                   help="model size, e.g. DiT-S/4 or UNet-S (default: the variant's)")
    p.add_argument("--steps", type=int, default=_DEFAULTS.steps)
    p.add_argument("--batch-size", type=int, default=_DEFAULTS.batch_size,
                   help="per process (default %(default)s)")
    p.add_argument("--lr", type=float, default=_DEFAULTS.lr)
    p.add_argument("--seed", type=int, default=_DEFAULTS.seed)
    p.add_argument("--threads", type=int, default=_DEFAULTS.threads, help="torch CPU threads")
    p.add_argument("--time-limit-min", type=float, default=None,
                   help="stop after this many minutes (checkpointed; rerun to resume)")
    p.add_argument("--eval-every", type=int, default=_DEFAULTS.eval_every)
    p.add_argument("--checkpoint-every", type=int, default=_DEFAULTS.checkpoint_every)
    p.add_argument("--export", type=Path, default=None,
                   help="copy the finished weights and a model card into this directory")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=run)


def _val_row(label: str, row: list[float]) -> str:
    return f"| {label} | {row[1]:.4f} | {row[2]:.4f} | {row[3]:.5f} |"


def model_card(result: TrainResult, config: TrainConfig) -> str:
    """Markdown model card of a finished run (data, steps, wall time, losses)."""
    meta = json.loads((Path(config.data) / "metadata.json").read_text())
    counts = meta.get("counts", {})
    train_last = result.history["train"][-1]
    val = result.history["val"][-1]
    first_val = result.history["val"][0]
    kinds = ", ".join(f"{k} {v['maps']}" for k, v in counts.get("per_kind", {}).items())
    return f"""# {config.variant} ({config.model_name})

Denoiser of Gaussian trajectories (256 x 5) for `swarmdiff plan --method {config.variant}`.
Scene conditioning: {_scene_line(config)}.
Parameters: {result.parameters:,}.

## Data
`{config.data}`: {counts.get("trajectories")} SwarmPRM expert trajectories on
{counts.get("maps")} maps (dataset seed {meta["config"]["seed"]}; maps per kind: {kinds}).
Held out for validation: {config.val_fraction:.0%} of the maps (seeded choice, whole maps).

## Training
{result.step} steps, batch {config.batch_size}, AdamW lr {config.lr} (warm-up
{config.warmup_steps} steps, cosine to {config.min_lr_ratio} x), weight decay
{config.weight_decay}, EMA {config.ema_decay}, gradient clip {config.grad_clip}, seed
{config.seed}, {config.threads} CPU threads. Diffusion: cosine schedule, T =
{config.diffusion.timesteps}, epsilon prediction, lambda_w = {config.diffusion.lambda_w}.
Wall time: {result.history["wall_s"] / 60:.1f} min.

## Losses
| | loss | noise MSE | W2 term |
|---|---|---|---|
| train (last {config.eval_every} steps, mean) | {train_last[1]:.4f} | | |
{_val_row(f"validation, EMA, step {first_val[0]}", first_val)}
{_val_row(f"validation, EMA, step {val[0]} (final)", val)}

Curves: `{config.variant}_loss.png`.
"""


def run(args: argparse.Namespace) -> int:
    """`swarmdiff train`: 0 when finished, 3 when stopped at the time limit, 2 on errors."""
    try:
        config = TrainConfig(
            data=str(args.data), out=str(args.out), variant=args.variant, model=args.model,
            steps=args.steps, batch_size=args.batch_size, lr=args.lr, seed=args.seed,
            threads=args.threads, eval_every=args.eval_every,
            checkpoint_every=args.checkpoint_every,
            time_limit_s=None if args.time_limit_min is None else 60.0 * args.time_limit_min)
        result = train(config, progress=not args.no_progress)
    except (DatasetError, ValueError) as exc:
        print(f"swarmdiff train: error: {exc}".splitlines()[0], file=sys.stderr)
        return 2
    if int(os.environ.get("RANK", "0")) != 0:  # under torchrun only rank 0 reports
        return 0 if result.completed else 3
    val = result.history["val"][-1] if result.history["val"] else [result.step, float("nan")]
    if not result.completed:
        print(f"{args.out}: stopped at step {result.step}/{config.steps} (time limit); "
              "rerun to resume")
        return 3
    print(f"{args.out}: {result.step} steps, {result.history['wall_s'] / 60:.1f} min, "
          f"validation loss {val[1]:.4f} -> {result.weights}")
    if args.export is not None and result.weights is not None:
        args.export.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(result.weights, args.export / f"{config.variant}.pt")
        shutil.copyfile(Path(config.out) / "loss.png", args.export / f"{config.variant}_loss.png")
        (args.export / f"{config.variant}.md").write_text(model_card(result, config))
        print(f"exported {args.export / config.variant}.pt and .md")
    return 0


def _scene_line(config: TrainConfig) -> str:
    if not config.scene:
        return "no (variant A)"
    line = "yes (ESDF + gradient, 64 x 64 embedding"
    if config.tokens:
        line += "; 16 x 16 scene tokens cross-attended in every other block"
    if config.local:
        line += f"; and the {LOCAL_FIELD_SIZE} x {LOCAL_FIELD_SIZE} local field read at every state"
    return line + ")"
