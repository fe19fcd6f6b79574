"""Action DiT, bridge and projector on their own: parity with the PyTorch reference (diffusers
blocks) in configurations the whole-model test does not cover, per-embodiment weights, K/V reuse,
and the full-size parameter counts (JAX via eval_shape, PyTorch on the meta device)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from agra_jax.compile_cache import FAST_COMPILE as FAST
from agra_jax.convert.keymaps import torch_to_flax
from agra_jax.convert.policy_keymap import action_dit_rules, bridge_rules
from agra_jax.models.action_dit import ActionDiT
from agra_jax.models.bridge import Bridge
from agra_jax.models.wam import abstract_params
from agra_jax.models.wam_config import ActionDiTConfig, BridgeConfig, wam_config
from tests.helpers import rel_err
from tests.torch_helpers import randomize_, to_numpy

torch = pytest.importorskip("torch")
pytest.importorskip("diffusers")


# No future tokens, 3 blocks, 3 heads of 10, a horizon shorter than the position table.
CFG = ActionDiTConfig(
    num_blocks=3,
    num_heads=3,
    head_dim=10,
    cross_attention_dim=22,
    timestep_channels=12,
    output_dim=14,
    state_hidden=18,
    decoder_hidden=16,
    max_state_dim=9,
    max_action_dim=7,
    action_horizon=6,
    num_embodiments=4,
    num_future_tokens=0,
    max_seq_len=11,
)


def _abstract(module, *args, method=None):
    shapes = jax.eval_shape(lambda: module.init(jax.random.PRNGKey(0), *args, method=method))
    return jax.tree_util.tree_map(lambda x: getattr(x, "value", x), shapes, is_leaf=lambda x: hasattr(x, "value"))[
        "params"
    ]


def _action_inputs(cfg, seed=0, b=3, k=5, nv=13):
    g = np.random.default_rng(seed)
    return (
        g.standard_normal((cfg.num_blocks, b, nv, cfg.cross_attention_dim)).astype(np.float32),
        g.standard_normal((b, cfg.max_state_dim)).astype(np.float32),
        g.standard_normal((b, k, cfg.max_action_dim)).astype(np.float32),
        np.array([0.001, 0.5004, 1.0], np.float32)[:b],
        np.array([3, 0, 1], np.int32)[:b],
    )


@pytest.fixture(scope="module")
def action_pair():
    from agra_jax.torch_ref import ActionDiT as TorchActionDiT

    model = TorchActionDiT(CFG).eval()
    randomize_(model, seed=4)
    module = ActionDiT(CFG)
    abstract = _abstract(module, *_action_inputs(CFG))
    state = {"action_dit." + k: to_numpy(v) for k, v in model.state_dict().items()}
    params = torch_to_flax(state, action_dit_rules(), {"action_dit": abstract})["action_dit"]
    return model, module, jax.tree_util.tree_map(jnp.asarray, params)


def test_action_dit_parity_without_future_tokens(action_pair):
    model, module, params = action_pair
    inputs = _action_inputs(CFG)
    fwd = jax.jit(lambda p, *a: module.apply({"params": p}, *a)).lower(params, *inputs).compile(FAST)
    ours = fwd(params, *inputs)
    with torch.no_grad():
        ref = model(*(torch.from_numpy(x) for x in inputs[:4]), torch.from_numpy(inputs[4]).long())
    assert ours.shape == (3, 5, CFG.max_action_dim)
    assert rel_err(ours, to_numpy(ref)) <= 1e-5
    # K/V computed once and reused gives the same velocity as the one-shot call
    kv = module.apply({"params": params}, inputs[0], method="guidance_kv")
    again = module.apply({"params": params}, kv, *inputs[1:], method="velocity")
    assert rel_err(again, ours) <= 1e-6


def test_embodiments_use_only_their_own_weights(action_pair):
    _, module, params = action_pair
    inputs = _action_inputs(CFG, seed=1)
    base = module.apply({"params": params}, *inputs)
    # perturb embodiment 2's slices (nobody in the batch uses it): outputs unchanged
    per_embodiment = ("state_encoder", "action_encoder", "action_decoder")

    def poke(path, x):
        return x.at[2].add(1.0) if getattr(path[0], "key", "") in per_embodiment else x

    poked = jax.tree_util.tree_map_with_path(poke, params)
    assert (
        _count(poked) == _count(params)
        and rel_err(poked["action_decoder"]["layer1"]["kernel"], params["action_decoder"]["layer1"]["kernel"]) > 0
    )
    np.testing.assert_array_equal(module.apply({"params": poked}, *inputs), base)
    other = (*inputs[:4], np.array([2, 0, 1], np.int32))
    changed = module.apply({"params": params}, *other)
    assert rel_err(changed[0], base[0]) > 1e-3 and rel_err(changed[1:], base[1:]) < 1e-6
    with pytest.raises(ValueError, match="num_blocks=3"):
        module.apply({"params": params}, inputs[0][:2], *inputs[1:])
    with pytest.raises(ValueError, match="max_action_dim=7"):
        module.apply({"params": params}, inputs[0], inputs[1], inputs[2][..., :4], *inputs[3:])


def test_shared_bridge_parity():
    from agra_jax.torch_ref import Bridge as TorchBridge

    cfg = BridgeConfig(width=30, num_layers=3, num_heads=5, head_dim=6)
    model = TorchBridge(cfg, num_blocks=4).eval()
    randomize_(model, seed=5)
    x = np.random.default_rng(2).standard_normal((4, 2, 11, 30)).astype(np.float32)
    module = Bridge(cfg, 4)
    state = {"bridge." + k: to_numpy(v) for k, v in model.state_dict().items()}
    params = torch_to_flax(state, bridge_rules(shared=True), {"bridge": _abstract(module, x)})["bridge"]
    ours = module.apply({"params": params}, x)
    with torch.no_grad():
        ref = model(torch.from_numpy(x))
    assert rel_err(ours, to_numpy(ref)) <= 1e-5


def _count(tree) -> int:
    return sum(int(np.prod(x.shape)) for x in jax.tree_util.tree_leaves(tree))


def test_full_size_parameter_counts():
    from agra_jax.torch_ref import ActionDiT as TorchActionDiT
    from agra_jax.torch_ref import AGRAProjector
    from agra_jax.torch_ref import Bridge as TorchBridge

    cfg = wam_config("real")
    shapes = abstract_params(cfg)
    counts = {k: _count(v) for k, v in shapes.items()}
    with torch.device("meta"):
        torch_counts = {
            "action_dit": sum(p.numel() for p in TorchActionDiT(cfg.action).parameters()),
            "bridge": sum(p.numel() for p in TorchBridge(cfg.bridge, cfg.action.num_blocks).parameters()),
            "agra_projector": sum(
                p.numel()
                for p in AGRAProjector(1, cfg.video.hidden_size, cfg.projector_dim, cfg.target_dim).parameters()
            ),
        }
    head = counts["action_dit"] + counts["bridge"]
    print(f"\nreal WAM parameters: {counts}; head (bridge + action DiT) = {head / 1e6:.1f}M")
    assert {k: counts[k] for k in torch_counts} == torch_counts
    assert counts["video_dit"] == 2_059_174_912
    assert counts["agra_projector"] == 10_490_880  # REPA table: 2048 -> 768 is 9.97M; here -> 1024
    assert 450e6 < head < 650e6  # the paper quotes ~500M for the head
    blocks = shapes["action_dit"]["blocks"]["block"]
    assert blocks["attn1"]["to_q"]["kernel"].shape == (8, 1024, 1024)
    assert shapes["action_dit"]["cross_kv"]["to_k"]["kernel"].shape == (8, 2048, 1024)
    assert shapes["bridge"]["proj"]["blocks"]["block"]["to_q"]["kernel"].shape == (4, 2048, 2048)


def test_bf16_compute_stays_close_and_differentiable(action_pair):
    _, _, params = action_pair
    inputs = _action_inputs(CFG, seed=3)
    ref = ActionDiT(CFG).apply({"params": params}, *inputs)
    module = ActionDiT(CFG.replace(dtype="bfloat16", remat="full"))

    def loss(p):
        out = module.apply({"params": p}, *inputs)
        return jnp.mean(out.astype(jnp.float32) ** 2), out

    (_, out), grads = jax.jit(jax.value_and_grad(loss, has_aux=True)).lower(params).compile(FAST)(params)
    assert out.dtype == jnp.float32  # the decoder output is returned in fp32
    assert rel_err(out, ref) < 5e-2
    assert all(bool(jnp.all(jnp.isfinite(g))) for g in jax.tree_util.tree_leaves(grads))
