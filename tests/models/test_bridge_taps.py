"""Bridge tap lists and both readings of ``Proj_j`` (one shared projection, or one per tap): the lists reaching
the model, the block-to-tap map, PyTorch parity of the per-tap bridge, the policy key map strict both ways for
both readings, and their parameter counts at the real widths (``jax.eval_shape``)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from agra_jax.convert.keymaps import KeyMapError, torch_to_flax
from agra_jax.convert.policy_keymap import bridge_rules, params_to_torch, torch_to_params
from agra_jax.models import bridge as bridge_lib
from agra_jax.models import projector as projector_lib
from agra_jax.models import wam
from agra_jax.models.wam_config import BridgeConfig, variant, wam_config
from tests.helpers import rel_err
from tests.torch_helpers import randomize_, to_numpy

B, T, H, W, L = 2, 2, 6, 10, 5  # latent grid 6x10 -> 3x5 tokens per frame
SWEEP = variant("agra_l8", "tiny", agra_layers=(1, 3))  # tiny: 8 video layers, 4 action blocks


def _sweep(taps, shared):
    return SWEEP.replace(bridge=SWEEP.bridge.replace(taps=taps, shared=shared))


def _count(tree) -> int:
    return sum(int(np.prod(x.shape)) for x in jax.tree_util.tree_leaves(tree))


def _batch(cfg):
    g = np.random.default_rng(0)
    a = cfg.action
    return {
        "latents": g.standard_normal((B, T, H, W, cfg.video.latent_channels)).astype(np.float32),
        "text": g.standard_normal((B, L, cfg.video.text_in_dim)).astype(np.float32),
        "agra_target": g.standard_normal((B, T, H // 2, W // 2, cfg.target_dim)).astype(np.float32),
        "state": np.zeros((B, a.max_state_dim), np.float32),
        "state_mask": np.ones((B, a.max_state_dim), np.float32),
        "actions": np.zeros((B, a.action_horizon, a.max_action_dim), np.float32),
        "action_mask": np.ones((B, a.action_horizon, a.max_action_dim), np.float32),
        "embodiment_id": np.zeros((B,), np.int32),
    }


def test_block_to_tap_map():
    real = wam_config("real")
    assert real.bridge_layers == (0, 4, 8, 12, 15, 19, 23, 27)  # Eq. l_j, one tap per block
    for taps, layers in [
        ((5,), (5,) * 8),
        ((1, 5), (1,) * 4 + (5,) * 4),
        ((2, 9, 14, 20), (2, 2, 9, 9, 14, 14, 20, 20)),
    ]:
        cfg = real.replace(bridge=real.bridge.replace(taps=taps))
        assert cfg.bridge_sources == taps and cfg.bridge_layers == layers


@pytest.mark.parametrize("taps,shared", [((1, 5), False), ((1, 5), True), ((6,), True), (None, False)])
def test_tap_and_layer_lists_reach_the_model(monkeypatch, taps, shared):
    """The video DiT is asked for exactly the listed layers, the bridge gets one row per tap, the projector one
    per AGRA layer -- in the loss and in the sampler (traced, not compiled)."""
    cfg = _sweep(taps, shared)
    seen = {}

    def spy(cls, key):
        real_apply = cls.apply

        def apply(self, variables, *args, **kwargs):
            seen.setdefault(key, []).append(kwargs.get("taps", args[0].shape if args else None))
            return real_apply(self, variables, *args, **kwargs)

        monkeypatch.setattr(cls, "apply", apply)

    spy(wam.VideoDiT, "video")
    spy(bridge_lib.Bridge, "bridge")
    spy(projector_lib.AGRAProjector, "projector")
    params = wam.abstract_params(cfg)
    sources = cfg.bridge_sources
    assert (_count(params["bridge"]) > _count(wam.abstract_params(_sweep(taps, True))["bridge"])) == (
        not shared and len(sources) > 1
    )  # one Proj_j per tap holds S projections
    batch = _batch(cfg)
    seen.clear()
    jax.eval_shape(lambda p: wam.compute_loss(cfg, p, batch, jax.random.PRNGKey(0)), params)
    assert seen["video"] == [tuple(sorted({1, 3, *sources}))]  # both passes in one call: their union
    assert [s[0] for s in seen["bridge"]] == [len(sources)]
    assert [s[0] for s in seen["projector"]] == [2]
    seen.clear()
    noise = dict(action_noise=batch["actions"], video_noise=batch["latents"][:, 1:])
    jax.eval_shape(lambda p: wam.sample_actions(cfg, p, batch["latents"][:, :1], batch["text"], batch["state"],
                                                batch["embodiment_id"], **noise), params)  # fmt: skip
    assert seen["video"] == [tuple(sorted(set(sources)))] and "projector" not in seen


@pytest.mark.parametrize("taps,blocks", [((1, 4, 6), 6), ((2, 3, 7, 9, 11), 5)])
def test_per_tap_bridge_parity(taps, blocks):
    """One ``Proj_j`` per tap against ``agra_jax.torch_ref.bridge.Bridge``: random weights, fp32, widths and token
    counts neither square nor powers of two; 3 taps over 6 blocks exercises the block-to-tap repeat."""
    torch = pytest.importorskip("torch")
    pytest.importorskip("diffusers")
    from agra_jax.torch_ref.bridge import Bridge as TorchBridge

    cfg = BridgeConfig(width=30, num_layers=3, num_heads=5, head_dim=6, taps=taps, shared=False)
    model = TorchBridge(cfg, blocks).eval()
    randomize_(model, seed=7)
    x = np.random.default_rng(3).standard_normal((len(taps), 3, 13, 30)).astype(np.float32)
    module = bridge_lib.Bridge(cfg, blocks)
    shapes = jax.eval_shape(lambda: module.init(jax.random.PRNGKey(0), x))["params"]
    shapes = jax.tree_util.tree_map(lambda v: getattr(v, "value", v), shapes, is_leaf=lambda v: hasattr(v, "value"))
    state = {"bridge." + k: to_numpy(v) for k, v in model.state_dict().items()}
    assert any(k.startswith(f"bridge.projs.{len(taps) - 1}.") for k in state)
    assert not any(k.startswith("bridge.proj.") for k in state)
    params = torch_to_flax(state, bridge_rules(shared=False), {"bridge": shapes})["bridge"]
    assert params["proj"]["norm"]["scale"].shape == (len(taps), 30)
    ours = np.asarray(jax.jit(module.apply)({"params": params}, jnp.asarray(x)))
    with torch.no_grad():
        ref = to_numpy(model(torch.from_numpy(x)))
    err = rel_err(ours, ref)
    print(f"\nper-tap bridge parity, taps {taps} over {blocks} blocks: rel err {err:.2e}")
    assert ours.shape == (blocks, 3, 13, 30) and err <= 1e-5
    for j in range(blocks):  # block j holds tap j S // N's projection, and the taps' projections differ
        np.testing.assert_array_equal(ours[j], ours[(j * len(taps) // blocks) * blocks // len(taps)])
    assert rel_err(ours[0], ours[-1]) > 1e-2


@pytest.mark.parametrize("shared", [True, False])
def test_policy_keymap_of_both_readings_is_strict_both_ways(shared):
    pytest.importorskip("torch")
    pytest.importorskip("diffusers")
    from agra_jax.torch_ref.wam import WorldActionModel

    cfg = _sweep((1, 5), shared)
    model = WorldActionModel(cfg)
    randomize_(model, seed=2)
    state = {k: to_numpy(v) for k, v in model.state_dict().items()}
    bridge_keys = {k for k in state if k.startswith("bridge.")}
    assert all(k.startswith("bridge.proj." if shared else ("bridge.projs.0.", "bridge.projs.1.")) for k in bridge_keys)
    params = torch_to_params(state, cfg)
    back = params_to_torch(params, cfg)
    assert set(back) == set(state) and all(np.array_equal(back[k], state[k]) for k in state)
    other = _sweep((1, 5), not shared)  # the other reading's parameters do not load into this one
    with pytest.raises(KeyMapError):
        torch_to_params(state, other)
    missing = dict(state)
    missing.pop(sorted(bridge_keys)[0])
    with pytest.raises(KeyMapError, match="not filled|missing"):
        torch_to_params(missing, cfg)
    extra = dict(state, **{"bridge.projs.2.norm.weight": np.ones(cfg.bridge.width, np.float32)})
    with pytest.raises(KeyMapError, match="unexpected|does not match"):  # per tap: a third Proj_j's shapes
        torch_to_params(extra, cfg)


def test_parameter_counts_of_both_readings_at_real_widths():
    """Real widths (``jax.eval_shape``): shared ``Proj`` 201.4M (head 563.8M, the paper's "500 M" action head);
    one ``Proj_j`` per tap 8x the projection: 1.611B (head 1.974B)."""
    real = wam_config("real")
    counts = {}
    for shared in (True, False):
        p = wam.abstract_params(real.replace(bridge=real.bridge.replace(shared=shared)))
        counts[shared] = (_count(p["bridge"]), _count(p["bridge"]) + _count(p["action_dit"]))
    print(f"\nbridge / head parameters, shared: {counts[True]}, per tap: {counts[False]}")
    assert counts[True] == (201_437_184, 563_832_832)
    assert counts[False] == (8 * 201_437_184, 1_973_893_120)
