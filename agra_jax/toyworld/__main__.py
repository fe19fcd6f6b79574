"""CLI: generate scripted-expert demonstrations of the toy world as a LeRobot v2.1 dataset.

    python -m agra_jax.toyworld --out=DIR --episodes=N --split=id [--seed=0] [--height=64 --width=96]

Prints a JSON summary (frames, tasks, episode lengths, skipped seeds, seconds per episode).
"""

from __future__ import annotations

import argparse
import json

from agra_jax import cli
from agra_jax.toyworld.env import DEFAULT_HORIZON
from agra_jax.toyworld.lerobot_writer import write_dataset
from agra_jax.toyworld.splits import SPLITS
from agra_jax.toyworld.world import WorldError


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m agra_jax.toyworld", description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True, help="dataset root (created; must be empty unless --overwrite)")
    p.add_argument("--episodes", type=int, required=True, help="number of successful demonstrations")
    p.add_argument("--split", default="id", choices=SPLITS)
    p.add_argument("--seed", type=int, default=0, help="scene seed (use another one for evaluation)")
    p.add_argument("--height", type=int, default=64)
    p.add_argument("--width", type=int, default=96)
    p.add_argument("--fps", type=int, default=10)
    p.add_argument("--horizon", type=int, default=DEFAULT_HORIZON)
    p.add_argument("--expert-noise", type=float, default=0.1, help="std of the expert's direction jitter")
    p.add_argument("--crf", type=int, default=0, help="libx264 CRF (0 = lossless in YUV)")
    p.add_argument("--pix-fmt", default="yuv444p", help="yuv444p keeps colours of small objects; yuv420p is smaller")
    p.add_argument("--overwrite", action="store_true")
    a = p.parse_args(argv)
    try:
        summary = write_dataset(
            a.out,
            a.episodes,
            a.split,
            a.seed,
            a.height,
            a.width,
            a.fps,
            a.horizon,
            a.expert_noise,
            a.crf,
            a.pix_fmt,
            a.overwrite,
        )
    except WorldError as err:  # an impossible scene request (split, sizes): bad input
        cli.refuse(str(err))
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    cli.main(main)
