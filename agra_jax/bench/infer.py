"""Inference latency of ``agra_jax.models.wam.sample_actions``: one video-DiT pass at sigma = 1 from
the observation, the bridge and cross-attention K/V once, then ``num_inference_steps`` (4) Euler
steps of the action DiT.

Two figures per batch size, both AOT-compiled first (``compile_s`` apart), warm-up excluded, median and p90
of ``iters``: ``model``: from precomputed observation latents and text rows (what ``sample_actions`` takes);
``with_vae`` (unless ``with_vae=False``): plus the frozen VAE encoding of the one observation frame, as
``agra_jax.policy.Policy`` runs it (image uint8 -> actions). Zero weights (latency does not depend on the
values, and the model's random initialisation need not compile); the config's dtypes and attention
implementation.
"""

from __future__ import annotations

import time
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from agra_jax.bench.common import time_calls
from agra_jax.bench.synthetic import zero_arrays
from agra_jax.bench.topology import hbm_gb, topology_devices
from agra_jax.bench.train import memory_figures
from agra_jax.config.typed import wam_config_from
from agra_jax.models import vae as vae_lib
from agra_jax.models.wam import abstract_params, sample_actions
from agra_jax.training.loop import compiler_options


class InferBench:
    """Zero weights and jitted ``sample_actions`` (from latents; with the VAE encode) of ``config``; :meth:`row`
    compiles and times one batch size. The VAE's weights are made on the first ``with_vae`` row. With ``device``
    (one chip of a compile-only TPU topology, :mod:`agra_jax.bench.topology`) everything stays abstract:
    :meth:`compile_row` compiles for it and reports memory, nothing runs."""

    def __init__(self, config, device=None):
        self.config, self.device = config, device
        self.cfg = wam_config_from(config)
        self.vae_cfg = vae_lib.vae_config(config.vae.preset, param_dtype=config.vae.dtype, dtype=config.vae.dtype)
        h, w = config.data.image_size
        self.latent = self.vae_cfg.latent_shape((1, config.data.num_frames, h, w, 3))[1:4]
        self.params = abstract_params(self.cfg) if device is not None else zero_arrays(abstract_params(self.cfg))
        self.vae_params = None
        cfg, vae = self.cfg, vae_lib.WanVAE(self.vae_cfg)

        def model_fn(p, obs_latents, text, state, emb, action_noise, video_noise):
            return sample_actions(
                cfg, p, obs_latents, text, state, emb, action_noise=action_noise, video_noise=video_noise
            )

        def policy_fn(p, vp, image, text, state, emb, action_noise, video_noise):
            pixels = vae_lib.pixels_to_unit(image[:, None])
            latents = vae_lib.normalize(vae.apply(vp, pixels, method="encode"))
            return model_fn(p, latents, text, state, emb, action_noise, video_noise)

        self.model_jit, self.policy_jit = jax.jit(model_fn), jax.jit(policy_fn)

    def _inputs(self, b: int, seed: int):
        v, a, n_cond = self.cfg.video, self.cfg.action, self.cfg.num_condition_frames
        t, lh, lw = self.latent
        h, w = self.config.data.image_size
        text_w = v.text_in_dim if v.use_crossattn_projection else v.text_dim
        g = np.random.default_rng(seed + b)
        normal = lambda *shape: jnp.asarray(g.standard_normal(shape), jnp.float32)  # noqa: E731
        obs = normal(b, n_cond, lh, lw, v.latent_channels)
        rest = (
            normal(b, self.config.text.max_tokens, text_w),
            normal(b, a.max_state_dim),
            jnp.zeros((b,), jnp.int32),
            normal(b, a.action_horizon, a.max_action_dim),
            normal(b, t - n_cond, lh, lw, v.latent_channels),
        )
        return obs, jnp.asarray(g.integers(0, 256, (b, h, w, 3), dtype=np.uint8)), rest

    def _abstract_vae_params(self):
        init = lambda: nn.meta.unbox(vae_lib.init_vae(self.vae_cfg, jax.random.PRNGKey(0))[1])  # noqa: E731
        return jax.eval_shape(init)

    def compile_row(self, b: int, *, with_vae: bool, compile_options=None) -> dict:
        """``{"batch_size", "compile_s": {...}, "memory": {"model"[, "with_vae"]: memory figures}}`` of the programs
        compiled for ``self.device`` from abstract inputs (GB on that chip)."""
        sharding = jax.sharding.make_single_device_sharding(self.device)
        on_chip = lambda tree: jax.tree_util.tree_map(  # noqa: E731
            lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding), tree
        )
        obs, image, rest = jax.eval_shape(lambda: self._inputs(b, 0))
        programs = {"model": (self.model_jit, (self.params, obs, *rest))}
        if with_vae:
            programs["with_vae"] = (self.policy_jit, (self.params, self._abstract_vae_params(), image, *rest))
        row: dict[str, Any] = {"batch_size": b, "compile_s": {}, "memory": {}}
        for name, (fn, args) in programs.items():
            t0 = time.perf_counter()
            compiled = fn.lower(*on_chip(args)).compile(compile_options)
            row["compile_s"][name] = time.perf_counter() - t0
            row["memory"][name] = memory_figures(compiled)
        return row

    def row(self, b: int, *, with_vae: bool, warmup: int, iters: int, seed: int = 0, compile_options=None) -> dict:
        """``{"batch_size", "compile_s": {"model"[, "with_vae"]}, "model": timing[, "with_vae": timing],
        "chunks_per_s"}`` (seconds; ``chunks_per_s`` of the last figure measured)."""
        obs, image, rest = self._inputs(b, seed)
        compile_options = compiler_options(self.config) if compile_options is None else compile_options
        model_args = (self.params, obs, *rest)
        t0 = time.perf_counter()
        model_c = self.model_jit.lower(*model_args).compile(compile_options)
        row: dict[str, Any] = {"batch_size": b, "compile_s": {"model": time.perf_counter() - t0}}
        row["model"] = time_calls(_runner(model_c, *model_args), warmup=warmup, iters=iters)
        if with_vae:
            if self.vae_params is None:
                self.vae_params = zero_arrays(self._abstract_vae_params())
            full_args = (self.params, self.vae_params, image, *rest)
            t0 = time.perf_counter()
            full_c = self.policy_jit.lower(*full_args).compile(compile_options)
            row["compile_s"]["with_vae"] = time.perf_counter() - t0
            row["with_vae"] = time_calls(_runner(full_c, *full_args), warmup=warmup, iters=iters)
        row["chunks_per_s"] = b / row["with_vae" if with_vae else "model"]["median_s"]
        return row


def bench_infer(
    config,
    *,
    batch_sizes=(1, 8),
    warmup: int = 1,
    iters: int = 10,
    seed: int = 0,
    compile_options: dict | None = None,
    with_vae: bool = True,
    topology: str | None = None,
) -> list[dict[str, Any]]:
    """One :meth:`InferBench.row` per batch size. ``compile_options`` go to XLA (default: the training loop's,
    fast with ``train.fast_compile``). ``topology``: compiled for one chip of that TPU topology instead
    (:meth:`InferBench.compile_row`, nothing timed)."""
    if topology:
        bench = InferBench(config, device=topology_devices(topology)[0])
        rows = [bench.compile_row(b, with_vae=with_vae, compile_options=compile_options) for b in batch_sizes]
        return [dict(r, topology=topology, hbm_gb=hbm_gb(topology)) for r in rows]
    bench = InferBench(config)
    return [
        bench.row(b, with_vae=with_vae, warmup=warmup, iters=iters, seed=seed, compile_options=compile_options)
        for b in batch_sizes
    ]


def _runner(fn, *args):
    return lambda: fn(*args).block_until_ready()


def format_infer(rows: list[dict], config) -> str:
    if rows and rows[0].get("topology"):
        out = [f"sample_actions ({config.name}) compiled for one chip of {rows[0]['topology']} (libtpu, not run)"]
        for r in rows:
            parts = [
                f"{k} peak {m['peak_gb']:.2f} GB (compile {r['compile_s'][k]:.1f} s)" for k, m in r["memory"].items()
            ]
            out.append(f"batch {r['batch_size']}: " + "; ".join(parts) + f" of {r['hbm_gb']:.0f} GB")
        return "\n".join(out)
    out = [f"sample_actions ({config.name}, {jax.default_backend()}: {jax.devices()[0].device_kind}), median latency"]
    for r in rows:
        m = r["model"]
        text = f"batch {r['batch_size']}: {m['median_s'] * 1e3:.1f} ms (p90 {m['p90_s'] * 1e3:.1f}) from latents"
        if "with_vae" in r:
            text += f", {r['with_vae']['median_s'] * 1e3:.1f} ms from the image (VAE encode included)"
        compile_s = ", ".join(f"{k} {v:.1f} s" for k, v in r["compile_s"].items())
        out.append(f"{text}; {r['chunks_per_s']:.2f} chunks/s; compile {compile_s}")
    return "\n".join(out)
