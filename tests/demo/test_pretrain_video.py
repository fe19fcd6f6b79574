"""The toy world's pretrained video DiT (the demo's ``init.video_dit``): the shipped asset loads through the same
path as Cosmos weights and through diffusers, and it predicts held-out toy-world futures far better than a random
initialisation and better with the right instruction than with another clip's; the pretraining command only names
fields the demo config has."""

from __future__ import annotations

import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from agra_jax.data.hashed_text import hashed_text_table
from agra_jax.demo import MICRO_COSMOS, MICRO_VAE, pretrain_video
from agra_jax.demo.pretrain_video import train_command
from agra_jax.models import flow, losses
from agra_jax.models import vae as vae_lib
from agra_jax.models.video_dit import VideoDiT
from agra_jax.models.wam import condition_mask, frame_sigma, init_wam
from agra_jax.models.wam_config import wam_config
from agra_jax.toyworld.env import ToyWorldEnv
from agra_jax.toyworld.expert import expert_episode
from agra_jax.training.frozen import vae_params
from agra_jax.training.weights import check_architecture, load_weights
from tests.helpers import config_file, vae_init_config, xla_flags

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
SIGMAS = (0.3, 0.6, 0.9)


def _demo_config():
    return config_file("demo", "variant=wam")


def _held_out_clips(config, clips: int = 8):
    """Normalised latents ``[N, 2, h, w, C]`` of expert windows (5 frames, the demo's stride) from evaluation
    scenes and their instructions' text rows."""
    d = config.data
    env = ToyWorldEnv("id", seed=1000, height=d.image_size[0], width=d.image_size[1])
    videos, texts = [], []
    for ep in range(clips):
        observations, _, _ = expert_episode(env, ep, noise=0.1, seed=1000)
        frames = np.stack([o["image"] for o in observations])
        idx = np.minimum(np.arange(d.num_frames) * d.frame_stride, len(frames) - 1)
        videos.append(frames[idx])
        texts.append(observations[0]["instruction"])
    vae_cfg = vae_lib.vae_config("micro", dtype="float32", param_dtype="float32")
    vae = vae_lib.WanVAE(vae_cfg)
    latents = vae_lib.normalize(
        jax.jit(lambda p, x: vae.apply({"params": p}, x, method="encode"))(
            vae_params(vae_init_config(MICRO_VAE), vae_cfg), vae_lib.pixels_to_unit(jnp.asarray(np.stack(videos)))
        )
    )
    return latents, jnp.asarray(hashed_text_table(texts, config.text.max_tokens, config.text.dim))


def test_shipped_micro_cosmos_predicts_toy_world_video():
    with open(os.path.join(MICRO_COSMOS, "pretrain.json")) as fh:
        record = json.load(fh)
    assert record["steps"] > 0 and record["data_seed"] != 0  # never the demo's training data (seed 0)
    config = _demo_config()
    wam = wam_config("toy")
    cfg, pretrained = load_weights("cosmos", MICRO_COSMOS, "init.video_dit")  # what init.video_dit does
    random = init_wam(wam, jax.random.PRNGKey(0))[1]["video_dit"]
    check_architecture("init.video_dit", MICRO_COSMOS, cfg, pretrained, wam.video, random)
    assert jax.tree_util.tree_structure(random) == jax.tree_util.tree_structure(pretrained)

    x0, text = _held_out_clips(config)
    b, t = x0.shape[:2]
    cond = condition_mask(wam, b, t)
    eps = jax.random.normal(jax.random.PRNGKey(1), x0.shape)
    video = VideoDiT(wam.video)

    @jax.jit
    def loss(params, text):
        total = 0.0
        for s in SIGMAS:
            sigma = jnp.full((b,), s)
            x_t = jnp.where(cond.astype(bool)[:, :, None, None, None], x0, flow.interpolate(x0, eps, sigma))
            velocity = video.apply({"params": params}, x_t, frame_sigma(wam, sigma, cond), text, condition_mask=cond)
            total += losses.video_flow_loss(velocity, x0, eps, cond)
        return total / len(SIGMAS)

    ours, theirs = float(loss(pretrained, text)), float(loss(random, text))
    assert ours < 0.5 * theirs, (ours, theirs)

    # It reads the instruction (the grounded pretraining): in the head's sigma = 1 pass, another clip's instruction
    # moves the condition frame's hidden states at the grounded layer (paper layer 8 -> 2) by ~30 % (the asset
    # pretrained without grounding: 3.9 %).
    layer = wam.agra_layers[0]  # (2,) in the toy preset
    x_c = jnp.where(cond.astype(bool)[:, :, None, None, None], x0, eps)
    ones = frame_sigma(wam, jnp.ones((b,)), cond)
    tapped = jax.jit(lambda p, tx: video.apply({"params": p}, x_c, ones, tx, condition_mask=cond, taps=(layer,))[1])
    h, h_other = tapped(pretrained, text)[layer][:, 0], tapped(pretrained, jnp.roll(text, 1, axis=0))[layer][:, 0]
    assert float(jnp.linalg.norm(h_other - h) / jnp.linalg.norm(h)) > 0.15


def test_shipped_micro_cosmos_loads_in_diffusers():
    diffusers = pytest.importorskip("diffusers")
    model, info = diffusers.CosmosTransformer3DModel.from_pretrained(MICRO_COSMOS, output_loading_info=True)
    assert not any(info[k] for k in ("missing_keys", "unexpected_keys", "mismatched_keys")), info
    ours = load_weights("cosmos", MICRO_COSMOS, "init.video_dit")[1]
    assert sum(p.numel() for p in model.parameters()) == sum(x.size for x in jax.tree_util.tree_leaves(ours))


def test_pretrain_command_sets_demo_config_fields():
    """Every ``--config.a.b=value`` of the pretraining command names a field of ``configs/demo.py``."""
    config = _demo_config()
    command = train_command("configs/demo.py", "/tmp/w", steps=3, episodes=2, data_seed=7, seed=0)
    overrides = [a[len("--config.") :].split("=", 1) for a in command if a.startswith("--config.")]
    assert {k for k, _ in overrides} >= {"train.stage", "init.video_dit", "toyworld.data_seed"}
    flags = dict(overrides)
    # the text-grounding term: AGRA at the paper's layer 8 on the instruction-dependent segmentation target
    assert command[3].endswith(":variant=agra_l8") and float(flags["target.instructed_weight"]) > 0
    assert flags["target.kind"] == "segmentation" and float(flags["model.lambda_agra"]) > 0
    assert flags["train.video_only_agra"] == "True"  # stage 1 trains L_vid alone unless switched
    plain = train_command("configs/demo.py", "/tmp/w", steps=3, episodes=2, data_seed=7, seed=0, grounding=0.0)
    assert plain[3].endswith(":variant=wam") and not any("instructed_weight" in a for a in plain)
    for key, _ in overrides:
        node = config
        for part in key.split("."):
            assert part in node, f"{key}: configs/demo.py has no field {part!r}"
            node = node[part]
    assert config.init.video_dit == MICRO_COSMOS  # the demo starts from the shipped asset


@pytest.mark.slow  # two subprocesses: a 2-step video_only run (compile) and the export
def test_pretrain_writes_a_video_dit_the_demo_loads(tmp_path, monkeypatch):
    """The tool end to end at 2 steps: train (video_only), export, provenance; the result loads as
    ``init.video_dit`` with the demo's architecture."""
    monkeypatch.setenv("XLA_FLAGS", xla_flags(1))  # the subprocesses run on one CPU device, not the suite's 8
    cache = os.path.abspath(os.environ.get("AGRA_TEST_XLA_CACHE", str(tmp_path / "xla")))
    out = str(tmp_path / "micro_cosmos")
    extra = ["--config.train.fast_compile=True", "--config.train.batch_size=2", "--config.train.loggers="]
    extra.append(f"--config.train.compilation_cache={cache}")
    kwargs = dict(steps=2, episodes=2, data_seed=7, seed=0, workdir=str(tmp_path / "run"), extra=extra)
    assert pretrain_video.pretrain(out, config=os.path.join(ROOT, "configs", "demo.py"), **kwargs) == out
    with open(os.path.join(out, "pretrain.json")) as fh:
        record = json.load(fh)
    assert record["steps"] == 2 and record["data_seed"] == 7 and record["loss_video"][-1][0] == 2
    assert "--config.train.stage=video_only" in record["command"]
    cfg, params = load_weights("cosmos", out, "init.video_dit")
    shipped = load_weights("cosmos", MICRO_COSMOS, "init.video_dit")[1]
    check_architecture("init.video_dit", out, cfg, params, wam_config("toy").video, shipped)
    assert jax.tree_util.tree_structure(params) == jax.tree_util.tree_structure(shipped)
