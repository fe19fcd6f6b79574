"""CPU demo on the embedded toy world (no downloads): generates a LeRobot v2.1 toy-world dataset into
the workdir, trains a tiny WAM with AGRA (segmentation target by default), checkpoints, then
evaluates closed loop per split and writes rollout PNGs.

    python -m agra_jax.train --config=configs/demo.py --workdir=/tmp/agra_demo
    python -m agra_jax.train --config=configs/demo.py:variant=wam --workdir=/tmp/agra_demo_wam
Args after ``:``: ``variant`` (paper variant), ``target`` (segmentation | dinov2: random-init tiny DINOv2).
The video DiT starts from the shipped toy-world pretraining (``init.video_dit``, the ``toy`` preset's widths);
with another ``model.preset`` pass ``--config.init.video_dit= --config.init.allow_random=True`` to start it random.
"""

from agra_jax.config.base import base_config, parse_arg
from agra_jax.demo import MICRO_COSMOS, MICRO_VAE


def get_config(arg: str | None = None):
    args = parse_arg(arg, {"variant": "paper variant", "target": "segmentation | dinov2"})
    c = base_config()
    c.name = "demo"
    c.model.preset = "toy"
    c.model.variant = args.get("variant", "agra_l8")
    c.model.video_dtype = "float32"  # CPU: fp32 is faster than emulated bf16
    c.model.head_dtype = "float32"
    # XLA:CPU: recomputing all but the attention outputs beats stacking every residual of the layer scans
    # (demo step at batch 8: 243 -> 195 ms)
    c.model.video_remat = "save_attn"
    c.model.head_remat = "save_attn"
    c.model.attention_impl = "xla"
    c.model.action_horizon = 16
    c.model.max_state_dim = 4
    c.model.max_action_dim = 3
    c.model.num_embodiments = 2
    c.model.lambda_agra = 0.1
    # 4 (tau, eps) draws per sample share one video pass; with action_lr 3e-3 the head learns ~3x faster per step
    # (goal oracle from entity tokens at 600 x 8: 17.5 % -> 45-52.5 % ID success; demo action loss 0.72 -> 0.58)
    c.model.action_noise_repeats = 4
    c.vae.preset = "micro"
    c.init.vae = MICRO_VAE  # fitted to toy-world clips (agra_jax.demo.fit_vae), as a real run starts from Wan's
    # pretrained on toy-world video (agra_jax.demo.pretrain_video), as a real run starts from Cosmos-Predict2.5
    c.init.video_dit = MICRO_COSMOS
    c.vae.dtype = "float32"
    c.target.kind = args.get("target", "segmentation")
    c.init.allow_random = c.target.kind == "dinov2"  # its tiny DINOv2 target is random by design (no weights)
    c.target.size = "tiny"
    c.target.image_size = 64
    c.target.dtype = "float32"
    c.text.kind = "hashed"
    c.text.max_tokens = 12
    c.text.dim = 48  # the tiny video DiT's text_in_dim
    c.data.sources = [{"name": "toyworld", "format": "lerobot", "path": "{workdir}/data/toyworld_id"}]
    c.data.num_frames = 5
    c.data.frame_stride = 4  # the 4 future frames span the 16-step action chunk (the paper's pairing rule)
    c.data.action_horizon = 16
    c.data.image_size = (64, 96)
    c.data.stats_path = "{workdir}/stats.json"
    c.data.num_workers = 0
    c.train.stage = "joint"
    c.train.num_steps = 600
    c.train.batch_size = 8
    c.train.log_every = 20
    c.train.checkpoint_every = 100
    c.train.keep_period = 0
    c.optim.video_lr = 1e-3
    c.optim.action_lr = 3e-3
    c.optim.weight_decay_video = 0.0
    c.optim.weight_decay_action = 0.0
    c.mesh.fsdp = 1
    c.toyworld = dict(
        enabled=True,
        train_split="id",
        episodes=200,
        data_seed=0,
        eval_splits=("id", "semantic", "instance", "attribute"),
        eval_episodes=20,
        eval_seed=1000,
        execute_steps=8,
    )
    c.lock()
    return c
