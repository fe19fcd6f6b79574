"""Offline evaluation of a checkpoint: action error per horizon step on held-out episodes, and for
toy-world checkpoints the closed-loop success per split (:func:`agra_jax.demo.recipe.evaluate`).

    python -m agra_jax.eval --checkpoint=WORKDIR [--data=DATASET] [--split=id --episodes=8] [--out=DIR]

Held-out data: ``--data`` (a LeRobot dataset of the checkpoint's embodiment; ``--episodes`` of its episodes,
all when 0), or -- for a toy-world checkpoint without ``--data`` -- ``--episodes`` fresh expert episodes of
``--split`` written with a seed the training set did not use (``toyworld.data_seed + 1 + --seed``).
Windows start every ``--window_stride`` frames. Errors (masked to real steps and the embodiment's dims)
per horizon step k: MSE and MAE in normalised units (the training targets) and raw units; the report
is ``OUT/eval_offline.json`` (default ``OUT = WORKDIR/eval``), closed loop adds ``OUT/eval.json``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import os
import sys
import time

import numpy as np

from agra_jax import cli
from agra_jax.config.errors import ConfigError, MissingPathError
from agra_jax.data.config import DataConfig
from agra_jax.data.normalize import Normalizer
from agra_jax.data.pipeline import open_source
from agra_jax.data.resize import resize
from agra_jax.demo.recipe import evaluate as closed_loop
from agra_jax.diagnostics.data import checkpoint_workdir, source_config
from agra_jax.policy import load_policy, resolve_checkpoint
from agra_jax.toyworld.lerobot_writer import write_dataset
from agra_jax.training.metrics import Progress


def _heldout_toyworld(policy, out: str, split: str, episodes: int, seed: int) -> str:
    t = policy.config.toyworld
    root = os.path.join(out, f"heldout_{split}_seed{t.data_seed + 1 + seed}")
    if not os.path.exists(os.path.join(root, "toyworld", "info.json")):
        h, w = policy.image_size
        write_dataset(root, episodes, split=split, seed=t.data_seed + 1 + seed, height=h, width=w, overwrite=True)
    return root


def _action_normalizer(policy, step_dir: str, source):
    """The training normaliser of the first source's actions (offset/scale and the q99 clip), from the
    checkpoint's stats asset."""
    with open(os.path.join(step_dir, "stats", "metadata")) as fh:
        stats = json.load(fh).get("stats", {})
    data = DataConfig.from_any(policy.config.data.to_dict())
    name = data.sources[0].name
    where = f"checkpoint {step_dir} stats for source {name}"
    return Normalizer(stats.get(name), data.norm_modes(0), {"action": source.action_dim}, source.key_slices, where)


def offline_errors(policy, step_dir: str, data: str, *, episodes: int, window_stride: int, batch: int, seed: int):
    """Per-step error arrays over all windows of the first ``episodes`` episodes of ``data``."""
    cfg, emb = source_config(policy, step_dir, data)
    source = open_source(dataclasses.replace(cfg, episodes=()))
    e = policy.embodiments[emb]
    normalizer = _action_normalizer(policy, step_dir, source)
    k = policy.cfg.action.action_horizon
    size = tuple(policy.image_size)
    resize_mode = policy.resize_mode  # as training resized (the run's data.resize_mode)

    windows = []
    n_eps = source.num_episodes if episodes <= 0 else min(episodes, source.num_episodes)
    for pos in range(n_eps):
        for t in range(0, source.length(pos), window_stride):
            windows.append((pos, t))
    rng = np.random.default_rng(seed)
    sq = {"normalized": np.zeros(k), "raw": np.zeros(k)}
    ab = {"normalized": np.zeros(k), "raw": np.zeros(k)}
    count = np.zeros(k)
    progress = Progress(-(-len(windows) // batch), enabled=True, unit="batches")
    for start in range(0, len(windows), batch):
        part = windows[start : start + batch]
        images, states, truth, valid, texts = [], [], [], [], []
        for pos, t in part:
            low, n = source.low_dim(pos), source.length(pos)
            images.append(resize(source.frames(pos, np.asarray([t])), size, resize_mode)[0])
            states.append(low.state[t])
            steps = t + np.arange(k)
            truth.append(low.action[np.minimum(steps, n - 1)])
            valid.append(steps < n)
            texts.append(str(low.instruction[t]))
        b = len(part)
        fill = lambda xs, pad=batch - b: xs + [xs[-1]] * pad  # noqa: E731  (one compiled batch shape)
        obs = {
            "image": np.stack(fill(images)),
            "state": np.stack(fill(states)).astype(np.float32),
            "instruction": fill(texts),
            "embodiment_id": np.full((batch,), emb, np.int32),
        }
        noise_a = rng.standard_normal(policy.action_noise_shape(batch)).astype(np.float32)
        noise_v = rng.standard_normal(policy.video_noise_shape(batch)).astype(np.float32)
        pred = policy.sample_normalized(obs, action_noise=noise_a, video_noise=noise_v)
        pred_raw = policy.unnormalize(pred, obs["embodiment_id"])[:b]
        pred_norm = pred[:b, :, : e.action_dim]
        truth = np.stack(truth).astype(np.float64)
        valid = np.stack(valid).astype(np.float64)  # [b, K]
        pairs = {
            "raw": (pred_raw[..., : e.action_dim], truth),
            "normalized": (pred_norm, normalizer.normalize("action", truth).astype(np.float64)),
        }
        for unit, (p, y) in pairs.items():
            err = p.astype(np.float64) - y
            sq[unit] += ((err**2).mean(-1) * valid).sum(0)
            ab[unit] += (np.abs(err).mean(-1) * valid).sum(0)
        count += valid.sum(0)
        progress.update(start // batch + 1, f"of {batch} windows (offline action error)")
    progress.close()
    c = np.maximum(count, 1)
    report = {"data": cfg.path, "episodes": n_eps, "windows": len(windows), "window_stride": window_stride}
    for unit in ("normalized", "raw"):
        report[unit] = {
            "mse_per_step": (sq[unit] / c).tolist(),
            "mae_per_step": (ab[unit] / c).tolist(),
            "mse": float(sq[unit].sum() / c.sum()),
            "mae": float(ab[unit].sum() / c.sum()),
        }
    report["windows_per_step"] = count.astype(int).tolist()
    return report


def evaluate(args: argparse.Namespace, policy=None) -> dict:
    step_dir = resolve_checkpoint(args.checkpoint)
    if args.data is not None and not os.path.isdir(args.data):
        raise MissingPathError(f"--data={args.data}: no such dataset directory (a LeRobot dataset's root)")
    policy = load_policy(step_dir) if policy is None else policy
    out = args.out or os.path.join(checkpoint_workdir(step_dir), "eval")
    os.makedirs(out, exist_ok=True)
    toy = "toyworld" in policy.config and policy.config.toyworld.enabled
    data = args.data
    if data is None:
        if not toy:
            raise ConfigError(
                f"--data is required: checkpoint {step_dir} was not trained on the toy world, so give a held-out"
                " LeRobot dataset of its embodiment (--data=DATASET)"
            )
        data = _heldout_toyworld(policy, out, args.split, max(args.episodes, 1), args.seed)
    t0 = time.time()
    report = {"checkpoint": step_dir, "seed": args.seed, "split": args.split if args.data is None else None}
    report["offline"] = offline_errors(
        policy,
        step_dir,
        data,
        episodes=args.episodes,
        window_stride=args.window_stride,
        batch=args.batch,
        seed=args.seed,
    )
    report["offline"]["seconds"] = time.time() - t0
    off = report["offline"]["normalized"]
    print(f"offline: normalised MSE {off['mse']:.4f} (per step {np.round(off['mse_per_step'], 4).tolist()})")
    if toy and args.closed_loop_episodes > 0:
        splits = args.splits.split(",") if args.splits else list(policy.config.toyworld.eval_splits)
        report["closed_loop"] = closed_loop(
            step_dir, splits, args.closed_loop_episodes, out, seed=policy.config.toyworld.eval_seed
        )["splits"]
    with open(os.path.join(out, "eval_offline.json"), "w") as fh:
        json.dump(report, fh, indent=2)
    report["out"] = out
    return report


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m agra_jax.eval", description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--data", default=None)
    p.add_argument("--split", default="id", help="toy world: split of the generated held-out episodes")
    p.add_argument("--episodes", type=int, default=8)
    p.add_argument("--window_stride", "--window-stride", type=int, default=4)
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None)
    p.add_argument("--closed_loop_episodes", "--closed-loop-episodes", type=int, default=20)
    p.add_argument("--splits", default="", help="closed loop: comma-separated (default: the config's eval_splits)")
    return p


def main(argv: list[str] | None = None) -> dict:
    logging.basicConfig(level=logging.INFO, stream=sys.stderr, format="%(asctime)s %(name)s: %(message)s")
    return evaluate(parser().parse_args(argv))


if __name__ == "__main__":
    cli.main(main)
