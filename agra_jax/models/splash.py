"""Flash attention on TPU: JAX's Pallas splash-attention kernel behind the ``[B, N, H, Dh]`` attention API.

``splash_attention(q, k, v)`` computes ``softmax(q k^T / sqrt(Dh)) v`` without materialising the ``[N, N]``
probabilities (forward and backward are Pallas TPU kernels). The kernel needs sequence lengths that are
multiples of its block: queries and keys are padded (:func:`block_for`: 128 up to 1,024 tokens, 512 above) and
the padded keys masked out through segment ids (real keys id 0, padding id 1; every query, padded ones included,
has id 0, so no softmax row is empty and the padded rows get zero gradient). Mosaic kernels cannot be
auto-partitioned: under a mesh (``jax.set_mesh``) the call runs inside ``shard_map``, the batch split over the
mesh's ``data`` x ``fsdp`` axes and the heads over ``tensor`` where they divide (an axis that does not divide
is left out and replicated). ``interpret=True`` runs the same kernels in Pallas's interpreter on any backend
(the CPU parity tests).
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import PartitionSpec

BATCH_AXES = ("data", "fsdp")
HEAD_AXIS = "tensor"


def block_for(n: int) -> int:
    """The kernel's block along a sequence of ``n`` tokens (a multiple of 128, the TPU's lane width)."""
    return 128 if n <= 1024 else 512


def _round_up(n: int, m: int) -> int:
    return -(-n // m) * m


def _kernel(heads: int, nq: int, nk: int, bq: int, bk: int, interpret: bool):
    from jax.experimental.pallas.ops.tpu.splash_attention import splash_attention_kernel as sk
    from jax.experimental.pallas.ops.tpu.splash_attention import splash_attention_mask as sm

    mask = sm.MultiHeadMask([sm.FullMask((nq, nk))] * heads)
    blocks = sk.BlockSizes(
        block_q=bq,
        block_kv=bk,
        block_kv_compute=bk,
        block_q_dkv=bq,
        block_kv_dkv=bk,
        block_kv_dkv_compute=bk,
        block_q_dq=bq,
        block_kv_dq=bk,
    )
    return sk.make_splash_mha(mask, block_sizes=blocks, head_shards=1, q_seq_shards=1, interpret=interpret)


def _heads_major(q, k, v, nk_real: int, interpret: bool):
    """Per-shard kernel call: ``[b, H, Nq_pad, Dh]`` (q pre-scaled) -> the same shape."""
    from jax.experimental.pallas.ops.tpu.splash_attention.splash_attention_kernel import SegmentIds

    _, h, nq, _ = q.shape
    nk = k.shape[2]
    kernel = _kernel(h, nq, nk, block_for(nq), block_for(nk), interpret)
    segments = SegmentIds(q=jnp.zeros((nq,), jnp.int32), kv=(jnp.arange(nk) >= nk_real).astype(jnp.int32))
    return jax.vmap(kernel, in_axes=(0, 0, 0, None))(q, k, v, segments)


def _spec(mesh, batch: int, heads: int) -> PartitionSpec:
    """``[B, H, N, Dh]``'s split: the batch over the mesh's batch axes, the heads over ``tensor``, where they
    divide."""
    sizes = dict(zip(mesh.axis_names, mesh.axis_sizes, strict=True))
    batch_axes, shards = [], 1
    for axis in BATCH_AXES:
        size = sizes.get(axis, 1)
        if size > 1 and batch % (shards * size) == 0:
            batch_axes.append(axis)
            shards *= size
    head = HEAD_AXIS if sizes.get(HEAD_AXIS, 1) > 1 and heads % sizes[HEAD_AXIS] == 0 else None
    return PartitionSpec(tuple(batch_axes) or None, head, None, None)


def splash_attention(q: jax.Array, k: jax.Array, v: jax.Array, *, interpret: bool = False) -> jax.Array:
    """``[B, Nq, H, Dh]``, ``[B, Nk, H, Dh]`` x2 -> ``[B, Nq, H, Dh]`` in ``q``'s dtype (see the module doc)."""
    b, nq, h, dh = q.shape
    nk = k.shape[1]
    nq_pad, nk_pad = _round_up(nq, block_for(nq)), _round_up(nk, block_for(nk))
    scale = jnp.asarray(1.0 / math.sqrt(dh), q.dtype)
    qh = jnp.pad(jnp.swapaxes(q * scale, 1, 2), ((0, 0), (0, 0), (0, nq_pad - nq), (0, 0)))
    kh, vh = (jnp.pad(jnp.swapaxes(x, 1, 2), ((0, 0), (0, 0), (0, nk_pad - nk), (0, 0))) for x in (k, v))
    call = functools.partial(_heads_major, nk_real=nk, interpret=interpret)
    mesh = jax.sharding.get_abstract_mesh()
    if not mesh.empty and int(np.prod(mesh.axis_sizes)) > 1:
        spec = _spec(mesh, b, h)
        call = jax.shard_map(call, mesh=mesh, in_specs=(spec, spec, spec), out_specs=spec, check_vma=False)
    out = call(qh, kh, vh)
    return jnp.swapaxes(out[:, :, :nq], 1, 2).astype(q.dtype)
