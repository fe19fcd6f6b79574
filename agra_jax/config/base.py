"""The base config every ``configs/*.py`` starts from (ml_collections).

A config file defines ``get_config(arg: str)``; ``arg`` is what follows ``:`` on the command line,
a comma-separated list of ``key=value`` (``variant=agra_l15,stage=head_finetune``). Every field is
locked: a typo in ``--config.a.b=value`` fails before anything compiles. ``config.data`` holds every
field of :class:`agra_jax.data.config.DataConfig` (its defaults, with the paper's window), so each one can
be set from the command line; ``data.sources`` takes a JSON list there (:mod:`agra_jax.config.loader`).
"""

from __future__ import annotations

import dataclasses

import ml_collections
from ml_collections import config_dict

from agra_jax.data.config import DataConfig

# Logical axis -> mesh axis (or tuple of mesh axes), the default of ``mesh.rules`` (agra_jax.training.mesh).
# FSDP shards the model dimension of every matrix; tensor parallelism shards heads / MLP / modulation outputs;
# batch spans data x fsdp.
DEFAULT_RULES: tuple[tuple[str, str | tuple[str, ...] | None], ...] = (
    ("activation_batch", ("data", "fsdp")),
    ("activation_length", "context"),
    ("activation_embed", None),
    ("activation_heads", "tensor"),
    ("layers", None),
    ("embed", "fsdp"),
    ("embed_out", "tensor"),
    ("heads", "tensor"),
    ("head_dim", None),
    ("mlp", "tensor"),
    ("modulation", "tensor"),
    ("adaln", None),
    # the input dims of the text cross-attention K/V and of the adaLN modulation (1.08 GB per chip of the real
    # model's parameters when replicated): split over fsdp, as the other matrices' model dimension
    ("text_kv", "fsdp"),
    ("adaln_in", "fsdp"),
    ("text_in", "fsdp"),
    ("text_embed", None),
    ("patch_in", None),
    ("patch_out", None),
    ("norm", None),
)

# The paper's real-robot window (DataConfig's own defaults are the simulation's).
_DATA_DEFAULTS = dict(num_frames=17, frame_stride=3, action_horizon=48, image_size=(192, 336), num_workers=8)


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


def data_block() -> ml_collections.ConfigDict:
    """Every :class:`DataConfig` field with its default (``_DATA_DEFAULTS`` for the window); ``sources`` a list."""
    block = {}
    for field in dataclasses.fields(DataConfig):
        value = field.default if field.default is not dataclasses.MISSING else []
        block[field.name] = _DATA_DEFAULTS.get(field.name, value)
    return ml_collections.ConfigDict(block)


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
    # the bridge and action DiT keep their matmul outputs and recompute the elementwise rest (GELU, norms): with
    # "none" the bridge's GELU kept ~8 copies of its 8,192-wide MLP and the real joint step needed 110.6 GB per
    # v5p-64 chip; with "dots_no_batch" 60.7 GB (batch 256, libtpu AOT, 2026-12-22, docs/performance.md)
    c.model.head_remat = "dots_no_batch"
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

    c.data = data_block()

    c.init = ml_collections.ConfigDict()
    c.init.video_dit = ""  # converted public weights (diffusers dir / .pt / to-jax output)
    c.init.vae = ""
    c.init.target = ""
    c.init.checkpoint = ""  # an earlier stage's checkpoint step dir (params only)
    # An empty init.video_dit / init.vae / init.target (where the run uses one) or text.path (text.kind=cache)
    # stops the run before any model is built; True starts those parts random instead (logged), text hashed.
    c.init.allow_random = False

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
    # metrics.jsonl always; plus a comma-separated subset of tensorboard, wandb ("" none; wandb: agra_jax[wandb])
    c.train.loggers = "tensorboard"
    c.train.fast_compile = False  # XLA optimisation off: faster compiles, slower steps (tests, CPU smoke runs)
    c.train.stop_after = 0  # >0: checkpoint and exit at this step (a time-sliced job); rerun to continue
    # >0: resume from checkpoint step N, not the newest; newer steps are moved aside as <step>.superseded
    c.train.resume_step = 0
    c.train.compilation_cache = "~/.cache/agra_jax/xla"  # persistent XLA cache ("" disables)
    c.train.profile_start = -1
    c.train.profile_steps = 5
    # A rerun on a workdir whose latest checkpoint has another config (or other input files) stops with the diff;
    # True resumes anyway and logs it (agra_jax.training.resume).
    c.train.allow_config_change = False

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


def miniature(c: ml_collections.ConfigDict, num_steps: int) -> ml_collections.ConfigDict:
    """Shrink a full recipe ``c`` to CPU size in place (``configs/*.py:scale=tiny``): widths (``model.preset=tiny``,
    the ``micro`` VAE, a 2-layer DINOv2 at 64 px, 48-wide text), image size, frame count (5; K keeps the
    recipe's frame stride), batch and step counts. Everything else stays: text cache, ``init.*`` weights, user
    sources and stats, stage, mesh (FSDP over every local device). fp32 compute and fast compiles: CPUs
    emulate bf16."""
    c.model.preset = "tiny"
    c.model.video_dtype = c.model.head_dtype = c.vae.dtype = c.target.dtype = "float32"
    c.model.attention_impl = "xla"
    c.model.max_state_dim = c.model.max_action_dim = 16
    c.vae.preset = "micro"
    c.target.size = "tiny"
    c.target.source = "hf"  # the miniature's DINOv2 is a transformers Dinov2Model directory
    c.target.image_size = 64
    c.text.max_tokens = 64
    c.text.dim = 48  # the tiny video DiT's text input width: Qwen layers x hidden of the text encoder
    c.data.num_frames = 5
    c.data.action_horizon = c.model.action_horizon = (c.data.num_frames - 1) * c.data.frame_stride
    c.data.image_size = (64, 112)
    c.data.num_workers = 0
    c.train.num_steps = c.train.checkpoint_every = num_steps
    c.train.batch_size = 2
    c.train.log_every = 1
    c.train.keep_period = 0
    c.train.fast_compile = True
    c.mesh.data, c.mesh.fsdp = 1, -1
    return c
