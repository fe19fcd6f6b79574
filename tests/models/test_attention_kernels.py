"""Attention kernels: the XLA path equals a plain softmax reference (with and without a mask, fp32,
shapes neither square nor powers of two), ``"auto"`` resolves to XLA on CPU, bad names fail, and on
GPU the cuDNN flash kernel agrees with XLA in bf16 (skipped without a GPU)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from agra_jax.models.layers import attention
from tests.helpers import rel_err

B, NQ, NK, H, DH = 2, 13, 7, 3, 24


def _reference(q, k, v, mask=None):
    q, k, v = (np.asarray(x, np.float64) for x in (q, k, v))
    logits = np.einsum("bqhd,bkhd->bhqk", q, k) / np.sqrt(q.shape[-1])
    if mask is not None:
        logits = np.where(np.broadcast_to(mask, logits.shape), logits, -np.inf)
    logits -= logits.max(-1, keepdims=True)
    p = np.exp(logits)
    p /= p.sum(-1, keepdims=True)
    return np.einsum("bhqk,bkhd->bqhd", p, v)


def _qkv(seed=0, nq=NQ, nk=NK, dtype=np.float32):
    g = np.random.default_rng(seed)
    return tuple(g.standard_normal((B, n, H, DH)).astype(dtype) for n in (nq, nk, nk))


def test_xla_matches_softmax_reference():
    q, k, v = _qkv()
    out = jax.jit(lambda q, k, v: attention(q, k, v, implementation="xla"))(q, k, v)
    assert out.shape == (B, NQ, H, DH)
    assert rel_err(out, _reference(q, k, v)) <= 1e-5


def test_xla_masked_matches_reference():
    q, k, v = _qkv(1)
    mask = np.random.default_rng(2).random((B, 1, NQ, NK)) > 0.3
    mask[..., 0] = True  # every query attends somewhere
    out = attention(jnp.asarray(q), jnp.asarray(k), jnp.asarray(v), implementation="xla", mask=jnp.asarray(mask))
    assert rel_err(out, _reference(q, k, v, mask)) <= 1e-5
    assert rel_err(out, _reference(q, k, v)) > 1e-3  # the mask changed the result


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.bfloat16])
def test_xla_equals_the_library_forward_and_gradient(dtype):
    """The heads-major XLA path is ``jax.nn.dot_product_attention(implementation="xla")``'s math: same
    outputs and input gradients, masked and in bf16 (fp32 logits and softmax in both)."""
    q, k, v = (jnp.asarray(x, dtype) for x in _qkv(4))
    mask = jnp.asarray(np.random.default_rng(5).random((B, 1, NQ, NK)) > 0.4).at[..., 0].set(True)
    cot = jnp.asarray(np.random.default_rng(6).standard_normal((B, NQ, H, DH)), dtype)

    def grads(fn):
        out, vjp = jax.vjp(fn, q, k, v)
        return (out, *vjp(cot))

    ours = grads(lambda q, k, v: attention(q, k, v, implementation="xla", mask=mask))
    lib = grads(lambda q, k, v: jax.nn.dot_product_attention(q, k, v, mask=mask, implementation="xla"))
    tol = 1e-6 if dtype == jnp.float32 else 1e-2
    for a, b in zip(ours, lib, strict=True):
        assert a.dtype == b.dtype == dtype
        assert rel_err(np.asarray(a, np.float32), np.asarray(b, np.float32)) <= tol


def test_auto_is_xla_on_cpu_and_bad_name_fails():
    if jax.default_backend() != "cpu":
        pytest.skip("checks the CPU dispatch")
    q, k, v = (jnp.asarray(x, jnp.bfloat16) for x in _qkv(3))
    auto = jax.jit(lambda q, k, v: attention(q, k, v, implementation="auto"))
    text = auto.lower(q, k, v).as_text()
    assert "cudnn" not in text.lower() and "custom_call" not in text
    xla = attention(q, k, v, implementation="xla")
    np.testing.assert_array_equal(np.asarray(auto(q, k, v), np.float32), np.asarray(xla, np.float32))
    with pytest.raises(ValueError, match="flash"):
        attention(q, k, v, implementation="flash")


@pytest.mark.skipif(jax.default_backend() != "gpu", reason="cuDNN attention needs a GPU")
def test_cudnn_matches_xla_on_gpu():
    q, k, v = (jnp.asarray(x, jnp.bfloat16) for x in _qkv(4, nq=77, nk=77))
    cudnn = jax.jit(lambda q, k, v: attention(q, k, v, implementation="cudnn"))
    assert "cudnn" in cudnn.lower(q, k, v).compile().as_text().lower()
    ref = _reference(*(np.asarray(x, np.float32) for x in (q, k, v)))
    assert rel_err(np.asarray(cudnn(q, k, v), np.float32), ref) <= 2e-2  # bf16 inputs
    auto = attention(q, k, v, implementation="auto")
    assert rel_err(np.asarray(auto, np.float32), np.asarray(cudnn(q, k, v), np.float32)) <= 1e-6
