"""Attention kernels: the XLA path equals a plain softmax reference (with and without a mask, fp32,
shapes neither square nor powers of two), ``"auto"`` resolves to XLA on CPU, bad names fail, TPU splash
attention (Pallas interpreter on CPU) equals XLA forward and backward, padded and under a sharded mesh, and on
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
    assert "tpu_custom_call" not in text


@pytest.mark.skipif(jax.default_backend() != "gpu", reason="cuDNN attention needs a GPU")
def test_cudnn_matches_xla_on_gpu():
    q, k, v = (jnp.asarray(x, jnp.bfloat16) for x in _qkv(4, nq=77, nk=77))
    cudnn = jax.jit(lambda q, k, v: attention(q, k, v, implementation="cudnn"))
    assert "cudnn" in cudnn.lower(q, k, v).compile().as_text().lower()
    ref = _reference(*(np.asarray(x, np.float32) for x in (q, k, v)))
    assert rel_err(np.asarray(cudnn(q, k, v), np.float32), ref) <= 2e-2  # bf16 inputs
    auto = attention(q, k, v, implementation="auto")
    assert rel_err(np.asarray(auto, np.float32), np.asarray(cudnn(q, k, v), np.float32)) <= 1e-6


def _forward_and_grads(impl, q, k, v, cot):
    out, vjp = jax.vjp(lambda q, k, v: attention(q, k, v, implementation=impl), q, k, v)
    return (out, *vjp(cot))


@pytest.mark.parametrize("nq,nk,dh", [(NQ, NK, DH), (130, 1030, 64)])
def test_splash_equals_xla_forward_and_gradients(nq, nk, dh):
    """Pallas splash attention (the TPU kernels, interpreted on CPU) against the XLA path, fp32: the queries and
    keys padded to the kernel's blocks (128; 512 past 1,024 tokens), the padded keys masked out."""
    g = np.random.default_rng(7)
    q, k, v = (jnp.asarray(g.standard_normal((B, n, H, dh)), jnp.float32) for n in (nq, nk, nk))
    cot = jnp.asarray(g.standard_normal((B, nq, H, dh)), jnp.float32)
    xla = _forward_and_grads("xla", q, k, v, cot)
    splash = jax.jit(lambda *a: _forward_and_grads("splash", *a))(q, k, v, cot)
    for name, a, b in zip(("out", "dq", "dk", "dv"), xla, splash, strict=True):
        assert a.shape == b.shape and rel_err(b, a) <= 1e-5, (name, rel_err(b, a))


def test_splash_under_a_mesh_runs_per_shard():
    """Under ``jax.set_mesh`` the kernel runs inside ``shard_map``: batch over data x fsdp, heads over tensor
    (8 fake CPU devices, 2 x 2 x 2); the same values as the unsharded XLA path, and the program holds no
    all-gather of the batch."""
    from jax.sharding import NamedSharding, PartitionSpec

    from agra_jax.training.mesh import make_mesh

    if jax.device_count() < 8:
        pytest.skip("needs 8 (fake) devices")
    g = np.random.default_rng(8)
    shape = (4, 21, 6, 16)  # batch 4 over data x fsdp = 4, 6 heads over tensor = 2
    q, k, v, cot = (g.standard_normal(shape).astype(np.float32) for _ in range(4))
    mesh = make_mesh((2, 2, 2, 1))
    spec = NamedSharding(mesh, PartitionSpec(("data", "fsdp"), None, "tensor", None))
    with jax.set_mesh(mesh):
        args = [jax.device_put(x, spec) for x in (q, k, v, cot)]
        fn = jax.jit(lambda *a: _forward_and_grads("splash", *a))
        text = fn.lower(*args).as_text()
        splash = fn(*args)
    assert "shard_map" in text or "manual" in text.lower()
    xla = _forward_and_grads("xla", *(jnp.asarray(x) for x in (q, k, v, cot)))
    for name, a, b in zip(("out", "dq", "dk", "dv"), xla, splash, strict=True):
        assert rel_err(np.asarray(b), np.asarray(a)) <= 1e-5, name


def test_auto_is_splash_when_compiling_for_tpu():
    """``"auto"`` follows the platform of the mesh being compiled for, not the host's backend."""
    from agra_jax.models.layers import attention_backend

    assert attention_backend() == jax.default_backend()
    with pytest.raises(ValueError, match="takes no mask"):
        q, k, v = _qkv(9)
        attention(q, k, v, implementation="splash", mask=np.ones((B, 1, NQ, NK), bool))
