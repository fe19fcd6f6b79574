"""Pretrain the demo's tiny video DiT on toy-world video, so the demo starts from a pretrained world model as a
real run starts from Cosmos-Predict2.5-2B (no Cosmos weights can be downloaded here, and none has the ``toy``
preset's width).

    python -m agra_jax.demo.pretrain_video --out=agra_jax/demo/assets/micro_cosmos --steps=2400

It runs the two commands a user would: ``agra_jax.train`` on ``configs/demo.py:variant=agra_l8`` with
``train.stage=video_only`` (the video flow-matching loss: the future latent frame predicted from the clean first
one and the instruction; the action DiT is not trained) plus a **text-grounding** term, on expert data of its own
(``--data_seed``; the demo trains on data seed 0 and evaluates on 1000 and up), then ``agra_jax.convert to-torch``
on the last checkpoint.

Why the grounding term: Cosmos-Predict2.5 arrives grounded — its 8th layer's text cross-attention already marks
the instructed objects (the paper's appendix figure of text-to-video cross-attention per Cosmos layer, the reason
AGRA aligns layer 8) — from web-scale pretraining no toy
run can repeat; video prediction on toy clips alone leaves the micro DiT ignoring the instruction (its held-out
loss is the same to 6 digits with another clip's instruction, and a grounding probe is at chance). So the
pretraining also aligns the paper's layer 8 (``agra_l8``, the head's sigma = 1 pass) to the instruction-dependent
segmentation target (``target.instructed_weight``: the instructed object and box as classes of their own) at
``model.lambda_agra = --grounding``, switched on in this stage by ``train.video_only_agra=True`` (the paper's stage 1,
the default, trains L_vid alone); ``--grounding=0`` is the plain video pretraining (``variant=wam``).

``--out`` receives that export's ``video_dit`` directory (a diffusers ``CosmosTransformer3DModel``:
``config.json`` + ``diffusion_pytorch_model.safetensors``, fp32), which ``init.video_dit`` and diffusers both
read, and ``pretrain.json`` (the command, the data and the video-loss curve). The demo's default
``init.video_dit`` is the one shipped in ``agra_jax/demo/assets/micro_cosmos`` (:data:`MICRO_COSMOS`),
written by the command above; the writing needs torch (``pip install -e ".[test]"``).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
from collections.abc import Sequence

from agra_jax import cli
from agra_jax.demo import MICRO_COSMOS

GROUNDING = 2.0  # lambda_agra of the text-grounding term
INSTRUCTED_WEIGHT = 20.0  # the instructed object / box fractions x this (an object covers ~1/5 of ~2 of 48 tokens)


def train_command(
    config: str,
    workdir: str,
    steps: int,
    episodes: int,
    data_seed: int,
    seed: int,
    extra: Sequence[str] = (),
    grounding: float = GROUNDING,
) -> list[str]:
    """The ``agra_jax.train`` command line of the pretraining run; ``extra``: more ``--config.a.b=value`` flags."""
    grounded = [
        "--config.train.video_only_agra=True",  # stage 1 trains L_vid alone unless switched
        f"--config.model.lambda_agra={grounding}",
        "--config.target.kind=segmentation",
        f"--config.target.instructed_weight={INSTRUCTED_WEIGHT}",
    ]
    return [
        sys.executable,
        "-m",
        "agra_jax.train",
        f"--config={config}:variant={'agra_l8' if grounding > 0 else 'wam'}",
        *(grounded if grounding > 0 else []),
        f"--workdir={workdir}",
        "--config.train.stage=video_only",
        "--config.init.video_dit=",  # from scratch, not from the shipped asset
        "--config.init.allow_random=True",
        f"--config.train.num_steps={steps}",
        f"--config.train.checkpoint_every={steps}",
        f"--config.train.seed={seed}",
        f"--config.toyworld.data_seed={data_seed}",
        f"--config.toyworld.episodes={episodes}",
        "--config.toyworld.eval_episodes=0",  # nothing to evaluate: the action DiT is untrained
        *extra,
    ]


def run_record(workdir: str) -> dict:
    """``{"loss_video": [[step, loss], ...], "loss_agra": (with grounding), "step_time_s": median}`` from the
    run's ``metrics.jsonl``."""
    with open(os.path.join(workdir, "metrics.jsonl")) as fh:
        records = [json.loads(line) for line in fh if line.strip()]
    times = [r["step_time_s"] for r in records if "step_time_s" in r]
    return {
        **{
            key: [[r["step"], round(float(r[key]), 4)] for r in records if key in r]
            for key in ("loss_video", "loss_agra")
            if any(key in r for r in records)
        },
        "step_time_s": round(float(sorted(times)[len(times) // 2]), 4) if times else None,
    }


def pretrain(
    out: str,
    *,
    config: str,
    steps: int,
    episodes: int,
    data_seed: int,
    seed: int,
    workdir: str,
    extra: Sequence[str] = (),
    grounding: float = GROUNDING,
) -> str:
    """Run the pretraining and the export (see the module docstring); returns ``out``. A ``workdir`` that holds
    the finished run is resumed at its last step (nothing retrained) and only exported."""
    command = train_command(config, workdir, steps, episodes, data_seed, seed, extra, grounding)
    subprocess.run(command, check=True)
    export_dir = os.path.join(workdir, "export")
    checkpoint = os.path.join(workdir, "checkpoints", str(steps))
    subprocess.run(
        [sys.executable, "-m", "agra_jax.convert", "to-torch", f"--checkpoint={checkpoint}", f"--out={export_dir}"],
        check=True,
    )
    if os.path.exists(out):
        shutil.rmtree(out)
    shutil.copytree(os.path.join(export_dir, "video_dit"), out)
    record = {
        "command": command[1:],
        "steps": steps,
        "episodes": episodes,
        "data_seed": data_seed,
        "seed": seed,
        "grounding": grounding,
        **run_record(workdir),
    }
    with open(os.path.join(out, "pretrain.json"), "w") as fh:
        json.dump(record, fh, indent=1)
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default=MICRO_COSMOS, help="diffusers CosmosTransformer3DModel directory to write")
    p.add_argument("--config", default="configs/demo.py", help="the demo config (file or recipe name)")
    p.add_argument("--steps", type=int, default=2400)
    p.add_argument("--episodes", type=int, default=400, help="expert episodes of the id split")
    p.add_argument("--data_seed", type=int, default=7, help="toy-world data seed (the demo trains on 0)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--grounding", type=float, default=GROUNDING, help="lambda of the text-grounding term (0: off)")
    p.add_argument("--workdir", default="", help="where the run lives (default: a temporary directory)")
    p.add_argument("--set", action="append", default=[], metavar="--config.a.b=value", help="more config flags")
    args = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        workdir = args.workdir or tmp
        kwargs = dict(config=args.config, steps=args.steps, episodes=args.episodes, data_seed=args.data_seed)
        kwargs.update(grounding=args.grounding)
        print(pretrain(args.out, seed=args.seed, workdir=workdir, extra=args.set, **kwargs))


if __name__ == "__main__":
    cli.main(main)
