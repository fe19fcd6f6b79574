"""Defaults shared by the training configs in ``configs/`` (ml_collections).

A config file defines ``get_config(arg: str)``; ``arg`` is what follows ``:`` on the command line,
a comma-separated list of ``key=value`` (``variant=agra_l15,stage=head_finetune``). Every field is
locked: a typo in ``--config.a.b=value`` fails before anything compiles.
"""

from __future__ import annotations

import ml_collections
from ml_collections import config_dict

from agra_jax.training.mesh import DEFAULT_RULES


def parse_arg(arg: str | None, allowed: dict[str, str]) -> dict[str, str]:
    """``"variant=wam,stage=joint"`` -> dict; keys must be in ``allowed`` (name -> help)."""
    out = {}
    for item in filter(None, (arg or "").split(",")):
        if "=" not in item:
            raise ValueError(f"config argument {item!r}: expected key=value (keys: {sorted(allowed)})")
        key, value = item.split("=", 1)
        if key not in allowed:
            raise ValueError(f"config argument {key!r} unknown; choose from {sorted(allowed)}")
        out[key] = value
    return out


def base_config() -> ml_collections.ConfigDict:
    c = ml_collections.ConfigDict()
    c.name = "base"

    c.model = ml_collections.ConfigDict()
    c.model.preset = "real"  # agra_jax.models.wam_config presets: real | tiny
    c.model.variant = "agra_l8"  # paper variant (agra_jax.models.wam_config.VARIANTS)
    c.model.lambda_video = 1.0
    c.model.lambda_action = 1.0
    c.model.lambda_agra = 0.01
    c.model.text_dropout = 0.0
    c.model.action_noise_repeats = 1  # (tau, eps) draws per sample in the action loss (1 = paper)
    c.model.video_dtype = "bfloat16"
    c.model.video_remat = "save_attn"
    c.model.video_scan_unroll = 1  # layers per scan iteration (num_layers unrolls fully: small models on CPU)
    c.model.head_dtype = "bfloat16"
    c.model.head_remat = "none"
    c.model.attention_impl = "auto"
    c.model.qk_norm_eps = 1e-6  # NVIDIA original; diffusers uses 1e-5
    c.model.action_horizon = 48
    c.model.max_state_dim = 64
    c.model.max_action_dim = 32
    c.model.num_embodiments = 32
    # sweeps (None: the variant's): video layers aligned by AGRA / tapped by the bridge (this video DiT's indices),
    # one Proj for all taps or one per tap; e.g. --config.model.bridge_taps='(1, 5)' --config.model.bridge_shared=False
    c.model.agra_layers = config_dict.placeholder(tuple)
    c.model.bridge_taps = config_dict.placeholder(tuple)
    c.model.bridge_shared = config_dict.placeholder(bool)

    c.vae = ml_collections.ConfigDict()
    c.vae.preset = "wan2.1"
    c.vae.dtype = "bfloat16"

    c.target = ml_collections.ConfigDict()
    c.target.kind = ""  # "" (the variant's: dinov2 | siglip) | dinov2 | siglip | segmentation (toy world truth)
    c.target.size = ""  # "" (DINOv2 l, SigLIP so400m) | DINOv2 s | b | l | g | SigLIP model name for kind=siglip
    c.target.registers = False
    c.target.source = "official"  # where the weights come from: official | hf (position-embedding resize rule)
    c.target.image_size = 448
    c.target.dtype = "bfloat16"
    # segmentation only: > 0 gives the instructed object and box classes of their own, weighted this much in the
    # class fractions (an instruction-dependent target; the toy world's video pretraining grounds the text with it)
    c.target.instructed_weight = 0.0

    c.text = ml_collections.ConfigDict()
    c.text.kind = "cache"  # cache: embeddings from `python -m agra_jax.data.embed_text`; hashed: word hashing
    c.text.path = ""
    c.text.max_tokens = 512
    c.text.dim = 100352

    c.data = ml_collections.ConfigDict()
    c.data.sources = []
    c.data.num_frames = 17
    c.data.frame_stride = 3
    c.data.action_horizon = 48
    c.data.image_size = (192, 336)
    c.data.stats_path = ""
    c.data.num_workers = 8
    c.data.skip_bad_episodes = False

    c.init = ml_collections.ConfigDict()
    c.init.video_dit = ""  # converted public weights (diffusers dir / .pt / to-jax output)
    c.init.vae = ""
    c.init.target = ""
    c.init.checkpoint = ""  # an earlier stage's checkpoint step dir (params only)

    c.train = ml_collections.ConfigDict()
    c.train.stage = "joint"  # video_only | joint | head_finetune
    c.train.video_only_agra = False  # video_only trains L_vid alone (the paper); True adds the variant's AGRA term
    c.train.num_steps = 60_000
    c.train.batch_size = 256
    c.train.seed = 0
    c.train.log_every = 50
    c.train.checkpoint_every = 1000
    c.train.keep_last = 3
    c.train.keep_period = 10_000
    c.train.async_checkpoint = True
    c.train.ema_decay = 0.0
    c.train.max_nonfinite = 10
    c.train.peak_tflops = 0.0  # 0: from the device kind
    c.train.tensorboard = True
    c.train.fast_compile = False  # XLA optimisation off: faster compiles, slower steps (tests, CPU smoke runs)
    c.train.stop_after = 0  # >0: checkpoint and exit at this step (a time-sliced job); rerun to continue
    c.train.compilation_cache = "~/.cache/agra_jax/xla"  # persistent XLA cache ("" disables)
    c.train.profile_start = -1
    c.train.profile_steps = 5

    c.optim = ml_collections.ConfigDict()
    c.optim.video_lr = 1e-5
    c.optim.action_lr = 1e-4
    c.optim.warmup_fraction = 0.05
    c.optim.final_lr_fraction = 0.0
    c.optim.weight_decay_video = 1e-3
    c.optim.weight_decay_action = 1e-5
    c.optim.b1 = 0.9
    c.optim.b2 = 0.999
    c.optim.eps = 1e-8
    c.optim.clip_norm = 1.0

    c.mesh = ml_collections.ConfigDict()
    c.mesh.data = -1
    c.mesh.fsdp = 1
    c.mesh.tensor = 1
    c.mesh.context = 1
    c.mesh.rules = [list(rule) for rule in DEFAULT_RULES]
    return c


def saved_config(saved: dict) -> ml_collections.ConfigDict:
    """A checkpoint's saved config laid over today's :func:`base_config`: fields added since the
    checkpoint was written (e.g. ``model.video_scan_unroll``) take their defaults instead of failing."""
    merged = base_config().to_dict()

    def merge(into: dict, values: dict) -> None:
        for key, value in values.items():
            if isinstance(value, dict) and isinstance(into.get(key), dict):
                merge(into[key], value)
            else:
                into[key] = value

    merge(merged, saved)
    return ml_collections.ConfigDict(merged)
