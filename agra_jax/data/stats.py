"""``python -m agra_jax.data.stats``: per-source normalisation statistics of states and actions -> JSON.

    python -m agra_jax.data.stats --config=configs/sim.py --out=WORKDIR/stats.json
    python -m agra_jax.data.stats --format=lerobot --path=DATASET [--name=NAME] [--state_keys=a,b] --out=stats.json

With ``--config`` the training config's ``data`` block (``--config.data.x=...`` overrides work) is used and
``--out`` defaults to its ``data.stats_path``. Stats are computed on the vectors the sources emit (after
modality.json slicing / the EgoDex 48-D transform), over every frame of every (good) episode.
"""

from __future__ import annotations

import logging
import os

import numpy as np
from absl import flags

from agra_jax import cli
from agra_jax.config.errors import ConfigError, MissingPathError
from agra_jax.config.loader import define_config
from agra_jax.data.normalize import compute_stats, save_stats
from agra_jax.data.pipeline import open_mixture

log = logging.getLogger(__name__)


def mixture_stats(data_config) -> dict[str, dict]:
    """``{source name: {"state": {stat: [D]}, "action": {...}, "num_frames": N}}``."""
    mix = open_mixture(data_config, require_stats=False)
    out = {}
    for src, positions in zip(mix.sources, mix.positions, strict=True):
        lows = [src.low_dim(p) for p in positions]
        state = np.concatenate([low.state for low in lows])
        action = np.concatenate([low.action for low in lows])
        out[src.name] = {"state": compute_stats(state), "action": compute_stats(action), "num_frames": len(action)}
        log.info("stats for %s: %d episodes, %d frames", src.name, len(positions), len(action))
    return out


def main(argv) -> None:
    f = flags.FLAGS
    if f.config is not None:
        cfg = f.config
        data = cfg.data if "data" in cfg else cfg
        out = f.out or data.get("stats_path", "")
    else:
        if not f.path:
            raise ConfigError("give --config=... (its data.sources) or --format=FORMAT --path=DATASET")
        if f.format != "rlds" and not os.path.isdir(f.path):
            raise MissingPathError(f"--path={f.path}: no such dataset directory (the {f.format} dataset's root)")
        source = {"name": f.name or "source", "format": f.format, "path": f.path}
        for key in ("state_keys", "action_keys"):
            if getattr(f, key):
                source[key] = getattr(f, key).split(",")
        if f.video_key:
            source["video_key"] = f.video_key
        data, out = {"sources": [source]}, f.out
    if not out:
        raise ConfigError("--out (or data.stats_path in the config) is required")
    save_stats(out, mixture_stats(data))
    print(f"wrote {out}")


def _define_flags() -> None:
    define_config(help_string="training config file (uses its data block)")
    flags.DEFINE_string("out", "", "output JSON (default: data.stats_path)")
    flags.DEFINE_string("format", "lerobot", "source format without --config: lerobot | rlds | egodex")
    flags.DEFINE_string("path", "", "dataset path without --config")
    flags.DEFINE_string("name", "", "source name (the key in the stats file)")
    flags.DEFINE_string("state_keys", "", "comma-separated state keys")
    flags.DEFINE_string("action_keys", "", "comma-separated action keys")
    flags.DEFINE_string("video_key", "", "video key")


if __name__ == "__main__":
    logging.basicConfig(level=logging.INFO)
    _define_flags()
    cli.absl_main(main)
