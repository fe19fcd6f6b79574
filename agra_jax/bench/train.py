"""Train-step benchmark for any training config on the default backend, on synthetic inputs.

``bench_train(config)`` builds the config's task as ``agra_jax.training.loop.train`` does (mesh, directly
sharded state, frozen VAE / target encoder / text table, the jitted ``make_train_step``, the state donated off
CPU: ``loop.donates_state``) but on random batches of the loader's shapes (:mod:`agra_jax.bench.synthetic`).
The step is AOT-compiled from abstract inputs first (``compile_s``), so its per-device memory
(``compiled.memory_analysis()``) is known before any parameter is allocated: with ``memory_limit_gb`` a step
that would not fit raises :class:`DoesNotFit` at that point. Then the state and frozen weights are filled with
zeros (:func:`~agra_jax.bench.synthetic.zero_arrays`: step time and memory do not depend on the values, and the
model's random initialisation need not compile; the loss is the zero model's) and ``iters`` steps are timed
after ``warmup`` untimed ones, each ended by ``jax.block_until_ready`` on the new state and metrics.
Reported: median and p90 step time, samples/s, analytic TFLOP per step (``task.flops_per_step``: matmul FLOPs,
3x forward for trained parts, 1x for frozen encoders, remat recomputation not counted) and TFLOP/s per device
with MFU against ``PEAK_TFLOPS`` of the device kind, the compiler's memory figures and the device's peak.
"""

from __future__ import annotations

import contextlib
import logging
import os
import tempfile
import time
from typing import Any

import flax.linen as nn
import jax
import numpy as np
from jax.sharding import NamedSharding, PartitionSpec

from agra_jax.bench.common import time_calls
from agra_jax.bench.hlo_buffers import compile_explained
from agra_jax.bench.synthetic import random_batch, synthetic_task, zero_arrays
from agra_jax.training import mesh as mesh_lib
from agra_jax.training.aot import abstract_batch
from agra_jax.training.frozen import init_frozen
from agra_jax.training.loop import (
    _frozen_shardings,
    _rules,
    build_state_fns,
    compiler_options,
    global_batch,
    jit_train_step,
)
from agra_jax.training.metrics import peak_memory_gb, peak_tflops_per_device, throughput


class DoesNotFit(RuntimeError):
    """The compiled step needs more memory per device than the limit; ``.peak_gb`` holds the figure."""

    def __init__(self, peak_gb: float, limit_gb: float):
        super().__init__(f"compiled train step needs {peak_gb:.1f} GB per device, limit {limit_gb:.1f} GB")
        self.peak_gb, self.limit_gb = peak_gb, limit_gb


def _abstract(tree, shardings):
    return jax.tree_util.tree_map(lambda a, s: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=s), tree, shardings)


class StepSetup:
    """The jitted train step of ``config`` with abstract, sharded inputs (nothing allocated).

    ``task``, ``mesh``, ``rules``, ``jitted``, ``abstract_state``, ``frozen`` (abstract), ``batch`` (abstract),
    ``frozen_sh``, ``batch_sh``, ``n_batch_shards``. Use inside ``with setup.context():`` (mesh and logical axis
    rules). ``like``: a setup of the same model, optimizer and mesh (another batch size or remat policy) whose
    state and frozen shapes are reused instead of tracing the model's initialisation again. ``devices``: the
    mesh's devices (default: all visible), e.g. a TPU topology's compile-only devices (:mod:`agra_jax.bench.topology`).
    """

    def __init__(
        self, config, workdir: str, *, donate: bool | None = None, like: StepSetup | None = None, devices=None
    ):
        self.task = synthetic_task(config, workdir)
        self.config = config = self.task.config  # the synthetic copy (data and text replaced)
        self.rules = _rules(config)
        sizes = (config.mesh.data, config.mesh.fsdp, config.mesh.tensor, config.mesh.context)
        self.mesh = mesh_lib.make_mesh(sizes, devices=devices)
        self.n_batch_shards = self.mesh.shape["data"] * self.mesh.shape["fsdp"]
        b = int(config.train.batch_size)
        if b % self.n_batch_shards:
            raise ValueError(f"train.batch_size={b} is not divisible by mesh.data x mesh.fsdp = {self.n_batch_shards}")
        with self.context():
            if like is None:
                self.abstract_state, *self._state_fns, _ = build_state_fns(self.task, config, self.mesh)
                with _quiet("agra_jax.train"):  # shapes only: "randomly initialised" does not apply to zeros
                    frozen_boxed = jax.eval_shape(lambda: init_frozen(self.task))
                self.frozen_sh = _frozen_shardings(frozen_boxed, self.mesh, self.rules)
                self.frozen = _abstract(mesh_lib.unbox(frozen_boxed), self.frozen_sh)
            else:
                self.abstract_state, self._state_fns = like.abstract_state, like._state_fns
                self.frozen, self.frozen_sh = like.frozen, like.frozen_sh
            state_sh, labels, tx, schedules = self._state_fns
            self.batch_sh = NamedSharding(self.mesh, PartitionSpec(("data", "fsdp")))
            self.batch = {
                k: jax.ShapeDtypeStruct(v.shape, v.dtype, sharding=self.batch_sh)
                for k, v in abstract_batch(self.task, b).items()
            }
            self.jitted = jit_train_step(
                self.task, config, tx, labels, schedules, state_sh, self.frozen_sh, self.batch_sh, donate=donate
            )

    @contextlib.contextmanager
    def context(self):
        with jax.set_mesh(self.mesh), nn.logical_axis_rules(self.rules):
            yield

    def lower(self):
        with self.context():
            return self.jitted.lower(self.abstract_state, self.frozen, self.batch)


@contextlib.contextmanager
def _quiet(logger: str):
    log = logging.getLogger(logger)
    level = log.level
    log.setLevel(logging.ERROR)
    try:
        yield
    finally:
        log.setLevel(level)


def memory_figures(compiled) -> dict[str, float] | None:
    """Per-device GB of a compiled step: argument, output, alias (donated), temp, and the peak.

    ``peak_gb``: the compiler's own peak (``peak_memory_in_bytes``) where the backend reports one (libtpu does: on
    the real joint step for v5p-64 38.9 GB, which its log's "Total hbm usage" confirms, 38.4 GB), else
    ``sum_gb = argument + output - alias + temp``, which bounds it from above (60.7 GB there: libtpu's
    ``temp_size`` is not the live peak)."""
    mem = compiled.memory_analysis()
    if mem is None:
        return None
    gb = {
        "argument_gb": mem.argument_size_in_bytes / 1e9,
        "output_gb": mem.output_size_in_bytes / 1e9,
        "alias_gb": mem.alias_size_in_bytes / 1e9,
        "temp_gb": mem.temp_size_in_bytes / 1e9,
    }
    gb["sum_gb"] = gb["argument_gb"] + gb["output_gb"] - gb["alias_gb"] + gb["temp_gb"]
    peak = getattr(mem, "peak_memory_in_bytes", 0)
    gb["peak_gb"] = peak / 1e9 if peak else gb["sum_gb"]
    gb["peak_source"] = "compiler" if peak else "sum"
    return gb


def bench_train(
    config,
    *,
    workdir: str | None = None,
    warmup: int = 2,
    iters: int = 5,
    compile_options: dict | None = None,
    memory_limit_gb: float | None = None,
    buffers: int = 0,
    like: StepSetup | None = None,
) -> dict[str, Any]:
    """Time ``config``'s train step; returns step timing, throughput, FLOPs/MFU and memory (see the module doc).

    ``compile_options`` go to XLA (default: the training loop's, fast with ``train.fast_compile``). Raises
    :class:`DoesNotFit` (before allocating) when the compiled step's peak exceeds ``memory_limit_gb``.
    ``buffers`` > 0: ``result["buffers"]`` lists that many largest buffers of the compiled step
    (:func:`agra_jax.bench.hlo_buffers.compile_explained`, cache allowed). ``like``: see :class:`StepSetup`.
    """
    with tempfile.TemporaryDirectory() as tmp:
        workdir = workdir or tmp
        os.makedirs(workdir, exist_ok=True)
        setup = StepSetup(config, workdir, like=like)
        task, b = setup.task, int(config.train.batch_size)
        compile_options = compiler_options(config) if compile_options is None else compile_options
        t0 = time.perf_counter()
        lowered = setup.lower()
        lower_s = time.perf_counter() - t0
        if buffers:
            compiled, top = compile_explained(lowered, compile_options, n=buffers, fresh=False)
        else:
            compiled, top = lowered.compile(compile_options), None
        compile_s = time.perf_counter() - t0 - lower_s
        mem = memory_figures(compiled)
        if memory_limit_gb is not None and mem is not None and mem["peak_gb"] > memory_limit_gb:
            raise DoesNotFit(mem["peak_gb"], memory_limit_gb)
        with setup.context():
            t0 = time.perf_counter()
            state, frozen = zero_arrays((setup.abstract_state, setup.frozen))
            batch = global_batch(random_batch(task, b, np.random.default_rng(config.train.seed)), setup.batch_sh)
            jax.block_until_ready((state, frozen, batch))
            init_s = time.perf_counter() - t0
            holder = {"state": state}
            del state

            def run() -> None:
                holder["state"], metrics = compiled(holder["state"], frozen, batch)
                jax.block_until_ready((holder["state"], metrics))

            timing = time_calls(run, warmup=warmup, iters=iters)
            holder["state"], metrics = compiled(holder["state"], frozen, batch)
            loss = float(jax.device_get(metrics["loss"]))
    n_dev = setup.mesh.devices.size  # the mesh may use fewer than all devices
    flops = task.flops_per_step(b)
    peak = peak_tflops_per_device(config.train.peak_tflops)
    return {
        "config": config.name,
        "backend": jax.default_backend(),
        "device_kind": jax.devices()[0].device_kind,
        "n_devices": n_dev,
        "batch_size": b,
        "per_device_batch": b // setup.n_batch_shards,
        "video_remat": config.model.video_remat,
        "head_remat": config.model.head_remat,
        "latent_grid": tuple(task.latent_grid),
        "lower_s": lower_s,
        "compile_s": compile_s,
        "init_s": init_s,
        "step": timing,
        "loss": loss,
        "peak_tflops": peak,
        "compiled_memory": mem,
        "buffers": top,
        "temp_gb": None if mem is None else mem["temp_gb"],
        "peak_memory_gb": peak_memory_gb(),
        **throughput(timing["median_s"], b, flops, n_dev, peak),
    }


def format_train(r: dict) -> str:
    s = r["step"]
    mfu = "n/a (no peak for this device kind)" if r["mfu"] is None else f"{100 * r['mfu']:.1f} %"
    lines = [
        f"config {r['config']} on {r['n_devices']} x {r['device_kind']} ({r['backend']}), global batch "
        f"{r['batch_size']} ({r['per_device_batch']} per device), latent grid {r['latent_grid']}, remat video "
        f"{r['video_remat']} / head {r['head_remat']}",
        f"lower {r['lower_s']:.1f} s, compile {r['compile_s']:.1f} s, init {r['init_s']:.1f} s",
        f"step time: {s['median_s'] * 1e3:.1f} ms median, p90 {s['p90_s'] * 1e3:.1f} ms of {len(s['times'])} "
        f"(min {s['min_s'] * 1e3:.1f} ms), loss {r['loss']:.4f}",
        f"samples/s: {r['samples_per_s']:.2f}",
        f"TFLOP/step (analytic): {r['tflop_per_step']:.4g}; TFLOP/s/device: {r['tflops_per_device']:.4g}; MFU: {mfu}",
    ]
    if r["compiled_memory"] is not None:
        m = r["compiled_memory"]
        lines.append(
            f"compiled memory per device: peak {m['peak_gb']:.2f} GB (temp {m['temp_gb']:.2f}); device peak in use: "
            f"{r['peak_memory_gb']}"
        )
    return "\n".join(lines)
