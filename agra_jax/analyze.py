"""Diagnostics of a trained checkpoint (paper §3.2, §4.2): one command per analysis, each writing a JSON
report and pictures into ``--out``, reproducible from ``--seed``.

    python -m agra_jax.analyze attention --checkpoint=WORKDIR [--data=DATASET] [--masks=DIR] --out=DIR
    python -m agra_jax.analyze intervene --checkpoint=WORKDIR --out=DIR [--kinds=mean,zero,shuffle,swap]
    python -m agra_jax.analyze pca       --checkpoint=WORKDIR --out=DIR [--layer=L]
    python -m agra_jax.analyze future    --checkpoint=WORKDIR --out=DIR [--steps=8]
    python -m agra_jax.analyze text-attention --checkpoint=WORKDIR --out=DIR [--data=DATASET]

``--checkpoint``: a step directory or a workdir (latest step). ``--data``: a LeRobot dataset; default the
first training source of the checkpoint (the toy world for the demo). ``--masks``: user interaction masks
(see :mod:`agra_jax.diagnostics.data`); toy-world data brings its own ground truth.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys

from agra_jax import cli
from agra_jax.diagnostics import attention, future, intervene, pca, text_attention
from agra_jax.diagnostics.data import load_samples
from agra_jax.diagnostics.forward import Passes
from agra_jax.diagnostics.render import write_json
from agra_jax.policy import load_policy, resolve_checkpoint

COMMANDS = ("attention", "intervene", "pca", "future", "text-attention")


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m agra_jax.analyze", description=__doc__.split("\n\n")[0])
    p.add_argument("command", choices=COMMANDS)
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--data", default=None)
    p.add_argument("--masks", default=None, help="directory of user mask files (.npz / .png)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--samples", type=int, default=4)
    p.add_argument("--mask_threshold", "--mask-threshold", type=float, default=0.0)
    p.add_argument("--kinds", default="mean,zero,shuffle,swap", help="intervene: comma-separated")
    p.add_argument("--chunk", type=int, default=32, help="intervene: perturbations per batch")
    p.add_argument("--layer", type=int, default=None, help="pca: video DiT layer (default: the aligned one)")
    p.add_argument("--steps", type=int, default=8, help="future: Euler steps of the multi-step sample")
    p.add_argument("--shift", type=float, default=None, help="future: schedule shift (default: video_shift)")
    return p


def analyze(args: argparse.Namespace, passes=None) -> dict:
    """Run one command; ``passes`` (a :class:`agra_jax.diagnostics.forward.Passes` over the policy of
    ``args.checkpoint``) may be reused across commands, with its compiled functions."""
    step_dir = resolve_checkpoint(args.checkpoint)
    passes = Passes(load_policy(step_dir)) if passes is None else passes
    policy = passes.policy
    samples = load_samples(policy, step_dir, data=args.data, num=args.samples, seed=args.seed, masks=args.masks)
    if args.command == "attention":
        report = attention.run(passes, samples, args.out, seed=args.seed, mask_threshold=args.mask_threshold)
    elif args.command == "intervene":
        kinds = tuple(k.strip() for k in args.kinds.split(",") if k.strip())
        report = intervene.run(
            passes, samples, args.out, seed=args.seed, kinds=kinds, mask_threshold=args.mask_threshold, chunk=args.chunk
        )
    elif args.command == "pca":
        report = pca.run(passes, samples, args.out, seed=args.seed, layer=args.layer)
    elif args.command == "text-attention":
        report = text_attention.run(passes, samples, args.out, seed=args.seed, mask_threshold=args.mask_threshold)
    else:
        report = future.run(passes, samples, args.out, seed=args.seed, steps=args.steps, shift=args.shift)
    report["checkpoint"] = step_dir
    write_json(os.path.join(args.out, f"{args.command}.json"), report)
    return report


def main(argv: list[str] | None = None) -> dict:
    logging.basicConfig(level=logging.INFO, stream=sys.stderr, format="%(asctime)s %(name)s: %(message)s")
    args = parser().parse_args(argv)
    report = analyze(args)
    print(f"{args.command}: wrote {args.out}/{args.command}.json and {report.get('png', '')}")
    return report


if __name__ == "__main__":
    cli.main(main)
