"""The CPU demo around the toy world: generate the training set into the workdir when absent,
compute its normalisation stats, and after training evaluate the policy closed loop per split.

Used by ``configs/demo.py`` (``config.toyworld``); ``python -m agra_jax.eval`` runs the same evaluation
on any toy-world checkpoint.
"""

from __future__ import annotations

import json
import logging
import os
import time

import jax
import numpy as np

from agra_jax.data.normalize import save_stats
from agra_jax.data.stats import mixture_stats
from agra_jax.demo.reliance import image_reliance
from agra_jax.policy import load_policy
from agra_jax.toyworld.env import rollout, save_rollout_grid
from agra_jax.toyworld.lerobot_writer import write_dataset
from agra_jax.training.metrics import Progress, parse_loggers
from agra_jax.training.multihost import barrier
from agra_jax.training.wandb_run import log_evaluation

log = logging.getLogger("agra_jax.toyworld")


def dataset_dir(workdir: str, split: str) -> str:
    return os.path.join(workdir, "data", f"toyworld_{split}")


def prepare_toyworld_data(config, workdir: str) -> None:
    """Write the toy-world dataset and ``stats.json`` into ``workdir`` unless they are there already."""
    t = config.toyworld
    h, w = config.data.image_size
    root = dataset_dir(workdir, t.train_split)
    done_marker = os.path.join(root, "toyworld", "info.json")
    if jax.process_index() == 0 and not os.path.exists(done_marker):
        t0 = time.time()
        log.info("writing %d toy-world expert episodes to %s", t.episodes, root)
        progress = Progress(t.episodes, enabled=True, unit="episodes")
        write_dataset(
            root,
            t.episodes,
            split=t.train_split,
            seed=t.data_seed,
            height=h,
            width=w,
            overwrite=True,
            on_episode=lambda n: progress.update(n, "generating the dataset"),
        )
        progress.close()
        log.info("wrote %d toy-world episodes to %s in %.1fs", t.episodes, root, time.time() - t0)
    stats_path = config.data.stats_path.replace("{workdir}", workdir)
    if jax.process_index() == 0 and not os.path.exists(stats_path):
        data = config.data.to_dict()
        data["stats_path"] = ""
        data["sources"] = [dict(s, path=s["path"].replace("{workdir}", workdir)) for s in data["sources"]]
        save_stats(stats_path, mixture_stats(data))

    barrier("toyworld data ready")


class ClosedLoopPolicy:
    """Adapts :class:`agra_jax.policy.Policy` to the simulator: one observation -> an action chunk,
    of which the first ``execute`` steps are run before re-planning. Noise comes from a seeded rng."""

    def __init__(self, policy, execute: int, seed: int = 0, embodiment_id: int = 0):
        self.policy, self.execute, self.embodiment_id = policy, execute, embodiment_id
        self.rng = np.random.default_rng(seed)

    def __call__(self, obs: dict) -> np.ndarray:
        p = self.policy
        batch = {
            "image": obs["image"][None],
            "state": np.asarray(obs["state"], np.float32)[None],
            "instruction": [obs["instruction"]],
            "embodiment_id": np.asarray([self.embodiment_id], np.int32),
        }
        actions = p.sample_actions(
            batch,
            action_noise=self.rng.standard_normal(p.action_noise_shape(1)).astype(np.float32),
            video_noise=self.rng.standard_normal(p.video_noise_shape(1)).astype(np.float32),
        )
        return actions[0, : self.execute, :3]


def evaluate(
    checkpoint: str,
    splits,
    episodes: int,
    out_dir: str,
    *,
    seed: int = 1000,
    execute: int = 8,
    horizon: int = 60,
    policy=None,
) -> dict:
    """Closed-loop success per split and :func:`image_reliance` on the same scenes; writes ``eval.json``
    and one PNG grid per split into ``out_dir``. ``policy``: one already built for ``checkpoint`` (any object
    with :class:`agra_jax.policy.Policy`'s sampling interface, e.g. the pixel baseline's); default
    ``load_policy(checkpoint)``."""
    policy = load_policy(checkpoint) if policy is None else policy
    h, w = policy.image_size
    os.makedirs(out_dir, exist_ok=True)
    report = {"checkpoint": checkpoint, "episodes": episodes, "seed": seed, "execute": execute, "splits": {}}
    progress = Progress(len(splits), enabled=True, unit="splits")
    progress.update(0, f"closed loop, {episodes} episodes each")
    for i, split in enumerate(splits):
        t0 = time.time()
        result = rollout(
            ClosedLoopPolicy(policy, execute, seed), split, episodes, seed=seed, horizon=horizon, height=h, width=w
        )
        grid = save_rollout_grid(os.path.join(out_dir, f"rollouts_{split}.png"), result)
        reliance = image_reliance(policy, split, max(episodes, 2), seed)
        report["splits"][split] = {
            "success": float(result.success_rate),
            "grasp": float(result.grasp_rate),
            "grasp_any": float(result.grasp_any_rate),
            "reach_any": float(result.reach_any_rate),
            "drops_per_episode": result.drops_per_episode,
            **reliance,
            "grid": str(grid),
            "mean_length": float(np.mean(result.lengths)),
            "seconds": time.time() - t0,
        }
        progress.update(i + 1, f"closed loop ({split} done)")
        progress.close()
        print(
            f"{split:10s} success {result.success_rate:.3f} (grasped the instructed object {result.grasp_rate:.3f}"
            f" / any {result.grasp_any_rate:.3f}, reached an object {result.reach_any_rate:.3f},"
            f" dropped it {result.drops_per_episode:.2f}x per episode,"
            f" image reliance {reliance['image_reliance']:.2f}) over {episodes} episodes  ({grid})"
        )
    with open(os.path.join(out_dir, "eval.json"), "w") as fh:
        json.dump(report, fh, indent=2)
    return report


def evaluate_demo(config, workdir: str) -> dict:
    """Closed-loop evaluation after training (``toyworld.eval_episodes=0`` skips it)."""
    t = config.toyworld
    if t.eval_episodes <= 0:
        return {}
    out = os.path.join(workdir, "eval")
    report = evaluate(workdir, list(t.eval_splits), t.eval_episodes, out, seed=t.eval_seed, execute=t.execute_steps)
    if "wandb" in parse_loggers(config.train.loggers):
        log_evaluation(workdir, report)  # into the training's W&B run
    print(f"plots and report: {out}/ (rollouts_<split>.png, eval.json); metrics: {workdir}/metrics.jsonl")
    return report
