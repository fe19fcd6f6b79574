"""The paper's real-robot recipe (appendix): 17 frames at 192x336 (5 latent frames), K = 48 actions
with video frames every 3rd step, batch 256, Cosmos lr 1e-5, head lr 1e-4, cosine with 5 % warm-up,
60k joint steps then a 2k-step head-only fine-tune, AGRA on layer 8 with lambda 0.01, DINOv2-L/14 at 448.

    python -m agra_jax.train --config=configs/real.py:variant=agra_l8 --workdir=DIR \
        --config.data.sources='[{"name": "robot", "format": "lerobot", "path": "/data/robot"}]'
Stages: ``stage=video_only`` (pure video adaptation, ~5k steps), ``stage=joint`` (60k), ``stage=head_finetune`` (2k).
``scale=tiny``: the same recipe and switches in miniature (``agra_jax.config.base.miniature``), seconds per
stage on a CPU.
"""

from agra_jax.config.base import base_config, miniature, parse_arg

STAGE_STEPS = {"video_only": 5_000, "joint": 60_000, "head_finetune": 2_000}
TINY_STAGE_STEPS = {"video_only": 3, "joint": 4, "head_finetune": 2}


def get_config(arg: str | None = None):
    args = parse_arg(
        arg, {"variant": "paper variant", "stage": "video_only | joint | head_finetune", "scale": "full | tiny"}
    )
    c = base_config()
    c.name = "real"
    c.model.variant = args.get("variant", "agra_l8")
    c.train.stage = args.get("stage", "joint")
    if c.train.stage not in STAGE_STEPS:
        raise ValueError(f"configs/real.py stage={c.train.stage!r}: use one of {sorted(STAGE_STEPS)}")
    c.train.num_steps = STAGE_STEPS[c.train.stage]
    c.mesh.fsdp = 8
    scale = args.get("scale", "full")
    if scale == "tiny":
        miniature(c, TINY_STAGE_STEPS[c.train.stage])
    elif scale != "full":
        raise ValueError(f"configs/real.py scale={scale!r}: use full or tiny")
    c.lock()
    return c
