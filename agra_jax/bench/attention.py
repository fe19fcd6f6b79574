"""cuDNN flash attention against the XLA path on a config's attention shapes: agreement and speed.

``bench_attention(config, per_device_batch)`` takes the shapes the train step runs (video DiT self- and
cross-attention over both passes, the bridge over its taps, the AGRA target encoder) as ``[B, N, H, Dh]``
operands in the video DiT's dtype, and for each implementation of :func:`agra_jax.models.layers.attention`
(``"xla"``, and ``"cudnn"`` where the backend is a GPU) times the forward and forward + backward (gradient of
``sum(out * cotangent)`` with respect to q, k, v), AOT-compiled, median of ``iters``. Agreement: relative L2
error of the output and of the gradients against the same attention computed in fp32 by XLA.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from agra_jax.bench.common import time_calls
from agra_jax.config.typed import wam_config_from
from agra_jax.models import vae as vae_lib
from agra_jax.models.layers import attention
from agra_jax.training.targets import TargetSpec


def attention_shapes(config, per_device_batch: int) -> dict[str, tuple[tuple[int, ...], tuple[int, ...]]]:
    """``{name: (q shape, kv shape)}`` of the train step's attention calls per device, ``[B, N, H, Dh]``."""
    cfg = wam_config_from(config)
    v, br = cfg.video, cfg.bridge
    h, w = config.data.image_size
    frames, lh, lw = vae_lib.vae_config(config.vae.preset).latent_shape((1, config.data.num_frames, h, w, 3))[1:4]
    pt, ph, pw = v.patch_size
    n = (frames // pt) * (lh // ph) * (lw // pw)
    passes = len(cfg.pass_taps())
    rows = per_device_batch * passes
    shapes = {
        "video self": ((rows, n, v.num_heads, v.head_dim),) * 2,
        "video cross (text)": (
            (rows, n, v.num_heads, v.head_dim),
            (rows, int(config.text.max_tokens), v.num_heads, v.head_dim),
        ),
    }
    if cfg.lambda_action > 0:
        seqs = per_device_batch * len(cfg.bridge_sources)
        shapes["bridge self"] = ((seqs, n, br.num_heads, br.head_dim),) * 2
    if cfg.agra and (config.target.kind or cfg.target_encoder) in ("dinov2", "siglip"):  # "": the variant's
        enc = TargetSpec.from_config(config.target, cfg).encoder
        tokens = (enc.image_size[0] // enc.patch_size) * (enc.image_size[1] // enc.patch_size) + 1 + enc.num_registers
        shapes[f"target encoder ({enc.family})"] = (
            (per_device_batch * frames, tokens, enc.num_heads, enc.head_dim),
        ) * 2
    return shapes


def _rel(a, b) -> float:
    a, b = np.asarray(a, np.float32), np.asarray(b, np.float32)
    return float(np.linalg.norm(a - b) / max(np.linalg.norm(b), 1e-30))


def _fns(impl: str):
    def fwd(q, k, v):
        return attention(q, k, v, implementation=impl)

    def fwd_bwd(q, k, v, ct):
        out, vjp = jax.vjp(fwd, q, k, v)
        return (out, *vjp(ct.astype(out.dtype)))

    return jax.jit(fwd), jax.jit(fwd_bwd)


def bench_attention(
    config, per_device_batch: int, *, warmup: int = 2, iters: int = 10, seed: int = 0, compile_options=None
) -> dict[str, Any]:
    """``{name: {"q_shape", "kv_shape", "dtype", "xla": figures, "cudnn": figures}}``; figures hold
    ``fwd_ms``, ``fwd_bwd_ms``, ``out_rel_err``, ``grad_rel_err`` or, for cuDNN, ``available: False`` and why
    (no GPU), or the ``error`` it raised."""
    dtype = jnp.dtype(config.model.video_dtype)
    gpu = jax.default_backend() == "gpu"
    out: dict[str, Any] = {}
    for i, (name, (q_shape, kv_shape)) in enumerate(attention_shapes(config, per_device_batch).items()):
        g = np.random.default_rng(seed + i)
        q32, k32, v32 = (jnp.asarray(g.standard_normal(s), jnp.float32) for s in (q_shape, kv_shape, kv_shape))
        ct = jnp.asarray(g.standard_normal(q_shape), jnp.float32)
        _, ref_fb = _fns("xla")
        ref = jax.device_get(ref_fb(q32, k32, v32, ct))
        args = tuple(x.astype(dtype) for x in (q32, k32, v32)) + (ct,)
        row: dict[str, Any] = {"q_shape": list(q_shape), "kv_shape": list(kv_shape), "dtype": dtype.name}
        for impl in ("cudnn", "xla"):
            if impl == "cudnn" and not gpu:
                row[impl] = {
                    "available": False,
                    "why": f"cuDNN attention needs a GPU (backend {jax.default_backend()})",
                }
                continue
            try:
                row[impl] = _measure(impl, args, ref, warmup, iters, compile_options)
            except Exception as e:  # a cuDNN rejection (shape, dtype, version) is a finding, not a crash
                row[impl] = {"available": True, "error": f"{type(e).__name__}: {str(e).splitlines()[0][:300]}"}
        out[name] = row
    return out


def _measure(impl: str, args, ref, warmup: int, iters: int, compile_options) -> dict[str, Any]:
    fwd, fwd_bwd = _fns(impl)
    q, k, v, ct = args
    fwd_c = fwd.lower(q, k, v).compile(compile_options)
    fb_c = fwd_bwd.lower(q, k, v, ct).compile(compile_options)
    got = jax.device_get(fb_c(q, k, v, ct))
    f = time_calls(lambda: fwd_c(q, k, v).block_until_ready(), warmup=warmup, iters=iters)
    fb = time_calls(lambda: jax.block_until_ready(fb_c(q, k, v, ct)), warmup=warmup, iters=iters)
    return {
        "available": True,
        "fwd_ms": f["median_s"] * 1e3,
        "fwd_bwd_ms": fb["median_s"] * 1e3,
        "out_rel_err": _rel(got[0], ref[0]),
        "grad_rel_err": max(_rel(a, b) for a, b in zip(got[1:], ref[1:], strict=True)),
    }


def format_attention(result: dict[str, Any]) -> str:
    lines = [
        "| attention | q / kv shape | impl | fwd ms | fwd+bwd ms | out rel err | grad rel err |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, row in result.items():
        for impl in ("cudnn", "xla"):
            r = row[impl]
            shapes = f"{row['q_shape']} / {row['kv_shape']}"
            if "fwd_ms" in r:
                lines.append(
                    f"| {name} | {shapes} | {impl} | {r['fwd_ms']:.3f} | {r['fwd_bwd_ms']:.3f} | "
                    f"{r['out_rel_err']:.2e} | {r['grad_rel_err']:.2e} |"
                )
            else:
                lines.append(f"| {name} | {shapes} | {impl} | {r.get('error') or r.get('why')} | | | |")
    return "\n".join(lines)
