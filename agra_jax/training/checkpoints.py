"""Orbax checkpoints: ``WORKDIR/checkpoints/<step>/`` with items

* ``state``  -- the full train state (step, fp32 params, optimizer state, EMA, RNG, guard counter);
* ``params`` -- inference parameters (the EMA when enabled, else the params) for export/eval;
* ``config`` -- the resolved training config (JSON);
* ``stats``  -- normalisation statistics (JSON asset used to un-normalise actions at inference);
* ``data``   -- the data iterator state (grain; one JSON per process).

Saves are asynchronous and atomic: orbax writes into a temporary directory and renames it on
commit, so a save interrupted by ``kill -9`` is never listed and never restored.
``restore`` targets abstract arrays carrying shardings, so a checkpoint restores onto any mesh.

Replicated arrays: orbax splits each one's write across its replicas ("replica-parallel"), which
compiles slicing programs per array on the first save (~60 ms each on CPU: a 25 s stall for the tiny
model's ~400 arrays on 8 devices). Only arrays whose per-replica slice is at least
``REPLICA_PARALLEL_MIN_SLICE_BYTES`` are split; smaller ones are written whole by one replica.
"""

from __future__ import annotations

import json
import os
import signal
import threading
from collections.abc import Mapping
from typing import Any

import jax
import orbax.checkpoint as ocp
from orbax.checkpoint import type_handlers
from orbax.checkpoint._src.serialization.type_handler_registry import GLOBAL_TYPE_HANDLER_REGISTRY

from agra_jax.training.multihost import any_process_flagged, iterator_state_from_other_count

REPLICA_PARALLEL_MIN_SLICE_BYTES = 1 << 20
# The ``stats`` item's format: the policy assets (vocabulary, shapes, per-embodiment normalisation).
ASSETS_FORMAT = "agra_jax.policy_assets/1"


def _register_array_handler() -> None:
    """jax.Array saves split across replicas only for slices >= ``REPLICA_PARALLEL_MIN_SLICE_BYTES``."""
    handler = type_handlers.ArrayHandler(min_slice_bytes_for_replica_parallel=REPLICA_PARALLEL_MIN_SLICE_BYTES)
    # the public register_type_handler logs a warning on every intended override; the registry's own add can say so
    GLOBAL_TYPE_HANDLER_REGISTRY.add(jax.Array, handler, override=True, ignore_warnings=True)


def _json_safe(tree: Any) -> Any:
    return json.loads(json.dumps(tree, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o)))


class Checkpointer:
    """Thin wrapper over ``ocp.CheckpointManager`` with the items above."""

    def __init__(
        self,
        directory: str,
        *,
        keep_last: int = 3,
        keep_period: int | None = None,
        save_every: int = 1000,
        async_save: bool = True,
    ):
        self.directory = os.path.abspath(directory)
        _register_array_handler()
        options = ocp.CheckpointManagerOptions(
            max_to_keep=keep_last,
            keep_period=keep_period,
            save_interval_steps=1,  # the training loop decides when to save
            enable_async_checkpointing=async_save,
            create=True,
        )
        self.save_every = save_every
        self.manager = ocp.CheckpointManager(self.directory, options=options)

    def latest_step(self) -> int | None:
        return self.manager.latest_step()

    def all_steps(self) -> list[int]:
        return list(self.manager.all_steps())

    def save(
        self,
        step: int,
        state: Any,
        *,
        params: Any,
        config: Mapping,
        stats: Mapping | None = None,
        data_iterator: Any = None,
        force: bool = False,
    ) -> bool:
        import grain  # heavy: only when a data iterator is checkpointed

        items = {
            "state": ocp.args.StandardSave(state),
            "params": ocp.args.StandardSave(params),
            "config": ocp.args.JsonSave(_json_safe(dict(config))),
            "stats": ocp.args.JsonSave(_json_safe(dict(stats or {}))),
        }
        if data_iterator is not None:
            items["data"] = grain.checkpoint.CheckpointSave(data_iterator)
        return self.manager.save(step, args=ocp.args.Composite(**items), force=force)

    def restore(self, step: int | None, abstract_state: Any, *, data_iterator: Any = None) -> tuple[Any, dict]:
        """Restore ``state`` onto the shardings of ``abstract_state``; restores the iterator in place."""
        import grain  # heavy: only when a data iterator is checkpointed

        step = self.latest_step() if step is None else step
        if step is None:
            raise FileNotFoundError(f"no complete checkpoint in {self.directory}")
        items = {"state": ocp.args.StandardRestore(abstract_state), "config": ocp.args.JsonRestore()}
        moved = None  # the iterator state of a checkpoint written by another process count
        if data_iterator is not None and self._has_item(step, "data"):
            data_dir = os.path.join(self.directory, str(step), "data")
            moved = iterator_state_from_other_count(data_dir, jax.process_index(), jax.process_count())
            if moved is None:
                items["data"] = grain.checkpoint.CheckpointRestore(data_iterator)
        restored = self.manager.restore(step, args=ocp.args.Composite(**items))
        if moved is not None:  # as grain's handler does: dict state for its iterators, bytes for wrappers
            native = isinstance(data_iterator, grain.DatasetIterator)
            data_iterator.set_state(json.loads(moved) if native else moved.encode())
            data_iterator.start_prefetch()
        return restored["state"], dict(restored["config"])

    def _has_item(self, step: int, name: str) -> bool:
        return os.path.isdir(os.path.join(self.directory, str(step), name))

    def wait(self) -> None:
        self.manager.wait_until_finished()

    def close(self) -> None:
        self.manager.wait_until_finished()
        self.manager.close()


def restore_params(checkpoint_dir: str, abstract_params: Any | None = None) -> tuple[Any, dict, dict]:
    """Load ``(params, config, stats)`` from one step directory ``.../checkpoints/<step>`` in this process.

    Works for checkpoints written by sharded multi-device or multi-process runs: without
    ``abstract_params`` the arrays come back as host-local numpy-backed arrays on one device.
    Local by design: no barrier or collective with other processes (orbax's active processes are this one),
    so one process of a multi-process job may call it alone (evaluation after training).
    """
    checkpoint_dir = os.path.abspath(checkpoint_dir)
    if not os.path.isdir(os.path.join(checkpoint_dir, "params")):
        raise FileNotFoundError(f"{checkpoint_dir} is not a checkpoint step directory (no 'params' item)")
    this_process = ocp.options.MultiprocessingOptions(
        primary_host=jax.process_index(), active_processes={jax.process_index()}
    )
    checkpointer = ocp.StandardCheckpointer(multiprocessing_options=this_process)
    if abstract_params is None:
        meta = checkpointer.metadata(os.path.join(checkpoint_dir, "params"))
        tree = getattr(meta, "item_metadata", meta)
        tree = getattr(tree, "tree", tree)
        device = (jax.local_devices(backend="cpu") or jax.local_devices())[0]
        sharding = jax.sharding.SingleDeviceSharding(device)
        abstract_params = jax.tree_util.tree_map(
            lambda m: jax.ShapeDtypeStruct(m.shape, m.dtype, sharding=sharding), tree
        )
    params = checkpointer.restore(os.path.join(checkpoint_dir, "params"), abstract_params)
    with open(os.path.join(checkpoint_dir, "config", "metadata")) as fh:
        config = json.load(fh)
    stats_path = os.path.join(checkpoint_dir, "stats", "metadata")
    stats = json.load(open(stats_path)) if os.path.exists(stats_path) else {}
    return params, config, stats


class PreemptionFlag:
    """Set by SIGTERM/SIGINT; the loop checkpoints and exits at the next step boundary."""

    def __init__(self):
        self._event = threading.Event()
        self.signal_name: str | None = None
        self._checks = 0
        self._previous = {}

    def install(self) -> PreemptionFlag:
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGTERM, signal.SIGINT):
                self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum, _frame):
        self.signal_name = signal.Signals(signum).name
        self._event.set()

    def uninstall(self) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)

    def is_set(self) -> bool:
        """Whether any process was signalled, agreed by all (call once per step on every process): a SIGTERM
        to one process stops every process at the same step; ``signal_name`` then names it and the process."""
        self._checks += 1
        agreed = any_process_flagged(self.signal_name if self._event.is_set() else None, self._checks)
        if agreed is not None and jax.process_count() > 1:
            self.signal_name = agreed
        return agreed is not None
