"""Whole-model parity: the JAX world action model against the PyTorch reference (diffusers Cosmos +
diffusers-block bridge / action DiT / projector) with converted weights and identical noise: every
loss term, the gradients of every parameter group, the sampler, and the key map both ways."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from agra_jax.compile_cache import FAST_COMPILE as FAST
from agra_jax.convert.keymaps import KeyMapError
from agra_jax.convert.policy_keymap import params_to_torch, torch_to_params
from agra_jax.models.wam import compute_loss, draw_noise, sample_actions
from agra_jax.models.wam_config import VARIANTS, variant
from tests.helpers import rel_err
from tests.torch_helpers import randomize_, to_numpy, torchvision_resize_shim

torch = pytest.importorskip("torch")
pytest.importorskip("diffusers")

B, T, H, W, L, DS, DA = 2, 3, 6, 10, 7, 5, 4  # non-square latent grid, padded state / action dims


@pytest.fixture(scope="module", autouse=True)
def _shim():
    from diffusers.models.transformers import transformer_cosmos

    transformer_cosmos.transforms = torchvision_resize_shim()


def _torch_model(cfg, seed=0):
    from agra_jax.torch_ref import WorldActionModel

    torch.manual_seed(seed)
    model = WorldActionModel(cfg)
    randomize_(model, seed=seed)
    return model


def _batch(cfg, seed=0):
    g = np.random.default_rng(seed)
    k = cfg.action.action_horizon
    mask = np.ones((B, k, DA), np.float32)
    mask[1, :, 3] = 0.0  # second embodiment has 3 real action dims
    state_mask = np.ones((B, DS), np.float32)
    state_mask[1, 4] = 0.0
    return {
        "latents": g.standard_normal((B, T, H, W, 16)).astype(np.float32),
        "text": g.standard_normal((B, L, cfg.video.text_in_dim)).astype(np.float32),
        "agra_target": g.standard_normal((B, T, H // 2, W // 2, cfg.target_dim)).astype(np.float32),
        "state": g.standard_normal((B, DS)).astype(np.float32),
        "state_mask": state_mask,
        "actions": g.uniform(-1, 1, (B, k, DA)).astype(np.float32),
        "action_mask": mask,
        "embodiment_id": np.array([2, 0], np.int32),
    }


def _torch_batch(batch):
    out = {k: torch.from_numpy(np.array(v)) for k, v in batch.items()}
    out["embodiment_id"] = out["embodiment_id"].long()
    return out


def _group_rel_err(ours: dict, ref: dict) -> float:
    a = np.concatenate([np.asarray(x, np.float64).ravel() for x in jax.tree_util.tree_leaves(ours)])
    b = np.concatenate([np.asarray(x, np.float64).ravel() for x in jax.tree_util.tree_leaves(ref)])
    return rel_err(a, b)


# Per-tap bridge and three aligned layers (one projector each) on the denoising pass: the widest
# coverage of the key map and of both video passes in one compile.
PARITY_CFG = variant("agra_l4_8_12", "tiny", aligned_pass="video").replace(
    bridge=variant("agra_l4_8_12", "tiny").bridge.replace(shared=False)
)


@pytest.mark.parametrize("repeats", [1, 2])
def test_loss_and_gradient_parity(repeats):
    cfg = PARITY_CFG.replace(action_noise_repeats=repeats)  # 2: two action-noise draws per sample
    model = _torch_model(cfg, seed=1)
    params = jax.tree_util.tree_map(jnp.asarray, torch_to_params(model.state_dict(), cfg))
    assert set(params) == {"video_dit", "bridge", "action_dit", "agra_projector"}
    batch = _batch(cfg)
    noise = {k: np.array(v) for k, v in draw_noise(cfg, jax.random.PRNGKey(3), batch).items()}
    noise["text_keep"] = np.array([1.0, 0.0], np.float32)  # exercise the text dropout path

    grad_fn = jax.value_and_grad(lambda p: compute_loss(cfg, p, batch, jax.random.PRNGKey(0), noise), has_aux=True)
    (total, metrics), grads = jax.jit(grad_fn).lower(params).compile(FAST)(params)

    ref_total, ref_metrics = model.compute_loss(_torch_batch(batch), {k: torch.from_numpy(v) for k, v in noise.items()})
    ref_total.backward()
    ref_grads = torch_to_params({k: p.grad for k, p in model.named_parameters()}, cfg, source="torch grads")

    errors = {"loss": rel_err(total, to_numpy(ref_total))}
    errors.update(
        {t: rel_err(metrics[t], to_numpy(ref_metrics[t])) for t in ("loss_video", "loss_action", "loss_agra")}
    )
    grad_errors = {group: _group_rel_err(grads[group], ref_grads[group]) for group in params}
    print(f"\nloss rel err {errors}\ngrad rel err {grad_errors}")
    assert max(errors.values()) <= 1e-5, errors
    assert max(grad_errors.values()) <= 1e-4, grad_errors
    for group in params:
        assert _group_rel_err(grads[group], jax.tree_util.tree_map(np.zeros_like, ref_grads[group])) > 0


def test_sampler_parity():
    cfg = variant("agra_l8", "tiny")
    model = _torch_model(cfg, seed=2).eval()
    params = jax.tree_util.tree_map(jnp.asarray, torch_to_params(model.state_dict(), cfg))
    batch = _batch(cfg, seed=1)
    g = np.random.default_rng(5)
    action_noise = g.standard_normal((B, cfg.action.action_horizon, cfg.action.max_action_dim)).astype(np.float32)
    video_noise = g.standard_normal((B, T - 1, H, W, 16)).astype(np.float32)
    args = (batch["latents"][:, :1], batch["text"], batch["state"], batch["embodiment_id"])

    def sample(p):
        return sample_actions(
            cfg, p, *args, action_noise=action_noise, video_noise=video_noise, state_mask=batch["state_mask"]
        )

    ours = jax.jit(sample).lower(params).compile(FAST)(params)
    tb = _torch_batch(batch)
    ref = model.sample_actions(
        tb["latents"][:, :1],
        tb["text"],
        tb["state"],
        tb["embodiment_id"],
        action_noise=torch.from_numpy(action_noise),
        video_noise=torch.from_numpy(video_noise),
        state_mask=tb["state_mask"],
    )
    assert ours.shape == (B, cfg.action.action_horizon, cfg.action.max_action_dim)
    err = rel_err(ours, to_numpy(ref))
    print(f"\nsampler rel err {err:.2e}")
    assert err <= 1e-5
    assert rel_err(ours, action_noise) > 1e-2  # the 4 Euler steps moved the noise


@pytest.mark.parametrize("name", sorted(VARIANTS))
def test_keymap_round_trip(name):
    cfg = variant(name, "tiny")
    model = _torch_model(cfg)
    state = {k: to_numpy(v) for k, v in model.state_dict().items()}
    params = torch_to_params(state, cfg)
    assert ("agra_projector" in params) == cfg.agra
    back = params_to_torch(params, cfg)
    assert set(back) == set(state)
    assert all(np.array_equal(back[k], state[k]) for k in state)


def test_keymap_is_strict():
    cfg = variant("wam", "tiny")
    state = {k: to_numpy(v) for k, v in _torch_model(cfg).state_dict().items()}
    del state["action_dit.transformer_blocks.2.attn2.to_k.weight"]
    with pytest.raises(KeyMapError, match="cross_kv/to_k"):
        torch_to_params(state, cfg)
    state = {k: to_numpy(v) for k, v in _torch_model(cfg).state_dict().items()}
    state["agra_projector.projectors.0.0.weight"] = np.zeros((3, 48), np.float32)
    with pytest.raises(KeyMapError, match="unexpected"):
        torch_to_params(state, cfg)
