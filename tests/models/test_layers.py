"""Shared layers: ``TokenDense`` is ``nn.Dense`` (same parameters, outputs and gradients) computed as one 2-D
matmul, so that no matmul of its gradient contracts several axes (the form XLA:CPU transposes slowly)."""

from __future__ import annotations

import re

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from agra_jax.models.layers import TokenDense, dense
from tests.helpers import rel_err


def _contractions(text: str) -> list[int]:
    """Number of contracted axes of every ``dot_general`` in StableHLO text."""
    return [len(m.group(1).split(",")) for m in re.finditer(r"contracting_dims = \[([\d, ]+)\]", text)]


def test_token_dense_equals_flax_dense_and_contracts_one_axis():
    x = jnp.asarray(np.random.default_rng(0).standard_normal((3, 7, 5)), jnp.float32)
    ours, flax_dense = TokenDense(11, use_bias=True), nn.Dense(11, use_bias=True)
    params = flax_dense.init(jax.random.PRNGKey(0), x)
    assert jax.tree.map(jnp.shape, ours.init(jax.random.PRNGKey(0), x)) == jax.tree.map(jnp.shape, params)
    assert jax.tree.all(jax.tree.map(jnp.array_equal, ours.init(jax.random.PRNGKey(0), x), params))
    assert rel_err(ours.apply(params, x), flax_dense.apply(params, x)) <= 1e-6

    def loss(module):
        return lambda p, x: jnp.sum(jnp.tanh(module.apply(p, x)) ** 2)

    g_ours, g_flax = (jax.grad(loss(m), argnums=(0, 1))(params, x) for m in (ours, flax_dense))
    for a, b in zip(jax.tree.leaves(g_ours), jax.tree.leaves(g_flax), strict=True):
        assert rel_err(a, b) <= 1e-6
    lowered = {m: jax.jit(jax.grad(loss(m))).lower(params, x).as_text() for m in (ours, flax_dense)}
    assert _contractions(lowered[flax_dense]) and max(_contractions(lowered[flax_dense])) == 2  # the slow form
    assert _contractions(lowered[ours]) and max(_contractions(lowered[ours])) == 1


def test_dense_helper_builds_token_dense_with_logical_axes():
    layer = dense(4, "proj", ("embed", "mlp"), use_bias=True)
    assert isinstance(layer, TokenDense)
    boxed = layer.init(jax.random.PRNGKey(1), jnp.ones((2, 3, 6)))["params"]
    assert boxed["kernel"].names == ("embed", "mlp") and boxed["bias"].names == ("mlp",)
