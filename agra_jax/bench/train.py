"""Train-step benchmark for any training config on the default backend.

``bench_train(config)`` builds the task exactly as ``agra_jax.training.loop.train`` does (mesh,
directly-sharded state, frozen VAE / target encoder / text table, the jitted ``make_train_step``, the state
donated off CPU: ``loop.donates_state``), draws one batch from the task's own data iterator, AOT-compiles
the step (timed: ``compile_s``) and then times ``iters`` steps on that device-resident batch after ``warmup`` untimed
ones, each ended by ``jax.block_until_ready`` on the new state and metrics. The loader is not in the
timed region (see ``python -m agra_jax.bench data``). Reported: median step time, samples/s, analytic
TFLOP per step (``task.flops_per_step``: matmul FLOPs, 3x forward for trained parts, 1x for frozen
encoders, remat not counted) and TFLOP/s per device with MFU against ``PEAK_TFLOPS`` of the device kind.
"""

from __future__ import annotations

import os
import tempfile
import time
from typing import Any

import flax.linen as nn
import jax
from jax.sharding import NamedSharding, PartitionSpec

from agra_jax.bench.common import ensure_bench_data, time_calls


def bench_train(
    config, *, workdir: str | None = None, warmup: int = 2, iters: int = 5, compile_options: dict | None = None
) -> dict[str, Any]:
    """Time ``config``'s train step; returns step timing, throughput, FLOPs/MFU and compiled memory.

    ``compile_options`` go to XLA (tests pass fast ones).
    """
    from agra_jax.training import mesh as mesh_lib
    from agra_jax.training.loop import _frozen_shardings, _rules, build_state_fns, global_batch, jit_train_step
    from agra_jax.training.metrics import peak_memory_gb, peak_tflops_per_device, throughput
    from agra_jax.training.task import build_task

    with tempfile.TemporaryDirectory() as tmp:
        workdir = workdir or tmp
        os.makedirs(workdir, exist_ok=True)
        config = ensure_bench_data(config, workdir)
        task = build_task(config, workdir)
        rules = _rules(config)
        mesh = mesh_lib.make_mesh((config.mesh.data, config.mesh.fsdp, config.mesh.tensor, config.mesh.context))
        n_dev = mesh.devices.size  # the mesh may use fewer than all devices
        b = int(config.train.batch_size)
        shards = mesh.shape["data"] * mesh.shape["fsdp"]
        if b % shards:
            raise ValueError(f"train.batch_size={b} is not divisible by mesh.data x mesh.fsdp = {shards}")
        with jax.set_mesh(mesh), nn.logical_axis_rules(rules):
            _, state_sh, labels, tx, schedules, init = build_state_fns(task, config, mesh)
            frozen_boxed = task.init_frozen()
            frozen_sh = _frozen_shardings(frozen_boxed, mesh, rules)
            frozen = jax.device_put(mesh_lib.unbox(frozen_boxed), frozen_sh)
            state = init(jax.random.PRNGKey(config.train.seed))
            batch_sh = NamedSharding(mesh, PartitionSpec(("data", "fsdp")))
            batch = global_batch(next(task.data_iterator(b, 0, 1)), batch_sh)
            jitted = jit_train_step(task, config, tx, labels, schedules, state_sh, frozen_sh, batch_sh)
            t0 = time.perf_counter()
            lowered = jitted.lower(state, frozen, batch)
            lower_s = time.perf_counter() - t0
            compiled = lowered.compile(compile_options)
            compile_s = time.perf_counter() - t0 - lower_s
            holder = {"state": state}

            def run() -> None:
                holder["state"], metrics = compiled(holder["state"], frozen, batch)
                jax.block_until_ready((holder["state"], metrics))

            timing = time_calls(run, warmup=warmup, iters=iters)
            _, metrics = compiled(holder["state"], frozen, batch)
            loss = float(jax.device_get(metrics["loss"]))
    flops = task.flops_per_step(b)
    peak = peak_tflops_per_device(config.train.peak_tflops)
    mem = compiled.memory_analysis()
    return {
        "config": config.name,
        "backend": jax.default_backend(),
        "device_kind": jax.devices()[0].device_kind,
        "n_devices": n_dev,
        "batch_size": b,
        "latent_grid": tuple(task.latent_grid),
        "lower_s": lower_s,
        "compile_s": compile_s,
        "step": timing,
        "loss": loss,
        "peak_tflops": peak,
        "temp_gb": None if mem is None else mem.temp_size_in_bytes / 1e9,
        "peak_memory_gb": peak_memory_gb(),
        **throughput(timing["median_s"], b, flops, n_dev, peak),
    }


def format_train(r: dict) -> str:
    s = r["step"]
    mfu = "n/a (no peak for this device kind)" if r["mfu"] is None else f"{100 * r['mfu']:.1f} %"
    lines = [
        f"config {r['config']} on {r['n_devices']} x {r['device_kind']} ({r['backend']}), global batch "
        f"{r['batch_size']}, latent grid {r['latent_grid']}",
        f"lower {r['lower_s']:.1f} s, compile {r['compile_s']:.1f} s",
        f"step time: {s['median_s'] * 1e3:.1f} ms median of {len(s['times'])} (min {s['min_s'] * 1e3:.1f} ms), "
        f"loss {r['loss']:.4f}",
        f"samples/s: {r['samples_per_s']:.2f}",
        f"TFLOP/step (analytic): {r['tflop_per_step']:.4g}; TFLOP/s/device: {r['tflops_per_device']:.4g}; MFU: {mfu}",
    ]
    if r["temp_gb"] is not None:
        lines.append(f"compiled temp memory per device: {r['temp_gb']:.3f} GB; peak in use: {r['peak_memory_gb']}")
    return "\n".join(lines)
