"""The training loop: mesh, directly-sharded state, one jitted step, logging, checkpoints, resume.

``train(config, workdir, task)`` runs ``config.train.num_steps`` steps of ``task`` (see
:mod:`agra_jax.training.task`). Rerunning on the same workdir resumes from the latest complete
checkpoint (params, optimizer, RNG, non-finite counters and the data iterator), so a run killed at
any point continues with exactly the loss sequence of an uninterrupted run.
"""

from __future__ import annotations

import json
import logging
import os
import time
from typing import Any

import flax.linen as nn
import jax
import numpy as np
from jax.sharding import NamedSharding, PartitionSpec

from agra_jax.compile_cache import FAST_COMPILE
from agra_jax.config.errors import ConfigError
from agra_jax.data.config import DataError
from agra_jax.training import mesh as mesh_lib
from agra_jax.training.checkpoints import Checkpointer, PreemptionFlag
from agra_jax.training.metrics import MetricWriter, Progress, peak_memory_gb, peak_tflops_per_device, throughput
from agra_jax.training.multihost import StallWatchdog, barrier, step_timeout_s
from agra_jax.training.optim import make_optimizer, param_labels
from agra_jax.training.step import init_train_state, make_train_step

log = logging.getLogger("agra_jax.train")


class NonFiniteAbort(RuntimeError):
    """Too many consecutive non-finite steps."""


# Cheaper XLA compilation (LLVM optimisation off) for tests and CPU smoke runs: compiles several times
# faster, runs slower. ``train.fast_compile`` turns it on.


def compiler_options(config) -> dict | None:
    return FAST_COMPILE if config.train.fast_compile else None


def _rules(config) -> tuple:
    return tuple((name, tuple(axes) if isinstance(axes, list | tuple) else axes) for name, axes in config.mesh.rules)


def build_state_fns(task, config, mesh):
    """Abstract state, its shardings, labels, optimizer and the jitted init (creates sharded arrays). Nothing runs
    eagerly (the key is abstract too), so this also serves a compile-only mesh (``bench memory --topology``)."""
    rules = _rules(config)
    rng = jax.eval_shape(jax.random.PRNGKey, config.train.seed)
    abstract_params = jax.eval_shape(task.init_params, rng)
    labels = param_labels(mesh_lib.unbox(abstract_params), config.train.stage, task.freeze_backbone)
    tx, schedules = make_optimizer(config.optim, config.train.num_steps, labels)
    ema = config.train.ema_decay > 0

    def boxed_state(key):
        return init_train_state(task.init_params(key), tx, key, ema)

    abstract_boxed = jax.eval_shape(boxed_state, rng)
    with nn.logical_axis_rules(rules):
        state_shardings = nn.logical_to_mesh_sharding(nn.get_partition_spec(abstract_boxed), mesh, rules)
    state_shardings = mesh_lib.fit_to_shapes(mesh_lib.unbox(abstract_boxed), state_shardings)
    abstract_state = jax.tree_util.tree_map(
        lambda a, s: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=s), mesh_lib.unbox(abstract_boxed), state_shardings
    )
    init = jax.jit(
        lambda key: mesh_lib.unbox(boxed_state(key)),
        out_shardings=state_shardings,
        compiler_options=compiler_options(config),
    )
    return abstract_state, state_shardings, labels, tx, schedules, init


def _frozen_shardings(frozen, mesh, rules):
    specs = nn.get_partition_spec(frozen)
    return mesh_lib.fit_to_shapes(mesh_lib.unbox(frozen), nn.logical_to_mesh_sharding(specs, mesh, rules))


def donates_state() -> bool:
    """Whether the train step donates its input state on this backend: on accelerators yes (the update reuses the
    state's memory); on CPU no -- XLA:CPU then copies donated buffers inside the step (demo model on the 2-core
    CPU: 119 -> 105 ms per step at batch 8, 197 -> 185 ms at batch 16) and host memory is not what binds."""
    return jax.default_backend() != "cpu"


def jit_train_step(
    task, config, tx, labels, schedules, state_sh, frozen_sh, batch_sh, *, options=None, donate: bool | None = None
):
    """The one jitted train step (loop, AOT, benchmarks): explicit in/out shardings; the state donated when
    ``donate`` (default :func:`donates_state`; the AOT memory analysis of an accelerator topology passes True)."""
    step_fn = make_train_step(task.loss_fn, tx, labels, schedules, config.train.ema_decay)
    if donate is None:
        donate = donates_state()
    return jax.jit(
        step_fn,
        in_shardings=(state_sh, frozen_sh, batch_sh),
        out_shardings=(state_sh, None),
        donate_argnums=(0,) if donate else (),
        compiler_options=options,
    )


def _check_nonfinite(streak: jax.Array | None, step: int, max_nonfinite: int) -> None:
    if streak is not None and int(streak) >= max_nonfinite:
        raise NonFiniteAbort(
            f"{int(streak)} consecutive non-finite steps at step {step} (train.max_nonfinite={max_nonfinite})"
        )


def _next_batch(data_iter, step: int, data) -> dict[str, np.ndarray]:
    """The next local batch; an unreadable episode stops the run in one paragraph naming it and the fix."""
    try:
        return next(data_iter)
    except DataError as err:
        fix = (
            "data.skip_bad_episodes=True's start-up check (data.check_videos) passed it: repair or remove the episode"
            if data.get("skip_bad_episodes")
            else "--config.data.skip_bad_episodes=True checks every episode when the run starts and trains without the "
            "unreadable ones (counted as skipped_episodes in metrics.jsonl); or repair or remove the episode"
        )
        raise ConfigError(f"training stopped before step {step + 1}: {err}. {fix}.") from None


def global_batch(local: dict[str, np.ndarray], sharding: NamedSharding) -> dict[str, jax.Array]:
    """Assemble the global batch from each process's local slice (leading axis = batch)."""
    return {k: jax.make_array_from_process_local_data(sharding, np.asarray(v)) for k, v in local.items()}


def train(config, workdir: str, task) -> dict[str, Any]:
    """Run training; returns the last logged metrics (floats)."""
    os.makedirs(workdir, exist_ok=True)
    rules = _rules(config)
    mesh = mesh_lib.make_mesh((config.mesh.data, config.mesh.fsdp, config.mesh.tensor, config.mesh.context))
    batch_axes = ("data", "fsdp")
    n_batch_shards = mesh.shape["data"] * mesh.shape["fsdp"]
    if config.train.batch_size % n_batch_shards:
        raise ValueError(
            f"train.batch_size={config.train.batch_size} is not divisible by mesh.data x mesh.fsdp = {n_batch_shards}"
        )
    if config.train.batch_size % jax.process_count():
        raise ValueError(f"train.batch_size={config.train.batch_size} not divisible by {jax.process_count()} processes")
    local_batch = config.train.batch_size // jax.process_count()

    with jax.set_mesh(mesh), nn.logical_axis_rules(rules):
        abstract_state, state_shardings, labels, tx, schedules, init = build_state_fns(task, config, mesh)
        frozen_boxed = task.init_frozen()
        frozen_sh = _frozen_shardings(frozen_boxed, mesh, rules)
        frozen = jax.device_put(mesh_lib.unbox(frozen_boxed), frozen_sh)
        data_iter = task.data_iterator(local_batch, jax.process_index(), jax.process_count())

        barrier("state initialised")  # orbax's first sync follows: meet here, whoever compiled the init slower
        checkpointer = Checkpointer(
            os.path.join(workdir, "checkpoints"),
            keep_last=config.train.keep_last,
            keep_period=config.train.keep_period or None,
            async_save=config.train.async_checkpoint,
        )
        state, start = checkpointer.restore_intact(
            abstract_state, data_iterator=data_iter, resume_step=config.train.resume_step
        )
        if start is not None:
            log.info("resumed from %s/checkpoints/%d", workdir, start)
        else:
            state = init(jax.random.PRNGKey(config.train.seed))
            state = task.load_initial_params(state)
            start = 0

        batch_sharding = NamedSharding(mesh, PartitionSpec(batch_axes))
        jit_step = jit_train_step(
            task,
            config,
            tx,
            labels,
            schedules,
            state_shardings,
            frozen_sh,
            batch_sharding,
            options=compiler_options(config),
        )
        flops = task.flops_per_step(config.train.batch_size)
        peak = peak_tflops_per_device(config.train.peak_tflops)
        writer = MetricWriter(workdir, loggers=config.train.loggers, config=json.loads(config.to_json_best_effort()))
        writer.truncate_after(start)
        progress = Progress(config.train.num_steps, start)
        preempt = PreemptionFlag().install()
        stall = StallWatchdog(step_timeout_s(), enabled=jax.process_count() > 1)
        cfg_json = json.loads(config.to_json_best_effort())
        last: dict[str, Any] = {}
        step = start
        timer = time.perf_counter()
        steps_since_log = 0
        pending_streak = None
        try:
            while step < config.train.num_steps:
                if config.train.profile_start >= 0 and step == config.train.profile_start:
                    jax.profiler.start_trace(os.path.join(workdir, "profile"))
                batch = global_batch(_next_batch(data_iter, step, config.data), batch_sharding)
                if step == start and jax.process_count() > 1:
                    # Compile first, then meet: the first collective (gloo on CPU) must not wait on a
                    # peer that is still compiling.
                    jit_step = jit_step.lower(state, frozen, batch).compile()
                    barrier("train step compiled")
                stall.beat(f"train step {step + 1} (its collectives wait for every process)")
                if step == start:
                    log.info("compiling the train step (the first step waits for it; cached for the next run)")
                    t_first = time.perf_counter()
                state, metrics = jit_step(state, frozen, batch)
                if step == start:
                    log.info("train step compiled and dispatched in %.1f s", time.perf_counter() - t_first)
                step += 1
                # Every step, one step late: reading the previous step's streak does not stall dispatch.
                _check_nonfinite(pending_streak, step - 1, config.train.max_nonfinite)
                pending_streak = metrics["nonfinite_streak"]
                steps_since_log += 1
                if config.train.profile_start >= 0 and step == config.train.profile_start + config.train.profile_steps:
                    jax.profiler.stop_trace()
                if step % config.train.log_every == 0 or step == config.train.num_steps:
                    metrics = jax.device_get(metrics)
                    dt = (time.perf_counter() - timer) / steps_since_log
                    timer, steps_since_log = time.perf_counter(), 0
                    scalars = {k: float(np.asarray(v)) for k, v in metrics.items()}
                    scalars.setdefault("loss_video", None)  # not formed with the video DiT frozen
                    scalars.setdefault("loss_agra", None)
                    scalars["lr"] = scalars.get("lr_action", scalars.get("lr_video"))
                    scalars["step_time_s"] = dt
                    scalars.update(throughput(dt, config.train.batch_size, flops, jax.device_count(), peak))
                    scalars["peak_memory_gb"] = peak_memory_gb()
                    scalars["nonfinite_total"] = float(state.nonfinite_total)
                    scalars["skipped_episodes"] = task.stats.get("skipped_episodes", 0)
                    writer.write(step, scalars)
                    progress.update(step, f"loss {scalars['loss']:.4f}")
                    last = scalars
                stop = preempt.is_set() or step == config.train.stop_after
                if step % config.train.checkpoint_every == 0 or step == config.train.num_steps or stop:
                    checkpointer.save(
                        step,
                        state,
                        params=state.ema_params if state.ema_params is not None else state.params,
                        config=cfg_json,
                        stats=task.stats,
                        data_iterator=data_iter,
                        force=True,
                    )
                if stop:
                    log.warning("%s: checkpointed step %d, exiting", preempt.signal_name or "train.stop_after", step)
                    break
            _check_nonfinite(pending_streak, step, config.train.max_nonfinite)
        finally:
            stall.stop()
            checkpointer.close()
            writer.close()
            progress.close()
            preempt.uninstall()
        last["final_step"] = step
        return last
