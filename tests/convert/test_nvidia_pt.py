"""NVIDIA's Cosmos ``.pt`` layout opens with ``torch.load(weights_only=True)``: ``net.``-prefixed keys,
Transformer-Engine ``_extra_state`` io.BytesIO entries and the ``accum_*`` / ``pos_embedder.*`` buffers of
the release load strictly into the same parameters as the diffusers directory (issue 24, item 8)."""

from __future__ import annotations

import argparse
import collections
import io
import pickle

import jax
import numpy as np
import pytest

torch = pytest.importorskip("torch")
diffusers = pytest.importorskip("diffusers")

from agra_jax.convert import cosmos  # noqa: E402
from agra_jax.convert.keymaps import flax_to_torch  # noqa: E402
from tests.convert.test_export_roundtrip import _cosmos  # noqa: E402
from tests.torch_helpers import randomize_  # noqa: E402


@pytest.fixture(scope="module")
def release(tmp_path_factory):
    """``(diffusers dir, the same weights as NVIDIA's .pt, its flax params)``."""
    d = tmp_path_factory.mktemp("cosmos")
    model, _ = _cosmos()
    randomize_(model.eval(), seed=0)
    model.save_pretrained(d / "diffusers")
    _, variables = cosmos.load(str(d / "diffusers"))
    params = {k: np.asarray(v) for k, v in flax_to_torch(variables["params"], cosmos.rules("nvidia")).items()}
    state = collections.OrderedDict((f"net.{k}", torch.from_numpy(v.copy())) for k, v in params.items())
    for block in range(3):
        for layer in ("self_attn.q_proj", "cross_attn.output_proj", "mlp.layer1"):
            state[f"net.blocks.{block}.{layer}._extra_state"] = io.BytesIO(b"\x00fp8-meta")
    state["net.pos_embedder.seq"] = torch.arange(16.0)
    state["net.pos_embedder.dim_spatial_range"] = torch.arange(4.0)
    state["net.accum_video_sample_counter"] = torch.tensor(12)
    state["net.accum_iteration"] = torch.tensor(3)
    (d / "nvidia").mkdir()
    torch.save(state, d / "nvidia" / "model_ema_bf16.pt")
    return d / "diffusers", d / "nvidia" / "model_ema_bf16.pt", variables["params"]


def test_release_pt_loads_strictly_with_weights_only(release):
    _, pt, params = release
    with pytest.raises(pickle.UnpicklingError, match="BytesIO"):  # what weights_only alone refuses
        torch.load(pt, weights_only=True)
    _, variables = cosmos.load(str(pt))  # no config.json beside it: the architecture is read off the shapes
    ours = dict(jax.tree_util.tree_leaves_with_path(variables["params"]))
    want = dict(jax.tree_util.tree_leaves_with_path(params))
    assert ours.keys() == want.keys()
    for key, value in want.items():
        np.testing.assert_array_equal(np.asarray(ours[key]), np.asarray(value))


def test_unknown_entries_fail(release, tmp_path):
    _, pt, _ = release
    state = torch.load(pt, weights_only=False)  # our own file, written above
    state["net.blocks.0.self_attn.q_proj.lora_A"] = torch.zeros(2, 2)  # a tensor no rule or ignore pattern knows
    torch.save(state, tmp_path / "extra.pt")
    with pytest.raises(ValueError, match=r"unexpected keys: \['blocks.0.self_attn.q_proj.lora_A'\]"):
        cosmos.load(str(tmp_path / "extra.pt"))
    state.pop("net.blocks.0.self_attn.q_proj.lora_A")
    state["net.step"] = 7  # a non-tensor entry that is not TE state
    torch.save(state, tmp_path / "int.pt")
    with pytest.raises(ValueError, match="entry 'net.step' is a int, not a tensor"):
        cosmos.load(str(tmp_path / "int.pt"))
    state.pop("net.step")
    state["net.config"] = argparse.Namespace(lr=1e-4)  # a global outside the allow-list: refused, never built
    torch.save(state, tmp_path / "global.pt")
    with pytest.raises(ValueError, match=r"weights_only=True\) refused it .*Namespace"):
        cosmos.load(str(tmp_path / "global.pt"))
