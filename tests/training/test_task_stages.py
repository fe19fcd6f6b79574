"""What the training task differentiates per stage: with the video DiT frozen (``head_finetune``,
``freeze_backbone``) only the action loss is formed, from the condition frames alone; with the head frozen
(``video_only``) the action loss is not formed at all."""

from __future__ import annotations

import jax
import numpy as np

from agra_jax.models import vae as vae_lib
from agra_jax.models.wam import compute_loss
from agra_jax.training import mesh as mesh_lib
from tests.helpers import build_demo_task, demo_config, fast_jit, filled_like, random_params_like, rel_err


def test_head_only_stage_encodes_the_condition_frames_only(tmp_path):
    cfg = demo_config(stage="head_finetune")
    task = build_demo_task(cfg, str(tmp_path))
    assert task.loss_cfg.pass_taps().keys() == {"action_cond"} and task.target is None
    assert task.cfg.agra and task.cfg.lambda_video > 0  # the parameters (checkpoint layout) are unchanged
    params = random_params_like(mesh_lib.unbox(jax.eval_shape(task.init_params, jax.random.PRNGKey(0))))
    assert "agra_projector" in params
    frozen = mesh_lib.unbox(task.init_frozen())
    batch = next(task.data_iterator(3, 0, 1))
    assert "target_classes" not in batch
    rng = jax.random.PRNGKey(1)
    loss, metrics = fast_jit(task.loss_fn, params, frozen, batch, rng)(params, frozen, batch, rng)
    assert set(metrics) == {"loss_action", "loss"}

    # The same loss from the latents of every frame: the future latents are never read.
    inputs = fast_jit(task.model_inputs, frozen, batch)(frozen, batch)
    assert np.all(np.asarray(inputs["latents"][:, 1:]) == 0)
    pixels = np.asarray(batch["video"], np.float32) / 127.5 - 1.0
    vae = vae_lib.WanVAE(task.vae_cfg)
    vae_vars = {"params": frozen["vae"]}
    encode = fast_jit(lambda v, x: vae.apply(v, x, method="encode"), vae_vars, pixels)
    full = vae_lib.normalize(encode(vae_vars, pixels))
    assert rel_err(inputs["latents"][:, :1], full[:, :1]) <= 1e-5  # the causal VAE's first latent frame
    inputs["latents"] = full
    ref, _ = fast_jit(lambda p, x, r: compute_loss(task.loss_cfg, p, x, r), params, inputs, rng)(params, inputs, rng)
    assert rel_err(loss, ref) <= 1e-5

    joint = build_demo_task(demo_config(stage="joint"), str(tmp_path))
    assert joint.loss_cfg is joint.cfg and joint.loss_cfg.pass_taps().keys() == {"video", "action_cond"}


def test_earlier_stage_checkpoint_wins_over_the_base_video_weights(tmp_path, monkeypatch):
    """Stage 3 keeps stage 1's command line (``init.video_dit`` = base weights) and adds ``init.checkpoint``:
    every group the checkpoint holds, the video DiT included, comes from it (the base weights used to overwrite
    the video DiT), and base weights the checkpoint supersedes are not read."""
    import dataclasses

    from agra_jax.training import frozen
    from agra_jax.training.frozen import load_initial_params

    cfg = demo_config(stage="head_finetune")
    assert cfg.init.video_dit  # the demo's pretrained video DiT
    cfg.init.checkpoint = str(tmp_path / "stage2" / "600")
    task = build_demo_task(cfg, str(tmp_path))
    shapes = mesh_lib.unbox(jax.eval_shape(task.init_params, jax.random.PRNGKey(0)))  # no init compiled
    params, stage2 = filled_like(shapes, 0.0), filled_like(shapes, 0.5)  # this run's own init, the checkpoint
    monkeypatch.setattr(frozen, "restore_params", lambda path: (stage2, {}, {}))

    @dataclasses.dataclass
    class State:
        params: dict
        ema_params: dict | None = None

        def replace(self, **kw):
            return dataclasses.replace(self, **kw)

    reads = []
    real_load = frozen.load_checked
    monkeypatch.setattr(frozen, "load_checked", lambda *a, **k: reads.append(a) or real_load(*a, **k))
    loaded = load_initial_params(task, State(params)).params
    assert reads == []  # the checkpoint holds the video DiT: init.video_dit is not read
    assert loaded.keys() == params.keys() and "video_dit" in loaded
    for path, leaf in jax.tree_util.tree_leaves_with_path(loaded):
        assert np.all(np.asarray(leaf) == 0.5), path
    stage2.pop("video_dit")  # a checkpoint without the video DiT: the base weights fill it
    base = load_initial_params(task, State(params)).params["video_dit"]
    assert [a[1] for a in reads] == [cfg.init.video_dit]
    assert not all(np.all(np.asarray(x) == 0.5) for x in jax.tree_util.tree_leaves(base))


def test_video_only_stage_never_runs_the_frozen_head(tmp_path):
    """``video_only`` with ``train.video_only_agra`` (the toy world's grounding pretraining): the loss is the video
    flow loss + AGRA, its projector learning with the video DiT; the frozen random head is not run, so it cannot
    steer the video DiT. (Without the switch stage 1 is L_vid alone: ``tests/training/test_stage_losses.py``.)"""
    cfg = demo_config(stage="video_only")
    cfg.train.video_only_agra = True
    task = build_demo_task(cfg, str(tmp_path))
    assert task.loss_cfg.lambda_action == 0 and task.cfg.lambda_action > 0  # the checkpoint layout is unchanged
    agra_layer = task.cfg.agra_layers[0]
    assert task.loss_cfg.pass_taps() == {"video": (), "action_cond": (agra_layer,)}  # AGRA aligns the sigma=1 pass
    params = mesh_lib.unbox(jax.jit(task.init_params)(jax.random.PRNGKey(0)))
    frozen = mesh_lib.unbox(task.init_frozen())
    batch = next(task.data_iterator(3, 0, 1))
    rng = jax.random.PRNGKey(1)
    loss_fn = jax.jit(task.loss_fn)
    loss, metrics = loss_fn(params, frozen, batch, rng)
    assert set(metrics) == {"loss_video", "loss_agra", "loss"}
    expected = task.cfg.lambda_video * metrics["loss_video"] + task.cfg.lambda_agra * metrics["loss_agra"]
    assert rel_err(loss, expected) <= 1e-6
    other_head = {k: jax.tree_util.tree_map(lambda x: x + 1.0, params[k]) for k in ("bridge", "action_dit")}
    assert float(loss_fn({**params, **other_head}, frozen, batch, rng)[0]) == float(loss)

    cfg.train.video_only_agra = False  # the paper's stage 1: L_vid alone, one pass
    assert build_demo_task(cfg, str(tmp_path)).loss_cfg.pass_taps() == {"video": ()}
