"""RoboCasa GR1 simulation recipe (appendix): 29-DoF joint-space state/actions, K = 16 actions with
stride-1 video frames, Cosmos and head lr both 1e-4, 80k steps (full data) or 40k (few-shot);
``stage=video_only`` (the pure-video adaptation before them) 5k.

    python -m agra_jax.train --config=configs/sim.py:regime=few_shot --workdir=DIR --config.data.sources=...
``scale=tiny``: the same recipe and switches in miniature (``agra_jax.config.base.miniature``).
"""

from agra_jax.config.base import base_config, miniature, parse_arg

TINY_STEPS = {"full": 4, "few_shot": 2}


def get_config(arg: str | None = None):
    args = parse_arg(
        arg,
        {"variant": "paper variant", "regime": "full | few_shot", "stage": "training stage", "scale": "full | tiny"},
    )
    c = base_config()
    c.name = "sim"
    c.model.variant = args.get("variant", "agra_l8")
    c.model.action_horizon = 16
    c.data.action_horizon = 16
    c.data.frame_stride = 1
    c.optim.video_lr = 1e-4
    c.optim.action_lr = 1e-4
    c.train.stage = args.get("stage", "joint")
    regime = args.get("regime", "full")
    if regime not in ("full", "few_shot"):
        raise ValueError(f"configs/sim.py regime={regime!r}: use full or few_shot")
    c.train.num_steps = 80_000 if regime == "full" else 40_000
    if c.train.stage == "video_only":  # the short pure-video adaptation before the joint stage (~4-5k steps)
        c.train.num_steps = 5_000
    c.mesh.fsdp = 8
    scale = args.get("scale", "full")
    if scale == "tiny":
        miniature(c, TINY_STEPS[regime])
    elif scale != "full":
        raise ValueError(f"configs/sim.py scale={scale!r}: use full or tiny")
    c.lock()
    return c
