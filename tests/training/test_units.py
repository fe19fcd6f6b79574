"""Training building blocks: optimizer groups, non-finite guard, checkpoints across meshes, FLOPs."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest

from agra_jax.training.optim import make_optimizer, param_labels, trainable_groups
from agra_jax.training.step import TrainState, init_train_state, make_train_step


def _optim_cfg(**kw):
    base = dict(
        video_lr=1e-2,
        action_lr=1e-1,
        warmup_fraction=0.05,
        final_lr_fraction=0.0,
        weight_decay_video=0.0,
        weight_decay_action=0.0,
        b1=0.9,
        b2=0.999,
        eps=1e-8,
        clip_norm=1.0,
    )
    base.update(kw)
    return ml_collections.ConfigDict(base)


def _params():
    g = np.random.default_rng(0)
    return {
        "video_dit": {"w": jnp.asarray(g.standard_normal((3, 4)), jnp.float32)},
        "action_dit": {"w": jnp.asarray(g.standard_normal((4, 2)), jnp.float32)},
        "bridge": {"b": jnp.zeros((2,), jnp.float32)},
    }


def _loss(params, frozen, batch, rng):
    h = batch["x"] @ params["video_dit"]["w"] @ params["action_dit"]["w"] + params["bridge"]["b"]
    loss = jnp.mean((h - batch["y"]) ** 2)
    return loss, {"loss_action": loss}


def _batch(seed=1, nan=False):
    g = np.random.default_rng(seed)
    x = g.standard_normal((5, 3)).astype(np.float32)
    if nan:
        x[0, 0] = np.nan
    return {"x": jnp.asarray(x), "y": jnp.asarray(g.standard_normal((5, 2)), jnp.float32)}


def test_stage_groups():
    assert trainable_groups("video_only") == {"video": True, "action": False}
    assert trainable_groups("joint") == {"video": True, "action": True}
    assert trainable_groups("joint", freeze_backbone=True) == {"video": False, "action": True}
    assert trainable_groups("head_finetune") == {"video": False, "action": True}
    with pytest.raises(ValueError, match="train.stage"):
        trainable_groups("pretrain")


def test_agra_projector_learns_with_whichever_group_trains():
    """The AGRA projector is part of the head's optimiser group, and of the video DiT's in ``video_only`` (where
    AGRA is part of the video loss: a frozen random projector would be aligned to instead)."""
    params = {**_params(), "agra_projector": {"w": jnp.zeros((2, 2), jnp.float32)}}
    expected = {"video_only": "video", "joint": "action", "head_finetune": "action"}
    for stage, label in expected.items():
        labels = param_labels(params, stage)
        assert labels["agra_projector"]["w"] == label, stage
        assert labels["video_dit"]["w"] == ("frozen" if stage == "head_finetune" else "video")
        assert labels["action_dit"]["w"] == ("frozen" if stage == "video_only" else "action")


def test_frozen_group_has_no_state_and_never_moves():
    params = _params()
    labels = param_labels(params, "head_finetune")
    tx, schedules = make_optimizer(_optim_cfg(), 100, labels)
    state = init_train_state(params, tx, jax.random.PRNGKey(0), ema=False)
    state_leaves = jax.tree_util.tree_leaves(state.opt_state)
    n_trainable = sum(x.size for k in ("action_dit", "bridge") for x in jax.tree_util.tree_leaves(params[k]))
    # Adam: mu and nu for trainable params only (+ scalar counts)
    assert sum(x.size for x in state_leaves if x.ndim > 0) == 2 * n_trainable
    step = jax.jit(make_train_step(_loss, tx, labels, schedules))
    for i in range(5):
        state, metrics = step(state, None, _batch(i))
    np.testing.assert_array_equal(state.params["video_dit"]["w"], params["video_dit"]["w"])
    assert not np.allclose(state.params["action_dit"]["w"], params["action_dit"]["w"])
    assert "lr_action" in metrics and "lr_video" not in metrics


@jax.custom_vjp
def _nan_gradient(w):
    return w


_nan_gradient.defvjp(lambda w: (w, None), lambda _, g: (jnp.full_like(g, jnp.nan),))


def test_frozen_group_is_not_differentiated():
    """``head_finetune`` must not run the video DiT's backward pass: a video-DiT gradient that would be
    NaN (and make the guard skip the update) is never computed, so the head still trains."""

    def loss(params, frozen, batch, rng):
        video = {"video_dit": {"w": _nan_gradient(params["video_dit"]["w"])}}
        return _loss({**params, **video}, frozen, batch, rng)

    params = _params()
    labels = param_labels(params, "head_finetune")
    tx, schedules = make_optimizer(_optim_cfg(), 100, labels)
    state = init_train_state(params, tx, jax.random.PRNGKey(0), ema=False)
    step = jax.jit(make_train_step(loss, tx, labels, schedules))
    for i in range(3):  # the warm-up starts at lr 0
        state, metrics = step(state, None, _batch(i))
        assert int(metrics["update_skipped"]) == 0
    assert not np.allclose(state.params["action_dit"]["w"], params["action_dit"]["w"])
    assert "grad_norm_action" in metrics and "grad_norm_frozen" not in metrics
    joint = param_labels(params, "joint")
    tx, schedules = make_optimizer(_optim_cfg(), 100, joint)
    state = init_train_state(params, tx, jax.random.PRNGKey(0), ema=False)
    _, metrics = jax.jit(make_train_step(loss, tx, joint, schedules))(state, None, _batch(1))
    assert int(metrics["update_skipped"]) == 1  # the same loss, differentiated in the video DiT


def test_nonfinite_guard_skips_exactly_one_update():
    params = _params()
    labels = param_labels(params, "joint")
    tx, schedules = make_optimizer(_optim_cfg(), 100, labels)
    state = init_train_state(params, tx, jax.random.PRNGKey(0), ema=True)
    step = jax.jit(make_train_step(_loss, tx, labels, schedules, ema_decay=0.9))
    state, _ = step(state, None, _batch(1))
    before = state
    state, metrics = step(state, None, _batch(2, nan=True))
    assert int(metrics["update_skipped"]) == 1
    assert int(state.nonfinite_streak) == 1 and int(state.nonfinite_total) == 1
    for a, b in zip(
        jax.tree_util.tree_leaves((state.params, state.opt_state, state.ema_params)),
        jax.tree_util.tree_leaves((before.params, before.opt_state, before.ema_params)),
        strict=True,
    ):
        np.testing.assert_array_equal(a, b)
    assert int(state.step) == int(before.step) + 1
    state, metrics = step(state, None, _batch(3))
    assert int(metrics["update_skipped"]) == 0 and int(state.nonfinite_streak) == 0
    assert int(state.nonfinite_total) == 1


class _NaNAfterTask:
    """A minimal task for :func:`agra_jax.training.loop.train` whose batches turn NaN from ``nan_from`` on."""

    freeze_backbone = False
    stats: dict = {}

    def __init__(self, nan_from: int):
        self.nan_from = nan_from

    def init_params(self, rng):
        return _params()

    def init_frozen(self):
        return {}

    def load_initial_params(self, state):
        return state

    def loss_fn(self, params, frozen, batch, rng):
        return _loss(params, frozen, batch, rng)

    def data_iterator(self, local_batch, process_index, process_count):
        i = 0
        while True:
            b = _batch(i, nan=i >= self.nan_from)
            yield {k: np.repeat(np.asarray(v)[:1], local_batch, 0) for k, v in b.items()}
            i += 1

    def flops_per_step(self, global_batch):
        return 0.0


def test_loop_aborts_on_consecutive_nonfinite_steps_between_log_steps(tmp_path):
    from agra_jax.config.base import base_config
    from agra_jax.training.loop import NonFiniteAbort, train

    config = base_config()
    config.train.update(
        num_steps=50, batch_size=8, log_every=100, checkpoint_every=100, max_nonfinite=3, loggers=""
    )
    config.train.compilation_cache = ""
    config.optim.update(video_lr=1e-2, action_lr=1e-2, weight_decay_video=0.0, weight_decay_action=0.0)
    # Steps 1-4 are finite, 5, 6, 7 are not: the streak reaches 3 at step 7, long before a log step.
    with pytest.raises(NonFiniteAbort, match="3 consecutive non-finite steps at step 7"):
        train(config, str(tmp_path), _NaNAfterTask(nan_from=4))
    assert not (tmp_path / "checkpoints" / "50").exists()


def test_checkpoint_restores_onto_another_mesh(tmp_path):
    from jax.sharding import NamedSharding, PartitionSpec

    from agra_jax.training.checkpoints import Checkpointer, restore_params
    from agra_jax.training.mesh import make_mesh

    params = {"video_dit": {"w": jnp.arange(64.0).reshape(8, 8)}}
    labels = param_labels(params, "video_only")
    tx, _ = make_optimizer(_optim_cfg(), 10, labels)
    mesh_a = make_mesh((2, 4, 1, 1))
    sh_a = NamedSharding(mesh_a, PartitionSpec("fsdp", None))
    state = init_train_state(jax.device_put(params, sh_a), tx, jax.random.PRNGKey(3), ema=False)
    ckpt = Checkpointer(str(tmp_path / "checkpoints"), keep_last=2)
    ckpt.save(7, state, params=state.params, config={"train": {"seed": 1}}, stats={"action": {"mean": [0.5]}})
    ckpt.wait()
    mesh_b = make_mesh((1, 8, 1, 1))
    sh_b = NamedSharding(mesh_b, PartitionSpec(None, "fsdp"))
    abstract = jax.tree_util.tree_map(
        lambda x: jax.ShapeDtypeStruct(
            x.shape, x.dtype, sharding=sh_b if x.ndim == 2 else NamedSharding(mesh_b, PartitionSpec())
        ),
        state,
    )
    restored, config = Checkpointer(str(tmp_path / "checkpoints")).restore(None, abstract)
    assert isinstance(restored, TrainState)
    assert restored.params["video_dit"]["w"].sharding.spec == PartitionSpec(None, "fsdp")
    np.testing.assert_array_equal(restored.params["video_dit"]["w"], params["video_dit"]["w"])
    assert config == {"train": {"seed": 1}}
    p, c, s = restore_params(str(tmp_path / "checkpoints" / "7"))
    np.testing.assert_array_equal(p["video_dit"]["w"], params["video_dit"]["w"])
    assert s == {"action": {"mean": [0.5]}}


@pytest.mark.slow
def test_video_dit_flops_match_xla_cost_analysis():
    from agra_jax.models.video_dit import init_video_dit
    from agra_jax.models.video_dit_config import video_dit_config
    from agra_jax.training.flops import video_dit_forward
    from agra_jax.training.mesh import unbox

    # XLA counts a scanned loop body once, so compare on one layer.
    cfg = video_dit_config("tiny", num_heads=4, head_dim=24, num_layers=1)
    model, variables = init_video_dit(cfg, jax.random.PRNGKey(0))
    variables = unbox(variables)
    args = (jnp.zeros((1, 3, 12, 20, 16)), jnp.zeros((1,)), jnp.zeros((1, 7, cfg.text_in_dim)))
    xla = jax.jit(model.apply).lower(variables, *args).compile().cost_analysis()
    xla = xla[0] if isinstance(xla, list) else xla
    analytic = video_dit_forward(cfg, (3, 12, 20), 7)
    assert 0.85 < analytic / xla["flops"] < 1.15, (analytic, xla["flops"])


def test_indivisible_dims_are_replicated_not_split():
    from jax.sharding import NamedSharding, PartitionSpec

    from agra_jax.training.mesh import fit_to_shapes, make_mesh

    mesh = make_mesh((2, 4, 1, 1))
    tree = {"a": jax.ShapeDtypeStruct((26, 8), jnp.float32), "b": jax.ShapeDtypeStruct((8, 6), jnp.float32)}
    sh = {k: NamedSharding(mesh, PartitionSpec("fsdp", None)) for k in tree}
    fitted = fit_to_shapes(tree, sh)
    assert fitted["a"].spec == PartitionSpec(None, None)  # 26 % 4 != 0 -> replicated
    assert fitted["b"].spec == PartitionSpec("fsdp", None)


def test_first_save_of_replicated_small_arrays_compiles_nothing(tmp_path):
    """Orbax's replica-parallel save compiled one slicing program per small replicated array (25 s on
    the first save of the tiny model on 8 devices); small arrays are now written whole by one replica,
    large ones still split. Both round-trip."""
    from jax._src import monitoring
    from jax.sharding import NamedSharding, PartitionSpec

    from agra_jax.training.checkpoints import REPLICA_PARALLEL_MIN_SLICE_BYTES, Checkpointer
    from agra_jax.training.mesh import make_mesh

    replicated = NamedSharding(make_mesh((8, 1, 1, 1)), PartitionSpec())
    tree = {f"w{i}": jax.device_put(jnp.full((3 + i, 5), float(i)), replicated) for i in range(40)}
    big = (REPLICA_PARALLEL_MIN_SLICE_BYTES * 8) // 4  # float32 elements: a 1 MiB slice per replica
    tree["big"] = jax.device_put(jnp.arange(big, dtype=jnp.float32).reshape(-1, 256), replicated)
    compiles = []

    def listener(event, duration, **kw):
        if event == "/jax/core/compile/backend_compile_duration":
            compiles.append(duration)

    ckpt = Checkpointer(str(tmp_path / "checkpoints"), async_save=False)
    monitoring.register_event_duration_secs_listener(listener)
    try:
        ckpt.save(1, tree, params={"w0": tree["w0"]}, config={}, stats={})
        ckpt.wait()
    finally:
        monitoring.unregister_event_duration_listener(listener)
    # only the big array's 8 replica slices compile (the 40 small ones added 40 more before)
    assert len(compiles) <= 8, f"{len(compiles)} programs compiled during the first save"
    abstract = jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=replicated), tree)
    restored, _ = Checkpointer(str(tmp_path / "checkpoints")).restore(1, abstract)
    for k in tree:
        np.testing.assert_array_equal(restored[k], tree[k])


def test_checkpoint_config_from_before_a_field_existed_still_loads():
    """A checkpoint's config saved before ``model.video_scan_unroll`` / ``model.action_noise_repeats`` existed
    (the policy and the exporter failed with AttributeError) loads with those fields at their defaults."""
    from agra_jax.config.saved import saved_config
    from agra_jax.config.typed import wam_config_from
    from tests.helpers import demo_config

    old = json.loads(demo_config().to_json_best_effort())
    del old["model"]["video_scan_unroll"], old["model"]["action_noise_repeats"]
    old["model"]["lambda_agra"] = 0.25  # a saved value wins over the default
    config = saved_config(old)
    assert config.model.video_scan_unroll == 1 and config.model.action_noise_repeats == 1
    assert config.model.lambda_agra == 0.25 and config.toyworld.enabled  # sections base_config lacks are kept
    cfg = wam_config_from(config)
    assert cfg.lambda_agra == 0.25 and cfg.video.scan_unroll == 1
