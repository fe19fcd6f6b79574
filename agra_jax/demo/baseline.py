"""Pixel baseline on the demo's data: what a robot-learning user would try first, to tell whether the toy world
(or its data) or the WAM recipe is what keeps the demo's policy weak.

    python -m agra_jax.demo.baseline --out=DIR [--seed=0] [--minutes=10] [--eval_episodes=50]
    python -m agra_jax.demo.baseline --out=DIR ... --config.toyworld.episodes=400   # config overrides

The method (``--head=flow``, the default) follows Diffusion Policy (Chi et al. 2023) with its CNN image encoder:
the current 64x96 frame through a small FiLM ResNet (FiLM on the instruction, as BC-Z / RT-1), spatial-softmax
keypoints, the state and the instruction -> an observation embedding that conditions a denoiser of the whole
16-step action chunk, here trained by flow matching (the demo head's conventions: GR00T's tau draw,
``agra_jax.models.flow``) and sampled by Euler steps; ``--head=regression`` regresses the chunk directly (L1, as
ACT). Data: the demo's own (``configs/demo.py``: 200 expert ID episodes, data seed 0, generated into ``OUT`` by
``recipe.prepare_toyworld_data``, windows built by the data pipeline, ``baseline_data``). Training: AdamW at a
constant learning rate after a linear warm-up, EMA of the weights for the policy, for ``--minutes`` of training
(wall time of the loop, compile included) or ``--steps``, whichever ends first. Rerunning the same command with
the same ``--out`` continues from the latest checkpoint (a larger ``--minutes`` trains on); a run whose definition
differs is refused. Then the demo's closed-loop evaluator (``recipe.evaluate``) on the config's four splits writes
``OUT/eval/eval.json`` and the rollout grids; ``OUT/train.json`` holds the training record.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax

from agra_jax import cli
from agra_jax.config.errors import ConfigChangedError, ConfigError
from agra_jax.config.loader import load_config
from agra_jax.demo.baseline_data import batch_rows, load_windows, resolved_data_config
from agra_jax.demo.baseline_model import HEADS, BaselineConfig, BaselineNet
from agra_jax.demo.baseline_policy import (
    RUN_FILE,
    BaselinePolicy,
    checkpoint_steps,
    init_params,
    restore_checkpoint,
    save_checkpoint,
)
from agra_jax.demo.recipe import evaluate, prepare_toyworld_data
from agra_jax.models import flow, losses

METHODS = {
    "flow": "Diffusion Policy (Chi et al. 2023), CNN: FiLM ResNet + spatial softmax, flow-matching chunk head",
    "regression": "ACT-style chunk regression (L1) on a FiLM ResNet + spatial softmax",
}
DEFINING = ("config", "overrides", "model", "train")  # what a resumed run must share with the one it continues


def run_definition(args: argparse.Namespace, overrides: list[str], config) -> dict:
    model = BaselineConfig(
        stem=args.stem,
        widths=tuple(int(w) for w in args.widths.split(",")),
        width=args.width,
        head=args.head,
        action_horizon=config.data.action_horizon,
        action_dim=config.model.max_action_dim,
    )
    train = {k: getattr(args, k) for k in ("seed", "batch", "lr", "warmup", "ema", "repeats", "num_inference_steps")}
    return {
        "method": METHODS[args.head],
        "config": args.config,
        "overrides": overrides,
        "model": dataclasses.asdict(model),
        "train": train,
    }


def check_or_write_run(out: str, run: dict) -> None:
    """Write ``OUT/baseline.json``, or refuse when ``OUT`` holds a run defined otherwise."""
    path = os.path.join(out, RUN_FILE)
    if os.path.exists(path):
        with open(path) as fh:
            old = json.load(fh)
        changed = [k for k in DEFINING if json.dumps(old.get(k)) != json.dumps(json.loads(json.dumps(run[k])))]
        if changed:
            raise ConfigChangedError(
                f"--out={out} holds a pixel-baseline run defined otherwise ({', '.join(changed)} differ from "
                f"{path}): rerun with its settings to continue it, or give another --out"
            )
        return
    os.makedirs(out, exist_ok=True)
    with open(path, "w") as fh:
        json.dump(run, fh, indent=2)


def make_train_step(net: BaselineNet, tx, run: dict):
    t = run["train"]
    repeats, ema_decay, head = t["repeats"], t["ema"], net.cfg.head

    def loss_fn(params, image, state, text, actions, mask, key):
        z = net.apply({"params": params}, image, state, text, method="encode")
        if head == "regression":
            pred = net.apply({"params": params}, z, jnp.zeros_like(actions), jnp.zeros(z.shape[:1]), method="head")
            return jnp.sum(jnp.abs(pred - actions) * mask) / jnp.maximum(jnp.sum(mask), 1.0)
        z, actions, mask = (jnp.concatenate([x] * repeats) for x in (z, actions, mask))
        k_tau, k_eps = jax.random.split(key)
        tau = flow.sample_action_tau(k_tau, z.shape[0])
        eps = jax.random.normal(k_eps, actions.shape)
        pred = net.apply({"params": params}, z, flow.interpolate(actions, eps, tau), tau, method="head")
        return losses.masked_mse(pred, flow.velocity_target(actions, eps), mask)

    @jax.jit
    def step(state, image, st, text, actions, mask, key, k):
        value, grads = jax.value_and_grad(loss_fn)(state["params"], image, st, text, actions, mask, key)
        updates, opt = tx.update(grads, state["opt"], state["params"])
        params = optax.apply_updates(state["params"], updates)
        decay = jnp.minimum(ema_decay, (1.0 + k) / (10.0 + k))
        ema = jax.tree_util.tree_map(lambda e, p: decay * e + (1.0 - decay) * p, state["ema"], params)
        return {"params": params, "ema": ema, "opt": opt}, value

    return step


def train(args: argparse.Namespace, config, run: dict, out: str) -> dict:
    """Train until ``--minutes`` / ``--steps``; resume from the latest checkpoint. Returns the last meta."""
    t = run["train"]
    windows = load_windows(resolved_data_config(config, out), config.text.max_tokens, config.text.dim)
    net = BaselineNet(BaselineConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in run["model"].items()}))
    schedule = optax.join_schedules(
        [optax.linear_schedule(0.0, t["lr"], t["warmup"]), optax.constant_schedule(t["lr"])], [t["warmup"]]
    )
    tx = optax.chain(optax.clip_by_global_norm(1.0), optax.adamw(schedule, weight_decay=0.0))
    params = init_params(net, config, t["seed"])
    state = {"params": params, "ema": params, "opt": tx.init(params)}
    meta = {
        "step": 0,
        "train_seconds": 0.0,
        "losses": [],
        "windows": len(windows),
        "episodes": config.toyworld.episodes,
    }
    done = checkpoint_steps(out)
    if done:
        state, meta = restore_checkpoint(out, done[-1], state)
        print(f"resuming {out} at step {meta['step']} ({meta['train_seconds']:.0f} s trained)", flush=True)
    step_fn = make_train_step(net, tx, run)
    a, budget = windows.arrays, args.minutes * 60.0
    step, trained, since, window = meta["step"], meta["train_seconds"], meta["step"], []
    start = time.time() - trained
    while trained < budget and (args.steps <= 0 or step < args.steps):
        rows = batch_rows(len(windows), t["batch"], t["seed"], step)
        batch = (a["image"][rows], a["state"][rows], windows.text[a["instruction_id"][rows]], a["actions"][rows])
        key = jax.random.fold_in(jax.random.PRNGKey(t["seed"]), step)
        state, loss = step_fn(state, *batch, a["action_mask"][rows], key, step)
        window.append(loss)
        step += 1
        trained = time.time() - start
        if step % args.log_every == 0 or trained >= budget or step == args.steps:
            mean = float(np.mean(jax.device_get(window)))
            meta["losses"].append([step, mean])
            window = []
            print(f"step {step}  loss {mean:.4f}  {trained:.0f} s of {budget:.0f}", flush=True)
        if step - since >= args.checkpoint_every:
            meta.update(step=step, train_seconds=trained)
            save_checkpoint(out, step, state, meta)
            since = step
    if not done or step != done[-1]:
        meta.update(step=step, train_seconds=trained)
        save_checkpoint(out, step, state, meta)
    return meta


def evaluate_run(args: argparse.Namespace, config, out: str, step: int) -> dict:
    """The demo's closed-loop evaluation of the latest checkpoint (skipped when ``eval.json`` already holds it)."""
    eval_dir = os.path.join(out, "eval")
    checkpoint = os.path.join(out, "checkpoints", str(step))
    splits = args.eval_splits.split(",") if args.eval_splits else list(config.toyworld.eval_splits)
    seed = config.toyworld.eval_seed if args.eval_seed is None else args.eval_seed
    execute = config.toyworld.execute_steps
    path = os.path.join(eval_dir, "eval.json")
    if os.path.exists(path):
        with open(path) as fh:
            old = json.load(fh)
        same = (old.get("checkpoint"), old.get("episodes"), old.get("seed"), list(old.get("splits", {})))
        if same == (checkpoint, args.eval_episodes, seed, splits):
            print(f"{path} already evaluates {checkpoint}; skipped")
            return old
    return evaluate(
        checkpoint, splits, args.eval_episodes, eval_dir, seed=seed, execute=execute, policy=BaselinePolicy(out, step)
    )


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m agra_jax.demo.baseline",
        description=__doc__.split("\n\n")[0],
        epilog="Any --config.a.b=value overrides the demo config (e.g. --config.toyworld.episodes=400).",
    )
    p.add_argument("--out", required=True, help="run directory (a rerun with the same one continues it)")
    p.add_argument("--config", default="configs/demo.py", help="the demo config whose data and evaluation are used")
    p.add_argument("--seed", type=int, default=0, help="training seed (init, batches, noise)")
    p.add_argument("--minutes", type=float, default=10.0, help="training budget, wall time of the training loop")
    p.add_argument("--steps", type=int, default=0, help="stop at this step too (0: the time budget alone)")
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--warmup", type=int, default=200, help="linear warm-up steps")
    p.add_argument("--ema", type=float, default=0.999, help="EMA decay of the policy's weights")
    p.add_argument("--head", choices=HEADS, default="flow")
    p.add_argument("--repeats", type=int, default=4, help="flow: (tau, eps) draws per sample")
    p.add_argument("--num_inference_steps", type=int, default=10, help="flow: Euler steps")
    p.add_argument("--stem", type=int, default=4, help="patchify stem: kernel and stride")
    p.add_argument("--widths", default="32,64", help="ResNet stage widths")
    p.add_argument("--width", type=int, default=256, help="embedding / head MLP width")
    p.add_argument("--checkpoint_every", type=int, default=500)
    p.add_argument("--log_every", type=int, default=100)
    p.add_argument("--eval_episodes", type=int, default=50, help="closed-loop episodes per split (0: no evaluation)")
    p.add_argument("--eval_splits", default="", help="comma-separated (default: the config's eval_splits)")
    p.add_argument("--eval_seed", type=int, default=None, help="default: the config's toyworld.eval_seed")
    return p


def main(argv: list[str] | None = None) -> dict:
    args, rest = parser().parse_known_args(sys.argv[1:] if argv is None else argv)
    overrides = [a for a in rest if a.startswith("--config.")]
    if len(overrides) != len(rest):
        raise ConfigError(f"unknown arguments {[a for a in rest if a not in overrides]} (see --help)")
    if args.minutes <= 0 and args.steps <= 0:
        raise ConfigError("--minutes and --steps: give a positive training budget")
    if args.minutes <= 0:
        args.minutes = float("inf")
    config = load_config(args.config, [o.removeprefix("--config.") for o in overrides])
    if not ("toyworld" in config and config.toyworld.enabled):
        raise ConfigError(f"--config={args.config}: not a toy-world config (config.toyworld.enabled)")
    out = os.path.abspath(args.out)
    run = run_definition(args, overrides, config)
    check_or_write_run(out, run)
    prepare_toyworld_data(config, out)
    t0 = time.time()
    meta = train(args, config, run, out)
    losses_ = meta["losses"]
    record = {
        "method": run["method"],
        "steps": meta["step"],
        "train_seconds": meta["train_seconds"],
        "batch": run["train"]["batch"],
        "loss_first": losses_[0][1] if losses_ else None,
        "loss_last": losses_[-1][1] if losses_ else None,
        "episodes": meta["episodes"],
        "windows": meta["windows"],
        "this_call_seconds": time.time() - t0,
    }
    with open(os.path.join(out, "train.json"), "w") as fh:
        json.dump(dict(record, losses=losses_), fh, indent=2)
    print(json.dumps(record))
    if args.eval_episodes > 0:
        report = evaluate_run(args, config, out, meta["step"])
        record["success"] = {s: r["success"] for s, r in report["splits"].items()}
        print(
            f"{run['method']}, {meta['step']} steps x {record['batch']}: success "
            + ", ".join(f"{s} {v:.3f}" for s, v in record["success"].items())
        )
    return record


if __name__ == "__main__":
    cli.main(main)
