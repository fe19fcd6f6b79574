"""The paper's Table 1 and attention analysis on the toy world, as one resumable command.

    python -m agra_jax.demo.table1 --workdir=DIR            # the protocol of docs/toyworld.md (hours on 2 cores)
    python -m agra_jax.demo.table1 --workdir=DIR --smoke    # the same pipeline at a tiny budget (minutes)

``--config`` is ``configs/demo.py`` (found from any directory). The protocol (:data:`FULL`, fixed in
docs/toyworld.md before any outcome): one stage-1 run (``train.stage=video_only``: L_vid alone, from the shipped
micro Cosmos), then the arms ``agra_l8``, ``wam`` and ``freeze_backbone`` at several training seeds, every one
initialised from that stage-1 checkpoint (``init.checkpoint``; the head from its own seed), the demo recipe
otherwise. Each joint run is trained in slices ending at the CKA points (``train.stop_after``), measured after
each slice (layer-8 linear CKA to the stage-1 video DiT), then at its end: the action head's Attention-in-Mask
ratio and Centroid Error against the interaction masks (``analyze attention``), the Matched Sensitivity Ratio
under Mean / Zero / Shuffle / Swap (``analyze intervene``), the video DiT's text attention (``analyze
text-attention``; also for stage 1) on held-out diagnostic scenes, and closed-loop success per split on held-out
evaluation scenes.

Resumable: every finished piece is a JSON under ``DIR/pieces/`` and is skipped on a rerun; a training slice
interrupted (Ctrl-C / SIGTERM checkpoint, or a kill) resumes from the run's latest checkpoint. ``DIR/protocol.json``
pins the protocol: a DIR of another protocol is refused. The result: ``DIR/table1.md`` (the Markdown table with
the paper's numbers beside it) and ``DIR/summary.json`` (:mod:`agra_jax.demo.table1_report`).
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import importlib.util
import json
import logging
import math
import os
import sys
import time
from collections.abc import Callable

import jax
import numpy as np
from absl import logging as absl_logging

from agra_jax import cli
from agra_jax.config.loader import resolve_config
from agra_jax.demo import table1_report
from agra_jax.demo.recipe import evaluate, prepare_toyworld_data
from agra_jax.demo.table1_report import ARMS, SPLITS
from agra_jax.diagnostics import attention, intervene, text_attention
from agra_jax.diagnostics.data import batch_observation, load_samples
from agra_jax.diagnostics.forward import Passes
from agra_jax.diagnostics.metrics import linear_cka
from agra_jax.models.wam_config import variant
from agra_jax.policy import load_policy
from agra_jax.toyworld.lerobot_writer import write_dataset
from agra_jax.training.loop import train
from agra_jax.training.task import build_task

log = logging.getLogger("agra_jax.table1")

KINDS = ("mean", "zero", "shuffle", "swap")


@dataclasses.dataclass(frozen=True)
class Protocol:
    """Every number of the protocol (docs/toyworld.md, "Table 1 protocol")."""

    name: str
    train_episodes: int  # expert episodes of the id split, data seed 0 (the demo's training set)
    stage1_steps: int  # video_only, L_vid alone, batch ``batch``, from the shipped micro Cosmos, train.seed 0
    steps: int  # every joint run
    cka_points: tuple[int, ...]  # training slices end here; the last is ``steps``
    seeds: tuple[int, ...]  # train.seed of the joint runs (head init, noise, data order); data fixed
    batch: int
    diag_episodes: int  # held-out diagnostic scenes: id split, data seed ``diag_seed``
    diag_seed: int
    diag_samples: int  # window starts drawn from them (load_samples seed 0)
    eval_episodes: int  # closed loop per split, eval seed ``eval_seed``
    eval_seed: int
    fast_compile: bool = False

    def validate(self) -> Protocol:
        if not self.cka_points or self.cka_points[-1] != self.steps or list(self.cka_points) != sorted(self.cka_points):
            raise ValueError(f"protocol {self.name}: cka_points {self.cka_points} must rise to steps={self.steps}")
        if len(self.seeds) < 2:
            raise ValueError(f"protocol {self.name}: a standard error needs >= 2 seeds, got {self.seeds}")
        return self


FULL = Protocol(
    "full",
    train_episodes=200,
    stage1_steps=200,
    steps=2400,
    cka_points=(800, 1600, 2400),
    seeds=(0, 1, 2),
    batch=8,
    diag_episodes=48,
    diag_seed=7100,
    diag_samples=64,
    eval_episodes=50,
    eval_seed=7000,
)
# The same pipeline at a tiny budget, on scenes of its own (so a smoke run never looks at FULL's held-out scenes).
SMOKE = Protocol(
    "smoke",
    train_episodes=6,
    stage1_steps=2,
    steps=3,
    cka_points=(1, 2, 3),
    seeds=(0, 1),
    batch=4,
    diag_episodes=3,
    diag_seed=9100,
    diag_samples=3,
    eval_episodes=2,
    eval_seed=9000,
    fast_compile=True,
)


# ------------------------------------------------------------------------------------------------ bookkeeping
class Pieces:
    """One JSON per finished piece under ``root``; :meth:`get` computes a piece only when its file is absent."""

    def __init__(self, root: str):
        self.root = root

    def path(self, name: str) -> str:
        return os.path.join(self.root, f"{name}.json")

    def done(self, name: str) -> bool:
        return os.path.exists(self.path(name))

    def get(self, name: str, compute: Callable[[], dict]) -> dict:
        path = self.path(name)
        if os.path.exists(path):
            with open(path) as fh:
                return json.load(fh)
        t0 = time.time()
        log.info("table1: %s ...", name)
        value = dict(compute())
        value["piece_seconds"] = round(time.time() - t0, 2)
        os.makedirs(os.path.dirname(path), exist_ok=True)
        tmp = path + ".tmp"
        with open(tmp, "w") as fh:
            json.dump(value, fh, indent=1)
        os.replace(tmp, path)  # a piece is there whole or not at all
        return value


def pin_protocol(workdir: str, protocol: Protocol) -> None:
    """Write ``protocol.json``, or check that the one there is this protocol."""
    path = os.path.join(workdir, "protocol.json")
    want = json.loads(json.dumps(dataclasses.asdict(protocol)))
    if os.path.exists(path):
        with open(path) as fh:
            have = json.load(fh)
        if have != want:
            raise SystemExit(
                f"{path} holds protocol {have.get('name')!r} {have}; this command is {want}: use another DIR"
            )
    else:
        os.makedirs(workdir, exist_ok=True)
        with open(path, "w") as fh:
            json.dump(want, fh, indent=1)


# ------------------------------------------------------------------------------------------------ configs
def load_config(config_path: str, variant: str):
    """``get_config("variant=...")`` of the demo config file (what ``--config=PATH:variant=...`` loads)."""
    spec = importlib.util.spec_from_file_location("table1_config", resolve_config(config_path))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.get_config(f"variant={variant}")


def run_overrides(p: Protocol, stage: str, seed: int, stage1: str | None) -> dict:
    """The ``--config.a.b=value`` fields of one training run (the demo recipe otherwise)."""
    steps = p.stage1_steps if stage == "video_only" else p.steps
    every = steps if stage == "video_only" else p.cka_points[0]
    out = {
        "train.stage": stage,
        "train.num_steps": steps,
        "train.batch_size": p.batch,
        "train.seed": seed,
        "train.checkpoint_every": every,
        "train.keep_last": 10,  # every CKA point stays until measured, through interruptions
        "train.log_every": math.gcd(20, *((steps,) if stage == "video_only" else p.cka_points)),  # logs each slice end
        "train.fast_compile": p.fast_compile,
        "toyworld.episodes": p.train_episodes,
        "toyworld.data_seed": 0,
        "toyworld.eval_episodes": 0,  # evaluated by this protocol, on its own scenes
    }
    if stage1:
        out["init.checkpoint"] = stage1
    return out


def command_line(config_path: str, variant: str, workdir: str, overrides: dict) -> list[str]:
    """The equivalent ``python -m agra_jax.train`` command (recorded with each slice)."""
    flags = [f"--config.{k}={v}" for k, v in overrides.items()]
    return [
        "python",
        "-m",
        "agra_jax.train",
        f"--config={config_path}:variant={variant}",
        f"--workdir={workdir}",
        *flags,
    ]


def _set(config, overrides: dict) -> None:
    for key, value in overrides.items():
        node, *path = key.split(".")
        target = config[node]
        for part in path[:-1]:
            target = target[part]
        target[path[-1]] = value


def latest_step(run_dir: str) -> int:
    ck = os.path.join(run_dir, "checkpoints")
    steps = [int(d) for d in os.listdir(ck) if d.isdigit()] if os.path.isdir(ck) else []
    return max(steps, default=0)


# ------------------------------------------------------------------------------------------------ heavy steps
def prepare_data(config_path: str, workdir: str, p: Protocol) -> dict:
    """The training set + stats (``DIR/data/toyworld_id``, ``DIR/stats.json``) and the diagnostic scenes."""
    config = load_config(config_path, "wam")
    _set(config, {"toyworld.episodes": p.train_episodes, "toyworld.data_seed": 0})
    prepare_toyworld_data(config, workdir)
    h, w = config.data.image_size
    diag = os.path.join(workdir, "data", "toyworld_diag")
    write_dataset(diag, p.diag_episodes, split="id", seed=p.diag_seed, height=h, width=w, overwrite=True)
    return {"train": os.path.join(workdir, "data", "toyworld_id"), "diag": diag}


def train_slice(config_path: str, workdir: str, variant: str, run: str, overrides: dict, stop_after: int) -> dict:
    """Train run ``run`` (``DIR/runs/<run>``, sharing ``DIR/data`` and ``DIR/stats.json``) to ``stop_after``."""
    run_dir = os.path.join(workdir, "runs", run)
    os.makedirs(run_dir, exist_ok=True)
    for name in ("data", "stats.json"):  # the demo recipe finds its data in the run's workdir
        link = os.path.join(run_dir, name)
        if not os.path.lexists(link):
            os.symlink(os.path.join(workdir, name), link)
    overrides = dict(overrides, **{"train.stop_after": stop_after})
    command = command_line(config_path, variant, run_dir, overrides)
    t0 = time.time()
    if latest_step(run_dir) < stop_after:
        config = load_config(config_path, variant)
        _set(config, overrides)
        task = build_task(config, run_dir)
        with open(os.path.join(run_dir, "config.json"), "w") as fh:
            fh.write(config.to_json_best_effort(indent=2))
        last = train(config, run_dir, task)
        if last.get("final_step") != stop_after:
            raise SystemExit(f"{run} stopped at step {last.get('final_step')}; rerun the same command to continue")
    return {
        "run": run,
        "step": stop_after,
        "command": command,
        "seconds": round(time.time() - t0, 1),
        "metrics": _logged(run_dir, stop_after),
    }


def _logged(run_dir: str, step: int) -> dict:
    """The last record of ``metrics.jsonl`` up to ``step`` (``{}`` when none was logged: a run of this protocol logs
    at every slice end, one resumed from an older protocol version may not have)."""
    path = os.path.join(run_dir, "metrics.jsonl")
    if not os.path.exists(path):
        return {}
    with open(path) as fh:
        records = [json.loads(line) for line in fh if line.strip()]
    records = [r for r in records if r.get("step", 0) <= step]
    return records[-1] if records else {}


def step_dir(workdir: str, run: str, step: int) -> str:
    return os.path.join(workdir, "runs", run, "checkpoints", str(step))


@functools.lru_cache(maxsize=2)  # the stage-1 checkpoint (every CKA) and the run's latest: one policy load each
def _passes_and_samples(checkpoint: str, diag: str, p: Protocol):
    passes = Passes(load_policy(checkpoint))
    return passes, load_samples(passes.policy, checkpoint, data=diag, num=p.diag_samples, seed=0)


def aligned_layer(passes) -> int:
    """The paper's layer 8 on this video DiT (``agra_l8``'s aligned layer on the configured preset)."""
    return variant("agra_l8", passes.policy.config.model.preset).agra_layers[0]


def layer_features(checkpoint: str, diag: str, p: Protocol) -> tuple[int, np.ndarray]:
    """``(layer, [samples, T', gh, gw, D])``: the paper's layer 8 in the sigma = 1 pass (the head's input pass) on
    the diagnostic samples, seeded video noise (the same for every checkpoint)."""
    passes, samples = _passes_and_samples(checkpoint, diag, p)
    layer = aligned_layer(passes)
    x = passes.inputs(batch_observation(samples))
    _, video_noise = passes.noise(len(samples), seed=0)
    _, hidden = passes.tokens(passes.encode(x["image"]), video_noise, x["text"], extra_taps=(layer,))
    return layer, np.asarray(hidden[layer])


def measure_cka(checkpoint: str, stage1: str, diag: str, p: Protocol) -> dict:
    """Linear CKA of the paper's layer 8 between ``checkpoint`` and the stage-1 checkpoint: over every token of the
    sigma = 1 pass (what the bridge reads) and over the observed frame's tokens alone."""
    layer, ours = layer_features(checkpoint, diag, p)
    _, ref = layer_features(stage1, diag, p)
    flat = lambda x: x.reshape(-1, x.shape[-1])  # noqa: E731
    return {
        "layer": layer,
        "cka_all_tokens": linear_cka(flat(ours), flat(ref)),
        "cka_observed_frame": linear_cka(flat(ours[:, 0]), flat(ref[:, 0])),
        "checkpoint": checkpoint,
    }


def measure_diagnostics(checkpoint: str, diag: str, out: str, p: Protocol, which: str) -> dict:
    """``analyze attention`` / ``intervene`` / ``text-attention`` of ``checkpoint`` on the diagnostic samples."""
    passes, samples = _passes_and_samples(checkpoint, diag, p)
    if which == "attention":
        report = attention.run(passes, samples, out, seed=0)
    elif which == "intervene":
        report = intervene.run(passes, samples, out, seed=0, kinds=KINDS)
        report.pop("heatmaps_minmax")  # the heatmaps stay in the npz next to the PNG
    else:
        report = text_attention.run(passes, samples, out, seed=0)
    report.pop("samples")  # per-sample detail stays in ``out``
    return dict(report, checkpoint=checkpoint)


def measure_closed_loop(checkpoint: str, out: str, p: Protocol) -> dict:
    return evaluate(checkpoint, list(SPLITS), p.eval_episodes, out, seed=p.eval_seed)


# ------------------------------------------------------------------------------------------------ the protocol
def run_protocol(workdir: str, p: Protocol, config_path: str = "configs/demo.py") -> dict:
    """Every piece in order, each skipped when done (see the module docstring); returns the summary."""
    p.validate()
    workdir = os.path.abspath(workdir)
    pin_protocol(workdir, p)
    pieces = Pieces(os.path.join(workdir, "pieces"))
    data = pieces.get("data", lambda: prepare_data(config_path, workdir, p))
    diag = data["diag"]

    s1_over = run_overrides(p, "video_only", 0, None)
    pieces.get("stage1/train", lambda: train_slice(config_path, workdir, "agra_l8", "stage1", s1_over, p.stage1_steps))
    stage1 = step_dir(workdir, "stage1", p.stage1_steps)
    out = os.path.join(workdir, "analysis")
    pieces.get("stage1/text_attention", lambda: measure_diagnostics(stage1, diag, f"{out}/stage1", p, "text_attention"))

    for seed in p.seeds:  # seed-major: an interrupted protocol holds whole paired seeds of every arm first
        for arm in ARMS:
            run = f"{arm}_s{seed}"
            over = run_overrides(p, "joint", seed, stage1)
            for step in p.cka_points:
                pieces.get(f"{run}/train_{step}", lambda: train_slice(config_path, workdir, arm, run, over, step))  # noqa: B023
                ck = step_dir(workdir, run, step)
                pieces.get(f"{run}/cka_{step}", lambda: measure_cka(ck, stage1, diag, p))  # noqa: B023
            final, where = step_dir(workdir, run, p.steps), f"{out}/{run}"
            for which in ("attention", "intervene", "text_attention"):
                pieces.get(f"{run}/{which}", lambda: measure_diagnostics(final, diag, where, p, which))  # noqa: B023
            pieces.get(f"{run}/closed_loop", lambda: measure_closed_loop(final, f"{where}/eval", p))  # noqa: B023

    summary = table1_report.summarize(pieces.root, p)
    write_tables(workdir, summary, p)
    return summary


def write_tables(workdir: str, summary: dict, p: Protocol, suffix: str = "") -> str:
    """``DIR/summary<suffix>.json`` and ``DIR/table1<suffix>.md``; returns the Markdown's path."""
    with open(os.path.join(workdir, f"summary{suffix}.json"), "w") as fh:
        json.dump(summary, fh, indent=1)
    path = os.path.join(workdir, f"table1{suffix}.md")
    with open(path, "w") as fh:
        fh.write(table1_report.markdown(summary, p))
    return path


def write_partial_report(workdir: str, p: Protocol) -> str:
    """``DIR/table1_partial.md`` (and ``summary_partial.json``) over the seeds finished in every arm, while the
    protocol runs or after an interruption; nothing is trained or measured. Returns the Markdown's path."""
    workdir = os.path.abspath(workdir)
    pin_protocol(workdir, p)  # a DIR of another protocol is refused here too
    root = os.path.join(workdir, "pieces")
    summary = table1_report.summarize(root, p, table1_report.finished_seeds(root, p))
    return write_tables(workdir, summary, p, "_partial")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--workdir", required=True, help="where every run, piece and the table go")
    parser.add_argument("--smoke", action="store_true", help="the same pipeline at a tiny budget (SMOKE)")
    parser.add_argument("--config", default="configs/demo.py", help="the demo config (file or recipe name)")
    parser.add_argument(
        "--report", action="store_true", help="only write DIR/table1_partial.md over the seeds finished in every arm"
    )
    args = parser.parse_args(argv)
    protocol = SMOKE if args.smoke else FULL
    if args.report:
        print(f"table1: {write_partial_report(args.workdir, protocol)}")
        return
    logging.basicConfig(level=logging.WARNING, stream=sys.stderr, format="%(asctime)s %(name)s: %(message)s")
    logging.getLogger("agra_jax").setLevel(logging.INFO)  # orbax's INFO lines (absl, std logger) stay quiet

    absl_logging.set_verbosity(absl_logging.WARNING)

    jax.config.update("jax_compilation_cache_dir", os.path.expanduser("~/.cache/agra_jax/xla"))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    t0 = time.time()
    run_protocol(args.workdir, protocol, args.config)
    print(f"table1: {os.path.join(os.path.abspath(args.workdir), 'table1.md')} ({time.time() - t0:.0f} s this call)")


if __name__ == "__main__":
    cli.main(main)
