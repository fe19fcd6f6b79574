"""Per-device memory of a config's train step, ahead of time (no allocation), explained term by term.

``bench_memory(config, remat=...)`` builds the step of :class:`agra_jax.bench.train.StepSetup` (the task on
synthetic inputs, every input a sharded ``jax.ShapeDtypeStruct`` on a mesh over the visible devices, the state
donated) for each ``model.video_remat`` policy, compiles it and reports ``compiled.memory_analysis()``
(argument / output / aliased / temporary bytes and the peak, :func:`~agra_jax.bench.train.memory_figures`) beside the
analytic budget of :mod:`agra_jax.bench.budget` and, with ``buffers`` > 0, the largest buffers of the compiled
step from XLA's buffer assignment (:mod:`agra_jax.bench.hlo_buffers`; a second compile is served by the persistent
cache, its buffers read back from beside it: ``buffers["cached"]``).
Without an accelerator the topology is mocked with fake CPU devices (``--xla_force_host_platform_device_count``,
set by ``python -m agra_jax.bench memory`` before jax is imported): the SPMD partitioning and buffer assignment
are XLA's, but XLA:CPU keeps fp32 copies of bf16 values and materialises attention (no cuDNN), so its figures
bound a GPU's from above.
"""

from __future__ import annotations

import copy
import tempfile
import time
from typing import Any

import jax

from agra_jax.bench.budget import format_budget, memory_budget, tree_bytes
from agra_jax.bench.collectives import collectives as collectives_of
from agra_jax.bench.collectives import format_collectives, summarize, time_bounds
from agra_jax.bench.hlo_buffers import compile_explained, format_buffers
from agra_jax.bench.topology import hbm_gb, ici_gb_s, libtpu_compile_report, peak_tflops, topology_devices
from agra_jax.bench.train import StepSetup, memory_figures
from agra_jax.config.errors import ConfigError
from agra_jax.models.layers import resolve_auto
from agra_jax.training.mesh import mesh_shape

H100_GB = 80.0


def attention_kind(config) -> str:
    """What ``model.attention_impl`` resolves to for the mesh being compiled for (``layers.resolve_auto``)."""
    impl = config.model.attention_impl
    if impl == "auto":
        return resolve_auto(config.model.video_dtype in ("bfloat16", "float16"))
    return impl


def topology_mesh_devices(config, name: str, *, check_batch: bool = True) -> list:
    """The devices of TPU topology ``name``, checked against the config's mesh and batch: the mesh's ``-1`` axis
    takes the chips the others leave, a mesh that does not fill the chips exactly, or a batch it does not divide,
    is refused in one line naming both (:class:`ConfigError`)."""
    devices = topology_devices(name)
    sizes = (config.mesh.data, config.mesh.fsdp, config.mesh.tensor, config.mesh.context)
    axes = "mesh.data x fsdp x tensor x context"
    try:
        shape = mesh_shape(sizes, len(devices))
    except ValueError as err:
        raise ConfigError(f"{axes} = {sizes} does not fit the {len(devices)} chips of {name} ({err})") from None
    batch_shards = shape[0] * shape[1]
    if check_batch and config.train.batch_size % batch_shards:
        raise ConfigError(
            f"train.batch_size={config.train.batch_size} is not divisible by mesh.data x mesh.fsdp = {batch_shards} "
            f"(mesh {shape} on the {len(devices)} chips of {name})"
        )
    return devices


def bench_memory(
    config,
    *,
    remat: tuple[str, ...] | None = None,
    per_device_batch: int | None = None,
    compile: bool = True,
    buffers: int = 8,
    workdir: str | None = None,
    compile_options: dict | None = None,
    topology: str | None = None,
    collectives: bool = False,
) -> list[dict[str, Any]]:
    """One row per video remat policy (default: the config's own) of the step ``agra_jax.train`` runs (the same
    :func:`~agra_jax.training.loop.jit_train_step`, abstract inputs, the state donated), compiled for the visible
    devices, or with ``topology`` for that TPU topology by libtpu from this host (:mod:`agra_jax.bench.topology`).
    Global batch: ``per_device_batch`` x the batch shards of the mesh if given, else ``train.batch_size``.

    Row: ``{"topology", "chips", "n_devices", "mesh", "remat", "head_remat", "attention", "batch_size",
    "per_device_batch", "lower_s", "state_gb", "budget", "hbm_gb", ["compile_s", "argument_gb", "output_gb",
    "alias_gb", "temp_gb", "peak_gb", "fits", "buffers"]}`` (GB per device; ``buffers``: the
    ``buffers`` largest of the compiled program's buffer assignment; with ``collectives`` (a topology): every
    collective of the compiled program per step and chip, by mesh axis, and the time bounds they imply
    (:mod:`agra_jax.bench.collectives`); ``hbm_gb``: the chip's memory, an H100's
    80 GB without a topology; ``fits``: ``peak_gb <= hbm_gb``)."""
    rows = []
    config = copy.deepcopy(config)
    remat = tuple(remat) if remat else (config.model.video_remat,)
    # with per_device_batch the global batch is derived from the mesh, so only the mesh is checked
    devices = topology_mesh_devices(config, topology, check_batch=not per_device_batch) if topology else None
    hbm = hbm_gb(topology) if topology else H100_GB
    with tempfile.TemporaryDirectory() as tmp:
        workdir = workdir or tmp
        for policy in remat:
            with config.unlocked():
                config.model.video_remat = policy
                if per_device_batch:
                    config.train.batch_size = per_device_batch * _batch_shards(config, devices)
            setup = StepSetup(config, workdir, donate=True, devices=devices)
            with setup.context():
                attention = attention_kind(config)
            t0 = time.perf_counter()
            lowered = setup.lower()
            row: dict[str, Any] = {
                "topology": topology,
                "chips": int(setup.mesh.devices.size),
                "n_devices": int(setup.mesh.devices.size),
                "mesh": dict(setup.mesh.shape),
                "remat": policy,
                "head_remat": config.model.head_remat,
                "attention": attention,
                "batch_size": int(config.train.batch_size),
                "per_device_batch": int(config.train.batch_size) // setup.n_batch_shards,
                "lower_s": time.perf_counter() - t0,
                "hbm_gb": hbm,
            }
            budget = memory_budget(
                setup.task,
                config,
                setup.abstract_state,
                setup.frozen,
                per_device_batch=row["per_device_batch"],
                n_devices=row["n_devices"],
                attention=attention,
            )
            row["state_gb"] = tree_bytes(setup.abstract_state) / 1e9
            row["budget"] = budget
            if compile:
                t0, started = time.perf_counter(), time.time()
                if buffers:
                    compiled, row["buffers"] = compile_explained(
                        lowered, compile_options, n=buffers, target=topology or ""
                    )
                else:
                    compiled = lowered.compile(compile_options)
                row["compile_s"] = time.perf_counter() - t0
                row.update(memory_figures(compiled))
                row["fits"] = row["peak_gb"] <= hbm
                if topology:
                    row["libtpu"] = libtpu_compile_report(since=started)
                if collectives and topology:
                    row["collectives"] = collective_report(compiled, setup, topology)
            rows.append(row)
    return rows


def collective_report(compiled, setup: StepSetup, topology: str) -> dict[str, Any]:
    """The compiled step's collectives (:func:`agra_jax.bench.collectives.summarize`) and the lower bounds on a
    step's communication and compute time with the chip's ICI bandwidth and bf16 peak."""
    summary = summarize(collectives_of(compiled.as_text(), dict(setup.mesh.shape)))
    flops = setup.task.flops_per_step(int(setup.config.train.batch_size)) / setup.mesh.devices.size
    summary["bounds"] = time_bounds(summary, flops, peak_tflops(topology), ici_gb_s(topology))
    return summary


def _batch_shards(config, devices) -> int:
    """``mesh.data x mesh.fsdp`` once the ``-1`` axis is resolved (``make_mesh``: over all devices with a -1,
    else the first ``prod(sizes)``)."""
    sizes = (config.mesh.data, config.mesh.fsdp, config.mesh.tensor, config.mesh.context)
    n = len(devices) if devices is not None else jax.device_count()
    shape = mesh_shape(sizes, n) if -1 in sizes else sizes
    return int(shape[0] * shape[1])


def format_memory(rows: list[dict]) -> str:
    out = [
        "| devices | mesh | batch (per device) | video / head remat | attention | state GB | analytic GB | temp GB "
        "| peak GB | fits | compile s |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        mesh = "x".join(f"{k}{v}" for k, v in r["mesh"].items() if v > 1) or "1"
        where = f"{r['topology']} ({r['chips']} chips)" if r.get("topology") else str(r["n_devices"])
        peak = f"{r['peak_gb']:.1f}" if "peak_gb" in r else "not compiled"
        temp = f"{r['temp_gb']:.1f}" if "temp_gb" in r else "-"
        fits = (f"{'yes' if r['fits'] else 'no'} ({r['hbm_gb']:.0f} GB)") if "fits" in r else "-"
        comp = f"{r['compile_s']:.0f}" if "compile_s" in r else "-"
        out.append(
            f"| {where} | {mesh} | {r['batch_size']} ({r['per_device_batch']}) | {r['remat']} / {r['head_remat']} "
            f"| {r['attention']} | {r['state_gb']:.1f} | {r['budget']['total_gb']:.1f} | {temp} | {peak} | {fits} "
            f"| {comp} |"
        )
    for r in rows:
        out += ["", f"## video remat {r['remat']}, head remat {r['head_remat']}: analytic budget"]
        out.append(format_budget(r["budget"], r.get("peak_gb")))
        if r.get("libtpu"):
            stages = ", ".join(f"{k} {v:.0f} s" for k, v in r["libtpu"]["stages_s"].items())
            hbm = r["libtpu"].get("hbm_total_gb")
            out += [
                "",
                f"libtpu: {stages}" + (f"; total HBM >= {hbm:.1f} GB per chip (its own account)" if hbm else ""),
            ]
        if "buffers" in r:
            out += ["", format_buffers(r["buffers"])]
        if "collectives" in r:
            out += [
                "",
                "collectives per step per chip:",
                format_collectives(r["collectives"], r["collectives"]["bounds"]),
            ]
    return "\n".join(out)
