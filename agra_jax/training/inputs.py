"""No silent random weights: the pretrained inputs a run needs are given, or it says it starts without them.

A run reads the video DiT from ``init.video_dit`` (unless ``init.checkpoint`` holds it), the frozen VAE from
``init.vae``, the AGRA target encoder from ``init.target`` (when the loss aligns to DINOv2 / SigLIP) and the
instruction embeddings from ``text.path`` (``text.kind="cache"``). :func:`check_inputs` runs while the task
is built, before any model is allocated: an empty one stops the run with one error naming every missing field
and how to produce it, unless ``init.allow_random=True``, which starts those parts random (text hashed) and
logs which.
"""

from __future__ import annotations

import logging

from agra_jax.config.errors import MissingInputError

log = logging.getLogger("agra_jax.train")

HOW = {
    "init.video_dit": "Cosmos-Predict2.5 weights: a diffusers CosmosTransformer3DModel directory, NVIDIA's .pt, or "
    "`python -m agra_jax.convert to-jax --kind=cosmos --src=PATH --out=DIR`",
    "init.vae": "the Wan2.1 VAE: a diffusers AutoencoderKLWan directory, or "
    "`python -m agra_jax.convert to-jax --kind=wan_vae --src=PATH --out=DIR`",
    "init.target": "the AGRA target encoder: a transformers Dinov2Model / SiglipVisionModel directory, or "
    "`python -m agra_jax.convert to-jax --kind=dinov2 --src=PATH --out=DIR`",
    "text.path": "the instruction cache: `python -m agra_jax.data.embed_text --config=<this config> "
    "--model=<Cosmos-Reason1-7B dir> --out=DIR`",
}


def missing_inputs(config, *, target_encoder: bool) -> list[str]:
    """The fields of :data:`HOW` this run reads but that are empty (``target_encoder``: AGRA runs an encoder)."""
    missing = []
    if not config.init.video_dit and not config.init.checkpoint:
        missing.append("init.video_dit")
    if not config.init.vae:
        missing.append("init.vae")
    if target_encoder and not config.init.target:
        missing.append("init.target")
    if config.text.kind == "cache" and not config.text.path:
        missing.append("text.path")
    return missing


def check_inputs(config, *, target_encoder: bool) -> None:
    """Raise :class:`MissingInputError` listing every missing input, or log them under ``init.allow_random``."""
    missing = missing_inputs(config, target_encoder=target_encoder)
    if not missing:
        return
    lines = "\n".join(f"  {field}: {HOW[field]}" for field in missing)
    if config.init.allow_random:
        log.warning(
            "init.allow_random=True: starting without pretrained inputs (random weights, hashed text):\n%s", lines
        )
        return
    raise MissingInputError(
        f"config {config.get('name', '')!r} leaves {len(missing)} input(s) empty; the run would start them random:\n"
        f"{lines}\nset them (--config.<field>=PATH), or pass --config.init.allow_random=True to start random"
    )
