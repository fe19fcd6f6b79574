"""World action model: every paper variant runs loss + grad, the variants' structural promises
(no AGRA parameters, frozen backbone, single-tap bridge, which pass feeds what) and overfitting one
fixed tiny batch with a jitted Adam step."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from agra_jax.config.errors import ConfigError
from agra_jax.models.bridge import Bridge
from agra_jax.models.wam import abstract_params, compute_loss, draw_noise
from agra_jax.models.wam_config import VARIANTS, variant, wam_config
from tests.helpers import fast_jit, random_params_like

# Tests compile many small graphs with ``fast_jit``: LLVM's expensive passes dominate and buy nothing at this size.
B, T, H, W = 2, 3, 6, 10


def random_params(cfg, seed=0):
    """Random parameters with the model's exact tree (from ``jax.eval_shape`` of the init)."""
    return random_params_like(abstract_params(cfg), seed)


def make_batch(cfg, seed=0):
    g = np.random.default_rng(seed)
    k = cfg.action.action_horizon
    return {
        "latents": g.standard_normal((B, T, H, W, 16)).astype(np.float32),
        "text": g.standard_normal((B, 7, cfg.video.text_in_dim)).astype(np.float32),
        "agra_target": g.standard_normal((B, T, H // 2, W // 2, cfg.target_dim)).astype(np.float32),
        "state": g.standard_normal((B, 5)).astype(np.float32),
        "state_mask": np.ones((B, 5), np.float32),
        "actions": g.uniform(-1, 1, (B, k, 4)).astype(np.float32),
        "action_mask": np.ones((B, k, 4), np.float32),
        "embodiment_id": np.array([1, 2], np.int32),
    }


def _norm(tree) -> float:
    return float(sum(jnp.sum(jnp.square(x)) for x in jax.tree_util.tree_leaves(tree)) ** 0.5)


OPT = optax.adam(3e-3)
_STEPS: dict = {}  # one compiled train step per distinct config (agra_l8 == agra_action_cond_pass)


def train_step(cfg, params, batch, noise):
    """Jitted ``(params, opt_state, batch, noise) -> (params, opt_state, metrics, grads)``, cached per cfg."""
    if cfg not in _STEPS:

        def step(p, state, b, n):
            (_, m), grads = jax.value_and_grad(
                lambda q: compute_loss(cfg, q, b, jax.random.PRNGKey(1), n), has_aux=True
            )(p)
            updates, state = OPT.update(grads, state, p)
            return optax.apply_updates(p, updates), state, m, grads

        _STEPS[cfg] = fast_jit(step, params, OPT.init(params), batch, noise)
    return _STEPS[cfg]


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(VARIANTS))
def test_variant_loss_and_grad(name):
    cfg = variant(name, "tiny")
    params = random_params(cfg)
    assert ("agra_projector" in params) == cfg.agra
    batch = make_batch(cfg)
    noise = draw_noise(cfg, jax.random.PRNGKey(0), batch)
    _, _, metrics, grads = train_step(cfg, params, batch, noise)(params, OPT.init(params), batch, noise)
    total = metrics["loss"]
    assert set(grads) == set(params)
    assert ("loss_agra" in metrics) == cfg.agra
    expected = cfg.lambda_video * metrics["loss_video"] + cfg.lambda_action * metrics["loss_action"]
    if cfg.agra:
        expected = expected + cfg.lambda_agra * metrics["loss_agra"]
    np.testing.assert_allclose(total, expected, rtol=1e-6)
    assert all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree_util.tree_leaves(grads))
    for group in ("bridge", "action_dit") + (("agra_projector",) if cfg.agra else ()):
        assert _norm(grads[group]) > 0, group
    if cfg.freeze_backbone:
        assert all(not bool(jnp.any(x)) for x in jax.tree_util.tree_leaves(grads["video_dit"]))
    else:
        assert _norm(grads["video_dit"]) > 0


def test_variant_switches():
    assert variant("agra_l8") == variant("agra_action_cond_pass")
    assert variant("agra_l8").agra_layers == (8,) and variant("agra_l15").agra_layers == (15,)
    assert variant("agra_l4_8_12").agra_layers == (4, 8, 12)
    assert variant("agra_siglip_l8").target_encoder == "siglip" and variant("agra_siglip_l8").target_dim == 1152
    assert wam_config("real").bridge_layers == (0, 4, 8, 12, 15, 19, 23, 27)
    assert not variant("wam").agra and not variant("freeze_backbone").agra
    assert variant("freeze_backbone").freeze_backbone
    # which pass feeds the head and which one is aligned
    assert variant("agra_l8").pass_taps() == {"video": (), "action_cond": (0, 4, 8, 12, 15, 19, 23, 27)}
    assert variant("agra_video_pass").pass_taps() == {"video": (8,), "action_cond": (0, 4, 8, 12, 15, 19, 23, 27)}
    assert variant("shared_denoising_pass").pass_taps() == {"video": (0, 4, 8, 12, 15, 19, 23, 27)}
    assert variant("agra_bridge_l8").pass_taps() == {"video": (), "action_cond": (8,)}
    assert variant("agra_bridge_l8").bridge_layers == (8,) * 8
    # the tiny preset maps the paper's layers onto its 8-layer video DiT
    assert variant("agra_l4_8_12", "tiny").agra_layers == (1, 2, 3)
    # a video-only step: no video loss weight and nothing else needs the denoising pass
    assert variant("wam", lambda_video=0.0).pass_taps() == {"action_cond": (0, 4, 8, 12, 15, 19, 23, 27)}


def test_bridge_l8_feeds_one_tap_to_every_block():
    cfg = variant("agra_bridge_l8", "tiny")
    bridge = Bridge(cfg.bridge, cfg.action.num_blocks)
    params = random_params(cfg)["bridge"]
    x = jnp.asarray(np.random.default_rng(0).standard_normal((1, B, 15, cfg.bridge.width)), jnp.float32)
    g = bridge.apply({"params": params}, x)
    assert g.shape == (cfg.action.num_blocks, B, 15, cfg.bridge.width)
    assert all(bool(jnp.array_equal(g[0], g[j])) for j in range(1, cfg.action.num_blocks))
    assert params["proj"]["norm"]["scale"].shape == (cfg.bridge.width,)  # one Proj, not one per block
    with pytest.raises(ValueError, match="1 taps"):
        bridge.apply({"params": params}, jnp.concatenate([x, x]))


def test_config_errors_name_the_field():
    tiny = wam_config("tiny")
    with pytest.raises(ConfigError, match=r"bridge\.width"):
        tiny.replace(bridge=tiny.bridge.replace(width=24, head_dim=12))
    with pytest.raises(ConfigError, match="agra_layers"):
        tiny.replace(agra_layers=(9,))
    with pytest.raises(ConfigError, match="WAMConfig.agra"):
        tiny.replace(freeze_backbone=True)
    with pytest.raises(ConfigError, match=r"bridge\.taps"):
        tiny.replace(bridge=tiny.bridge.replace(taps=(0, 1, 2)))  # 3 taps cannot feed 4 blocks
    with pytest.raises(ConfigError, match="head_pass"):
        tiny.replace(head_pass="both")
    with pytest.raises(ConfigError, match="unknown"):
        variant("agra_l9")
    with pytest.raises(ConfigError, match="no field"):
        tiny.replace(lambda_act=2.0)
    with pytest.raises(ConfigError, match="action_noise_repeats"):
        tiny.replace(action_noise_repeats=0)
    assert type(tiny).from_dict(tiny.to_dict()) == tiny


def test_missing_agra_target_and_oversized_dims_fail_clearly():
    cfg = wam_config("tiny")
    params = random_params(cfg)
    batch = make_batch(cfg)
    with pytest.raises(ValueError, match="agra_target"):
        jax.eval_shape(
            lambda p: compute_loss(
                cfg, p, {k: v for k, v in batch.items() if k != "agra_target"}, jax.random.PRNGKey(0)
            ),
            params,
        )
    batch["actions"] = np.zeros((B, cfg.action.action_horizon, 9), np.float32)
    with pytest.raises(ValueError, match="batch\\['actions'\\]"):
        jax.eval_shape(lambda p: compute_loss(cfg, p, batch, jax.random.PRNGKey(0)), params)


def test_overfits_one_fixed_batch():
    """Fixed batch and fixed noise: the jitted Adam step drives the total loss down by >= 90 %."""
    cfg = variant("agra_l8", "tiny")
    params = random_params(cfg, seed=1)
    batch = make_batch(cfg, seed=1)
    noise = draw_noise(cfg, jax.random.PRNGKey(0), batch)
    step = train_step(cfg, params, batch, noise)  # the compiled step the agra_l8 variant test also uses
    state = OPT.init(params)
    history = []
    for _ in range(80):
        params, state, metrics, _ = step(params, state, batch, noise)
        history.append({k: float(v) for k, v in metrics.items()})
    first, last = history[0], history[-1]
    print(f"overfit: loss {first['loss']:.4f} -> {last['loss']:.4f}")
    assert last["loss"] <= 0.1 * first["loss"]
    assert last["loss_action"] <= 0.1 * first["loss_action"]
    assert last["loss_video"] <= 0.1 * first["loss_video"]
    assert last["loss_agra"] < first["loss_agra"] - 0.5


@pytest.mark.parametrize("preset", ["real", "sim"])
def test_full_size_loss_and_sampler_trace(preset):
    """The paper-size model traces end to end (abstract shapes only, nothing allocated): 17 frames at
    192x336 -> 5 latent frames of 24x42, Cosmos-Reason1 text [512, 100352], DINOv2-L targets."""
    cfg = wam_config(preset)
    params = abstract_params(cfg)
    k = cfg.action.action_horizon
    sds = jax.ShapeDtypeStruct
    batch = {
        "latents": sds((1, 5, 24, 42, 16), jnp.float32),
        "text": sds((1, 512, cfg.video.text_in_dim), jnp.bfloat16),
        "agra_target": sds((1, 5, 12, 21, cfg.target_dim), jnp.float32),
        "state": sds((1, 29), jnp.float32),
        "state_mask": sds((1, 29), jnp.float32),
        "actions": sds((1, k, 29), jnp.float32),
        "action_mask": sds((1, k, 29), jnp.float32),
        "embodiment_id": sds((1,), jnp.int32),
    }
    total, metrics = jax.eval_shape(lambda p, b: compute_loss(cfg, p, b, jax.random.PRNGKey(0)), params, batch)
    assert total.shape == () and set(metrics) == {"loss", "loss_video", "loss_action", "loss_agra"}
    from agra_jax.models.wam import sample_actions

    actions = jax.eval_shape(
        lambda p, o, t, s, e: sample_actions(
            cfg, p, o, t, s, e, action_noise=jnp.zeros((1, k, 32)), video_noise=jnp.zeros((1, 4, 24, 42, 16))
        ),
        params,
        sds((1, 1, 24, 42, 16), jnp.float32),
        batch["text"],
        batch["state"],
        batch["embodiment_id"],
    )
    assert actions.shape == (1, k, cfg.action.max_action_dim)


def test_action_noise_repeats_average_independent_draws():
    """``action_noise_repeats = R``: the action loss is the mean of R single-draw losses, draw r of sample
    i at row ``r * B + i``; the video and AGRA terms are those of one draw."""
    r = 3
    cfg = variant("agra_l8", "tiny").replace(action_noise_repeats=r)
    one = cfg.replace(action_noise_repeats=1)
    params, batch = random_params(cfg), make_batch(cfg)
    noise = draw_noise(cfg, jax.random.PRNGKey(1), batch)
    assert noise["action_tau"].shape == (r * B,) and noise["action_eps"].shape[0] == r * B
    loss = fast_jit(lambda p, n: compute_loss(cfg, p, batch, jax.random.PRNGKey(0), n)[1], params, noise)
    single = fast_jit(
        lambda p, n: compute_loss(one, p, batch, jax.random.PRNGKey(0), n)[1], params, noise_slice(noise, 0)
    )
    per_draw = [single(params, noise_slice(noise, j))["loss_action"] for j in range(r)]
    got = loss(params, noise)
    np.testing.assert_allclose(got["loss_action"], np.mean(per_draw), rtol=1e-5)
    assert np.std(per_draw) > 1e-3  # the draws differ, so the mean is not trivially any one of them
    first = single(params, noise_slice(noise, 0))
    for key in ("loss_video", "loss_agra"):
        np.testing.assert_allclose(got[key], first[key], rtol=1e-6)


def noise_slice(noise, j):
    return {k: (v[j * B : (j + 1) * B] if k in ("action_tau", "action_eps") else v) for k, v in noise.items()}


def test_data_parallel_loss_keeps_each_sample_on_its_device():
    """Both video passes run as one interleaved batch: on a batch sharded over 2 devices the loss and its
    gradient need no all-to-all or permute (concatenating the passes along the batch axis needed 11 + 10
    per step, and XLA:CPU's in-process collectives deadlocked on one)."""
    from jax.sharding import NamedSharding, PartitionSpec

    cfg = variant("agra_l8", "tiny")
    assert set(cfg.pass_taps()) == {"video", "action_cond"}
    mesh = jax.make_mesh((2,), ("data",), axis_types=(jax.sharding.AxisType.Auto,), devices=jax.devices()[:2])
    params, batch = random_params(cfg), make_batch(cfg)
    noise = draw_noise(cfg, jax.random.PRNGKey(0), batch)
    rows, replicated = NamedSharding(mesh, PartitionSpec("data")), NamedSharding(mesh, PartitionSpec())

    def grad(p, b, n):
        return jax.grad(lambda q: compute_loss(cfg, q, b, jax.random.PRNGKey(1), n)[0])(p)

    shardings = (jax.tree.map(lambda _: replicated, params), jax.tree.map(lambda _: rows, batch))
    shardings += (jax.tree.map(lambda _: rows, noise),)
    hlo = fast_jit(grad, params, batch, noise, in_shardings=shardings).as_text()
    assert " all-reduce(" in hlo  # the gradient is summed over the devices: the program is partitioned
    assert " all-to-all(" not in hlo and " collective-permute(" not in hlo
