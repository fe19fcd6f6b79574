"""Per-device memory of a config's train step, ahead of time, for a mocked topology (no allocation).

``bench_memory(config, remat=...)`` builds the task as training does, but every input is abstract:
the train state, frozen encoders and the batch are ``jax.ShapeDtypeStruct`` with their
``NamedSharding`` on a mesh over the visible devices. The step is lowered and compiled for each
``model.video_remat`` policy and ``compiled.memory_analysis()`` gives the per-device argument /
output / temporary bytes. ``peak_gb = (argument + output - aliased + temp) / 1e9`` (donated state is
aliased). Without an accelerator the topology is mocked with fake CPU devices
(``--xla_force_host_platform_device_count``, set by ``python -m agra_jax.bench memory`` before jax is
imported): the SPMD partitioning and buffer assignment are XLA's, but the CPU backend's fusion and
bf16 handling differ from the GPU compiler's, so treat the figures as estimates (within tens of percent).
"""

from __future__ import annotations

import tempfile
import time
from typing import Any

import flax.linen as nn
import jax
import numpy as np
from jax.sharding import NamedSharding, PartitionSpec

from agra_jax.bench.common import ensure_bench_data

H100_GB = 80.0


def _abstract(tree, shardings):
    return jax.tree_util.tree_map(lambda a, s: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=s), tree, shardings)


def bench_memory(
    config,
    *,
    remat: tuple[str, ...] = ("none", "save_attn", "dots_no_batch", "full"),
    per_device_batch: int = 8,
    compile: bool = True,
    workdir: str | None = None,
    compile_options: dict | None = None,
) -> list[dict[str, Any]]:
    """One row per remat policy: ``{"remat", "n_devices", "mesh", "batch_size", "lower_s", "compile_s",
    "argument_gb", "output_gb", "alias_gb", "temp_gb", "peak_gb", "fits_80gb"}`` (per device)."""
    from agra_jax.training import mesh as mesh_lib
    from agra_jax.training.frozen import init_frozen
    from agra_jax.training.loop import _frozen_shardings, _rules, build_state_fns, jit_train_step
    from agra_jax.training.task import build_task

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        workdir = workdir or tmp
        config = ensure_bench_data(config, workdir)
        rules = _rules(config)
        mesh = mesh_lib.make_mesh((config.mesh.data, config.mesh.fsdp, config.mesh.tensor, config.mesh.context))
        n = mesh.devices.size  # the mesh may use fewer than all devices
        with config.unlocked():
            config.train.batch_size = per_device_batch * n
        sample = None
        for policy in remat:
            with config.unlocked():
                config.model.video_remat = policy
            task = build_task(config, workdir)
            if sample is None:  # one real sample: the batch's keys, per-sample shapes and dtypes
                sample = {k: np.asarray(v) for k, v in next(task.data_iterator(1, 0, 1)).items()}
            with jax.set_mesh(mesh), nn.logical_axis_rules(rules):
                abstract_state, state_sh, labels, tx, schedules, _ = build_state_fns(task, config, mesh)
                frozen_boxed = jax.eval_shape(lambda task=task: init_frozen(task))
                frozen_sh = _frozen_shardings(frozen_boxed, mesh, rules)
                frozen = _abstract(mesh_lib.unbox(frozen_boxed), frozen_sh)
                batch_sh = NamedSharding(mesh, PartitionSpec(("data", "fsdp")))
                batch = {
                    k: jax.ShapeDtypeStruct((config.train.batch_size, *v.shape[1:]), v.dtype, sharding=batch_sh)
                    for k, v in sample.items()
                }
                jitted = jit_train_step(task, config, tx, labels, schedules, state_sh, frozen_sh, batch_sh, donate=True)
                t0 = time.perf_counter()
                lowered = jitted.lower(abstract_state, frozen, batch)
                row: dict[str, Any] = {
                    "remat": policy,
                    "n_devices": n,
                    "mesh": dict(mesh.shape),
                    "batch_size": config.train.batch_size,
                    "per_device_batch": per_device_batch,
                    "lower_s": time.perf_counter() - t0,
                    "state_gb": _bytes(abstract_state, n) / 1e9,
                }
                if compile:
                    t0 = time.perf_counter()
                    mem = lowered.compile(compile_options).memory_analysis()
                    row["compile_s"] = time.perf_counter() - t0
                    gb = {
                        "argument_gb": mem.argument_size_in_bytes / 1e9,
                        "output_gb": mem.output_size_in_bytes / 1e9,
                        "alias_gb": mem.alias_size_in_bytes / 1e9,
                        "temp_gb": mem.temp_size_in_bytes / 1e9,
                    }
                    gb["peak_gb"] = gb["argument_gb"] + gb["output_gb"] - gb["alias_gb"] + gb["temp_gb"]
                    gb["fits_80gb"] = gb["peak_gb"] <= H100_GB
                    row.update(gb)
            rows.append(row)
    return rows


def _bytes(tree, n_devices: int) -> float:
    """Per-device bytes of a sharded abstract tree (shard shape x itemsize)."""
    total = 0.0
    for leaf in jax.tree_util.tree_leaves(tree):
        shape = leaf.sharding.shard_shape(leaf.shape) if leaf.sharding is not None else leaf.shape
        total += float(np.prod(shape)) * np.dtype(leaf.dtype).itemsize
    return total


def format_memory(rows: list[dict]) -> str:
    out = [
        "| devices | mesh | batch (per device) | video_remat | state GB | temp GB | peak GB | fits 80 GB | compile s |"
    ]
    out.append("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        mesh = "x".join(f"{k}{v}" for k, v in r["mesh"].items() if v > 1) or "1"
        peak = f"{r['peak_gb']:.1f}" if "peak_gb" in r else "not compiled"
        temp = f"{r['temp_gb']:.1f}" if "temp_gb" in r else "-"
        fits = ("yes" if r["fits_80gb"] else "no") if "fits_80gb" in r else "-"
        comp = f"{r['compile_s']:.0f}" if "compile_s" in r else "-"
        out.append(
            f"| {r['n_devices']} | {mesh} | {r['batch_size']} ({r['per_device_batch']}) | {r['remat']} | "
            f"{r['state_gb']:.1f} | {temp} | {peak} | {fits} | {comp} |"
        )
    return "\n".join(out)
