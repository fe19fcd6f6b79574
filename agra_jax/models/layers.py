"""Shared building blocks: dense layers with logical axes, norms, attention, RoPE, time embeddings.

Conventions: channels-last; token tensors are ``[B, N, D]``; attention heads are ``[B, N, H, Dh]``.
Parameters are created in fp32 (``param_dtype``) and cast to the compute ``dtype`` on use; the
fp32 islands (time embedding, adaLN, RoPE, norms' statistics) pass ``dtype=jnp.float32``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from jax.ad_checkpoint import checkpoint_name

from agra_jax.models.splash import splash_attention

Dtype = jnp.dtype

REMAT_POLICIES = ("none", "full", "dots", "dots_no_batch", "save_attn")


def remat_policy(name: str):
    """Map a config string to a ``jax.checkpoint`` policy (``None`` means: do not remat)."""
    policies = {
        "none": None,
        "full": jax.checkpoint_policies.nothing_saveable,
        "dots": jax.checkpoint_policies.checkpoint_dots,
        "dots_no_batch": jax.checkpoint_policies.dots_with_no_batch_dims_saveable,
        "save_attn": jax.checkpoint_policies.save_only_these_names("attn_out"),
    }
    if name not in policies:
        raise ValueError(f"remat policy {name!r} unknown; choose one of {REMAT_POLICIES}")
    return policies[name]


class TokenDense(nn.Dense):
    """``nn.Dense`` applied to ``x [..., in]`` as one ``[prod(...), in]`` matmul.

    Same parameters and result as ``nn.Dense``; the 2-D form makes the kernel gradient a matmul with one
    contracting axis. With the leading axes contracted as several (``[B, N, in]``), XLA:CPU transposes the
    cotangent before the weight-gradient matmul and fuses the producer's elementwise chain into that strided
    transpose (``grad`` of the video DiT's GELU MLP: 9.4 -> 2.1 ms on 1536 tokens x 64 -> 256 -> 64).
    """

    @nn.compact
    def __call__(self, inputs: jax.Array) -> jax.Array:
        lead = inputs.shape[:-1]
        y = super().__call__(inputs.reshape(-1, inputs.shape[-1]))
        return y.reshape(*lead, y.shape[-1])


def dense(
    features: int,
    name: str,
    axes: tuple[str, str],
    *,
    dtype: Dtype = jnp.float32,
    use_bias: bool = False,
    param_dtype: Dtype = jnp.float32,
    init_scale: float = 1.0,
) -> TokenDense:
    """A :class:`TokenDense` whose kernel carries logical axis names ``axes`` = (in, out)."""
    kernel_init = nn.initializers.variance_scaling(init_scale, "fan_in", "truncated_normal")
    return TokenDense(
        features,
        use_bias=use_bias,
        dtype=dtype,
        param_dtype=param_dtype,
        kernel_init=nn.with_logical_partitioning(kernel_init, axes),
        bias_init=nn.with_logical_partitioning(nn.initializers.zeros, (axes[1],)),
        name=name,
    )


class RMSNorm(nn.Module):
    """``x * rsqrt(mean(x^2) + eps) * scale`` over the last axis; statistics in fp32."""

    eps: float = 1e-6
    axis_name: str = "norm"
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        scale = self.param(
            "scale", nn.with_logical_partitioning(nn.initializers.ones, (self.axis_name,)), (x.shape[-1],)
        )
        x32 = x.astype(jnp.float32)
        y = x32 * jax.lax.rsqrt(jnp.mean(x32 * x32, axis=-1, keepdims=True) + self.eps)
        return (y * scale.astype(jnp.float32)).astype(self.dtype)


def layer_norm(x: jax.Array, eps: float = 1e-6) -> jax.Array:
    """LayerNorm without affine parameters, computed in fp32 (returns fp32)."""
    x32 = x.astype(jnp.float32)
    mean = jnp.mean(x32, axis=-1, keepdims=True)
    var = jnp.mean(jnp.square(x32 - mean), axis=-1, keepdims=True)
    return (x32 - mean) * jax.lax.rsqrt(var + eps)


def timestep_sinusoid(t: jax.Array, dim: int, *, flip_sin_to_cos: bool = True, max_period: float = 10000.0):
    """diffusers ``get_timestep_embedding`` (shift 0): ``[cos, sin]`` of ``t * exp(-ln(P) i / (dim/2))``.

    ``t``: any shape; returns ``t.shape + (dim,)`` in fp32.
    """
    half = dim // 2
    freqs = jnp.exp(-math.log(max_period) * jnp.arange(half, dtype=jnp.float32) / half)
    angles = t.astype(jnp.float32)[..., None] * freqs
    sin, cos = jnp.sin(angles), jnp.cos(angles)
    return jnp.concatenate([cos, sin] if flip_sin_to_cos else [sin, cos], axis=-1)


def attention_backend() -> str:
    """The platform being compiled for: the mesh's (``jax.set_mesh``, e.g. a TPU topology's compile-only devices
    from this CPU host) when one is set, else ``jax.default_backend()``."""
    mesh = jax.sharding.get_abstract_mesh()
    device = None if mesh.empty else mesh.abstract_device
    return device.platform if device is not None else jax.default_backend()


ATTENTION_IMPLS = ("xla", "cudnn", "splash", "auto")


def resolve_auto(half: bool, backend: str | None = None) -> str:
    """What ``"auto"`` runs: cuDNN on GPU with half-precision inputs, splash on TPU, XLA otherwise."""
    return {"gpu": "cudnn" if half else "xla", "tpu": "splash"}.get(backend or attention_backend(), "xla")


def attention(
    q: jax.Array, k: jax.Array, v: jax.Array, *, implementation: str = "xla", mask: jax.Array | None = None
) -> jax.Array:
    """Scaled dot-product attention, ``[B, N, H, Dh]`` in, ``[B, N, H, Dh]`` out, scale ``1/sqrt(Dh)``.

    ``implementation``: ``"xla"`` (any backend), ``"cudnn"`` (GPU flash attention, bf16/fp16), ``"splash"``
    (TPU flash attention, :mod:`agra_jax.models.splash`; off TPU in Pallas's interpreter), or ``"auto"``
    (cuDNN on GPU with half-precision inputs, splash on TPU, XLA otherwise; XLA wherever a ``mask`` is given).
    ``mask``: boolean, broadcastable to ``[B, H, Nq, Nk]``, True = attend.
    """
    if implementation not in ATTENTION_IMPLS:
        raise ValueError(f"attention implementation {implementation!r}: use one of {ATTENTION_IMPLS}")
    backend = attention_backend()
    if implementation == "auto":
        half = q.dtype in (jnp.bfloat16, jnp.float16)
        implementation = "xla" if mask is not None else resolve_auto(half, backend)
    if implementation == "cudnn":
        out = jax.nn.dot_product_attention(q, k, v, mask=mask, implementation="cudnn")
    elif implementation == "splash":
        if mask is not None:
            raise ValueError("attention implementation 'splash' takes no mask here: use 'xla' or 'auto'")
        out = splash_attention(q, k, v, interpret=backend != "tpu")
    else:
        out = _xla_attention(q, k, v, mask)
    return checkpoint_name(out, "attn_out")


def _xla_attention(q: jax.Array, k: jax.Array, v: jax.Array, mask: jax.Array | None) -> jax.Array:
    """``jax.nn.dot_product_attention(implementation="xla")``'s math (logits and softmax in fp32, probs cast
    to ``v``'s dtype, masked logits at ``-0.7 * finfo.max``) in a heads-major layout: one transpose to
    ``[B, H, N, Dh]`` per operand, so the softmax and its gradient reduce over contiguous rows (1.4x
    faster forward + backward than the library's ``BNTS`` layout on XLA:CPU at the toy model's shapes)."""
    precision = {
        jnp.bfloat16: jax.lax.DotAlgorithmPreset.BF16_BF16_F32,
        jnp.float16: jax.lax.DotAlgorithmPreset.F16_F16_F32,
    }
    qh, kh, vh = (jnp.swapaxes(x, 1, 2) for x in (q, k, v))
    logits_dtype = jnp.promote_types(q.dtype, jnp.float32)
    logits = jnp.einsum(
        "bhtd,bhsd->bhts", qh, kh, precision=precision.get(q.dtype.type), preferred_element_type=logits_dtype
    )
    logits = logits * jnp.asarray(1.0 / math.sqrt(q.shape[-1]), logits.dtype)
    if mask is not None:
        logits = jnp.where(mask, logits, jnp.asarray(-0.7 * jnp.finfo(logits.dtype).max, logits.dtype))
    probs = jax.nn.softmax(logits.astype(jnp.float32), axis=-1).astype(v.dtype)
    return jnp.swapaxes(jnp.einsum("bhts,bhsd->bhtd", probs, vh), 1, 2)


def nearest_resize_indices(in_size: int, out_size: int) -> np.ndarray:
    """Source indices of ``torch.nn.functional.interpolate(mode="nearest")`` (= torchvision NEAREST)."""
    scale = in_size / out_size
    return np.minimum(np.floor(np.arange(out_size) * scale).astype(np.int64), in_size - 1)


def rope_3d_angles(grid: Sequence[int], head_dim: int, scale: Sequence[float], base: float = 10000.0) -> np.ndarray:
    """Cosmos 3-D RoPE angles ``[T*H*W, head_dim]`` for a (t, h, w) token grid, fp32, row-major tokens.

    Split: ``dim_h = dim_w = head_dim // 6 * 2``, ``dim_t = head_dim - 2 dim_h``; per-axis
    ``theta = base * scale**(dim / (dim - 2))``; angles ``[t f_t | h f_h | w f_w]`` repeated twice
    (non-interleaved "rotate-half" layout). Positions start at 0; no fps modulation.
    """
    t_len, h_len, w_len = grid
    dim_h = dim_w = head_dim // 6 * 2
    dim_t = head_dim - dim_h - dim_w

    def freqs(dim: int, ratio: float) -> np.ndarray:
        theta = base * ratio ** (dim / (dim - 2))
        exponents = np.arange(0, dim, 2, dtype=np.float32)[: dim // 2] / np.float32(dim)
        return (1.0 / (np.float32(theta) ** exponents)).astype(np.float32)

    f_t, f_h, f_w = freqs(dim_t, scale[0]), freqs(dim_h, scale[1]), freqs(dim_w, scale[2])
    t = np.arange(t_len, dtype=np.float32)[:, None, None, None] * f_t
    h = np.arange(h_len, dtype=np.float32)[None, :, None, None] * f_h
    w = np.arange(w_len, dtype=np.float32)[None, None, :, None] * f_w
    shape = (t_len, h_len, w_len)
    emb = np.concatenate(
        [
            np.broadcast_to(t, shape + t.shape[-1:]),
            np.broadcast_to(h, shape + h.shape[-1:]),
            np.broadcast_to(w, shape + w.shape[-1:]),
        ],
        axis=-1,
    )
    return np.concatenate([emb, emb], axis=-1).reshape(-1, head_dim).astype(np.float32)


def apply_rope(x: jax.Array, cos: jax.Array, sin: jax.Array) -> jax.Array:
    """Rotate-half RoPE in fp32. ``x``: ``[B, N, H, Dh]``; ``cos``/``sin``: ``[N, Dh]``. Returns fp32."""
    x32 = x.astype(jnp.float32)
    half = x.shape[-1] // 2
    rotated = jnp.concatenate([-x32[..., half:], x32[..., :half]], axis=-1)
    return x32 * cos[:, None, :] + rotated * sin[:, None, :]


def gelu_exact(x: jax.Array) -> jax.Array:
    return jax.nn.gelu(x, approximate=False)
