"""Per-device memory of a config's train step, ahead of time (no allocation), explained term by term.

``bench_memory(config, remat=...)`` builds the step of :class:`agra_jax.bench.train.StepSetup` (the task on
synthetic inputs, every input a sharded ``jax.ShapeDtypeStruct`` on a mesh over the visible devices, the state
donated) for each ``model.video_remat`` policy, compiles it and reports ``compiled.memory_analysis()``
(argument / output / aliased / temporary bytes; ``peak_gb = argument + output - alias + temp``) beside the
analytic budget of :mod:`agra_jax.bench.budget` and, with ``buffers`` > 0, the largest buffers of the compiled
step from XLA's buffer assignment (:mod:`agra_jax.bench.hlo_buffers`; that compile skips the persistent cache).
Without an accelerator the topology is mocked with fake CPU devices (``--xla_force_host_platform_device_count``,
set by ``python -m agra_jax.bench memory`` before jax is imported): the SPMD partitioning and buffer assignment
are XLA's, but XLA:CPU keeps fp32 copies of bf16 values and materialises attention (no cuDNN), so its figures
bound a GPU's from above.
"""

from __future__ import annotations

import tempfile
import time
from typing import Any

import jax
import numpy as np

from agra_jax.bench.budget import format_budget, memory_budget, tree_bytes
from agra_jax.bench.hlo_buffers import compile_explained, format_buffers
from agra_jax.bench.train import StepSetup, memory_figures
from agra_jax.training.mesh import mesh_shape

H100_GB = 80.0


def attention_kind(config) -> str:
    """What ``model.attention_impl`` resolves to here (see ``agra_jax.models.layers.attention``)."""
    impl = config.model.attention_impl
    if impl == "auto":
        half = config.model.video_dtype in ("bfloat16", "float16")
        return "cudnn" if jax.default_backend() == "gpu" and half else "xla"
    return impl


def bench_memory(
    config,
    *,
    remat: tuple[str, ...] = ("none", "save_attn", "dots_no_batch", "full"),
    per_device_batch: int = 8,
    compile: bool = True,
    buffers: int = 8,
    workdir: str | None = None,
    compile_options: dict | None = None,
) -> list[dict[str, Any]]:
    """One row per video remat policy: ``{"remat", "head_remat", "n_devices", "mesh", "batch_size",
    "per_device_batch", "lower_s", "state_gb", "budget", ["compile_s", "argument_gb", "output_gb", "alias_gb",
    "temp_gb", "peak_gb", "fits_80gb", "buffers"]}`` (GB per device; ``buffers``: the ``buffers`` largest)."""
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        workdir = workdir or tmp
        for policy in remat:
            with config.unlocked():
                config.model.video_remat = policy
            n = _mesh_size(config)
            with config.unlocked():
                config.train.batch_size = per_device_batch * n
            setup = StepSetup(config, workdir, donate=True)
            t0 = time.perf_counter()
            lowered = setup.lower()
            row: dict[str, Any] = {
                "remat": policy,
                "head_remat": config.model.head_remat,
                "n_devices": int(setup.mesh.devices.size),
                "mesh": dict(setup.mesh.shape),
                "batch_size": int(config.train.batch_size),
                "per_device_batch": int(config.train.batch_size) // setup.n_batch_shards,
                "lower_s": time.perf_counter() - t0,
            }
            budget = memory_budget(
                setup.task,
                config,
                setup.abstract_state,
                setup.frozen,
                per_device_batch=row["per_device_batch"],
                n_devices=row["n_devices"],
                attention=attention_kind(config),
            )
            row["state_gb"] = tree_bytes(setup.abstract_state) / 1e9
            row["budget"] = budget
            if compile:
                t0 = time.perf_counter()
                if buffers:
                    compiled, row["buffers"] = compile_explained(lowered, compile_options, n=buffers)
                else:
                    compiled = lowered.compile(compile_options)
                row["compile_s"] = time.perf_counter() - t0
                row.update(memory_figures(compiled))
                row["fits_80gb"] = row["peak_gb"] <= H100_GB
            rows.append(row)
    return rows


def _mesh_size(config) -> int:
    """Devices of the config's mesh (``make_mesh``: all of them with a -1, else the first ``prod(sizes)``)."""
    sizes = (config.mesh.data, config.mesh.fsdp, config.mesh.tensor, config.mesh.context)
    return int(np.prod(mesh_shape(sizes, jax.device_count()) if -1 in sizes else sizes))


def format_memory(rows: list[dict]) -> str:
    out = [
        "| devices | mesh | batch (per device) | video / head remat | state GB | analytic GB | temp GB | peak GB "
        "| fits 80 GB | compile s |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        mesh = "x".join(f"{k}{v}" for k, v in r["mesh"].items() if v > 1) or "1"
        peak = f"{r['peak_gb']:.1f}" if "peak_gb" in r else "not compiled"
        temp = f"{r['temp_gb']:.1f}" if "temp_gb" in r else "-"
        fits = ("yes" if r["fits_80gb"] else "no") if "fits_80gb" in r else "-"
        comp = f"{r['compile_s']:.0f}" if "compile_s" in r else "-"
        out.append(
            f"| {r['n_devices']} | {mesh} | {r['batch_size']} ({r['per_device_batch']}) | {r['remat']} / "
            f"{r['head_remat']} | {r['state_gb']:.1f} | {r['budget']['total_gb']:.1f} | {temp} | {peak} | {fits} "
            f"| {comp} |"
        )
    for r in rows:
        out += ["", f"## video remat {r['remat']}, head remat {r['head_remat']}: analytic budget"]
        out.append(format_budget(r["budget"], r.get("peak_gb")))
        if "buffers" in r:
            out += ["", format_buffers(r["buffers"])]
    return "\n".join(out)
