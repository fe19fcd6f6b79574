"""Orbax checkpoints: ``WORKDIR/checkpoints/<step>/`` with items

* ``state``  -- the full train state (step, fp32 params, optimizer state, EMA, RNG, guard counter);
* ``params`` -- inference parameters (the EMA when enabled, else the params) for export/eval;
* ``config`` -- the resolved training config (JSON);
* ``stats``  -- normalisation statistics (JSON asset used to un-normalise actions at inference);
* ``data``   -- the data iterator state (grain; one JSON per process).

plus ``checksums/process_<i>.json`` (a CRC32 per array shard, :mod:`agra_jax.training.integrity`).

Saves are asynchronous and atomic: orbax writes into ``<step>.orbax-checkpoint-tmp-*`` and renames it on
commit, so a save interrupted by ``kill -9`` is never listed; the next start removes it. ``restore`` targets
abstract arrays carrying shardings, so a checkpoint restores onto any mesh.

Faults (docs/reliability.md): a step whose items fail to read or whose checksums differ is moved aside as
``<step>.corrupt`` and the run resumes from the newest intact one (:meth:`Checkpointer.restore_intact`);
``train.resume_step=N`` moves newer steps aside as ``<step>.superseded``; nothing is deleted. Several processes:
each reads and checks what it holds, in itself (no orbax barrier a failed read could leave the others waiting
in), then all agree on the verdict (the first process that found a fault names it) and process 0 alone renames.
Before each save the free space is compared with one checkpoint's size; a full disk stops the run with
:class:`DiskFullError`.

Replicated arrays: orbax splits each one's write across its replicas ("replica-parallel"), which
compiles slicing programs per array on the first save (~60 ms each on CPU: a 25 s stall for the tiny
model's ~400 arrays on 8 devices). Only arrays whose per-replica slice is at least
``REPLICA_PARALLEL_MIN_SLICE_BYTES`` are split; smaller ones are written whole by one replica.
"""

from __future__ import annotations

import contextlib
import errno
import json
import logging
import os
import shutil
import signal
import threading
import time
from collections.abc import Mapping
from typing import Any

import jax
import orbax.checkpoint as ocp
from etils import epath
from orbax.checkpoint import type_handlers
from orbax.checkpoint._src.serialization.type_handler_registry import GLOBAL_TYPE_HANDLER_REGISTRY

from agra_jax.config.errors import ConfigError, FaultError
from agra_jax.training import integrity
from agra_jax.training.multihost import any_process_flagged, barrier, iterator_state_from_other_count

log = logging.getLogger("agra_jax.train")

REPLICA_PARALLEL_MIN_SLICE_BYTES = 1 << 20
# The ``stats`` item's format: the policy assets (vocabulary, shapes, per-embodiment normalisation).
ASSETS_FORMAT = "agra_jax.policy_assets/1"
TMP_SUFFIX = ".orbax-checkpoint-tmp"  # orbax's name for a step directory not yet committed


class CorruptCheckpointError(FaultError):
    """A checkpoint step that fails to read or whose checksums differ; names the step, the item and the file."""

    def __init__(self, step_dir: str, item: str, path: str, detail: str):
        self.step_dir, self.item, self.path = step_dir, item, path
        super().__init__(f"checkpoint {step_dir}: item {item!r} is unreadable or corrupt ({path}): {detail}")


class DiskFullError(FaultError):
    """No space left while writing a checkpoint (the message says which step, the last complete one, the size)."""


def _register_array_handler() -> None:
    """jax.Array saves split across replicas only for slices >= ``REPLICA_PARALLEL_MIN_SLICE_BYTES``."""
    handler = type_handlers.ArrayHandler(min_slice_bytes_for_replica_parallel=REPLICA_PARALLEL_MIN_SLICE_BYTES)
    # the public register_type_handler logs a warning on every intended override; the registry's own add can say so
    GLOBAL_TYPE_HANDLER_REGISTRY.add(jax.Array, handler, override=True, ignore_warnings=True)


def _json_safe(tree: Any) -> Any:
    return json.loads(json.dumps(tree, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o)))


def _tree_bytes(tree: Any) -> int:
    return sum(leaf.nbytes for leaf in jax.tree_util.tree_leaves(tree) if hasattr(leaf, "nbytes"))


def dir_bytes(path: str) -> int:
    return sum(os.path.getsize(os.path.join(d, f)) for d, _, files in os.walk(path) for f in files)


def _mb(n: float) -> str:
    return f"{n / 1e6:.1f} MB"


def _is_enospc(err: BaseException) -> bool:
    seen = set()
    while err is not None and id(err) not in seen:
        seen.add(id(err))
        if getattr(err, "errno", None) == errno.ENOSPC or "No space left on device" in str(err):
            return True
        err = err.__cause__ or err.__context__
    return False


def _root_cause(err: BaseException, limit: int = 400) -> str:
    """The innermost error of ``err``'s chain on one line (tensorstore's reason, not orbax's spec dump)."""
    while err.__cause__ is not None:
        err = err.__cause__
    text = " ".join(str(err).split())
    return f"{type(err).__name__}: {text[:limit]}{'...' if len(text) > limit else ''}"


def _failing_file(err: BaseException, item_dir: str) -> str:
    """The file under ``item_dir`` a read error names (tensorstore quotes it), else the item directory."""
    text = str(err)
    for name in sorted(set(text.split('"')) | set(text.split("'")), key=len, reverse=True):
        if name.startswith(item_dir) and os.path.isfile(name):
            return name
    return item_dir


class Checkpointer:
    """``ocp.CheckpointManager`` with the items above, checksums, corrupt-step fallback and disk checks."""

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
        if jax.process_index() == 0:
            self._remove_partial_saves()
        options = ocp.CheckpointManagerOptions(
            max_to_keep=keep_last,
            keep_period=keep_period,
            save_interval_steps=1,  # the training loop decides when to save
            enable_async_checkpointing=async_save,
            create=True,
        )
        self.save_every = save_every
        self.manager = ocp.CheckpointManager(self.directory, options=options)
        self._writer: threading.Thread | None = None  # hashes the last save's shards, writes them after commit
        self._committing: int | None = None  # the step of an asynchronous save in flight
        self._saved = threading.Event()

    def _remove_partial_saves(self) -> None:
        if not os.path.isdir(self.directory):
            return
        for name in sorted(os.listdir(self.directory)):
            if TMP_SUFFIX in name:
                path = os.path.join(self.directory, name)
                shutil.rmtree(path, ignore_errors=True)
                log.warning("removed %s: a checkpoint save that never committed (killed or out of space)", path)

    def latest_step(self) -> int | None:
        return self.manager.latest_step()

    def all_steps(self) -> list[int]:
        return sorted(self.manager.all_steps())

    def step_dir(self, step: int) -> str:
        return os.path.join(self.directory, str(step))

    # ------------------------------------------------------------------ save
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

        self._finish_save()
        self._check_free_space(step, _tree_bytes(state) + _tree_bytes(params))
        items = {
            "state": ocp.args.StandardSave(state),
            "params": ocp.args.StandardSave(params),
            "config": ocp.args.JsonSave(_json_safe(dict(config))),
            "stats": ocp.args.JsonSave(_json_safe(dict(stats or {}))),
        }
        if data_iterator is not None:
            items["data"] = grain.checkpoint.CheckpointSave(data_iterator)
        shards = {"state": integrity.host_shards(state), "params": integrity.host_shards(params)}
        self._committing = step
        with self._disk_full_as_fault():
            saved = self.manager.save(step, args=ocp.args.Composite(**items), force=force)
        self._saved.clear()
        self._writer = threading.Thread(
            target=self._write_checksums, args=(step, shards), name=f"checksums-{step}", daemon=True
        )
        self._writer.start()
        return saved

    def _write_checksums(self, step: int, shards: dict) -> None:
        """Hash (zlib releases the GIL), then write once orbax has renamed the step into place."""
        recs = {item: integrity.records(s) for item, s in shards.items()}
        final = self.step_dir(step)
        while not os.path.isdir(final) and not self._saved.is_set():
            time.sleep(0.05)
        if os.path.isdir(final):
            integrity.write(final, jax.process_index(), recs)

    def _finish_save(self) -> None:
        """Wait for the save in flight (raising a full disk as :class:`DiskFullError`) and its checksum file."""
        with self._disk_full_as_fault():
            self.manager.wait_until_finished()
        self._committing = None
        self._saved.set()
        if self._writer is not None:
            self._writer.join()
            self._writer = None

    def _check_free_space(self, step: int, array_bytes: int) -> None:
        """Warn when the free space under the checkpoints cannot hold one more checkpoint (the newest one's size,
        or the arrays' bytes before the first)."""
        latest = self.latest_step()
        need = dir_bytes(self.step_dir(latest)) if latest is not None else array_bytes
        free = shutil.disk_usage(self.directory).free
        if free < need and jax.process_index() == 0:
            log.warning(
                "checkpoint step %d may not fit: %s free under %s, one checkpoint takes %s (short by %s)",
                step,
                _mb(free),
                self.directory,
                _mb(need),
                _mb(need - free),
            )

    @contextlib.contextmanager
    def _disk_full_as_fault(self):
        try:
            yield
        except Exception as err:
            if not _is_enospc(err):
                raise
            step, self._committing = self._committing, None
            complete = [s for s in self.all_steps() if s != step]
            last = (
                f"the last complete checkpoint is step {complete[-1]} ({self.step_dir(complete[-1])}, intact), "
                f"one checkpoint takes {_mb(dir_bytes(self.step_dir(complete[-1])))}"
                if complete
                else "no checkpoint is complete yet"
            )
            raise DiskFullError(
                f"no space left on the disk under {self.directory} while writing checkpoint step {step}: {last}, "
                f"{_mb(shutil.disk_usage(self.directory).free)} free now. Free space there (or lower "
                "train.keep_last) and rerun the same command: it removes the half-written step and resumes from the "
                "last complete checkpoint."
            ) from None

    # ------------------------------------------------------------------ restore
    def restore(self, step: int | None, abstract_state: Any, *, data_iterator: Any = None) -> tuple[Any, dict]:
        """Restore ``state`` onto the shardings of ``abstract_state`` (restores the iterator in place), reading and
        verifying every item; raises :class:`CorruptCheckpointError` naming the item and file that fail.

        Every read is local to this process (no barrier with the others, unlike orbax's manager restore), so a read
        that fails on one process only (its data-iterator file, a shard only it checks) leaves no other waiting
        in a barrier: :meth:`restore_intact` then agrees on the verdict."""
        step = self.latest_step() if step is None else step
        if step is None:
            raise FileNotFoundError(f"no complete checkpoint in {self.directory}")
        step_dir = self.step_dir(step)
        recorded = self._read_checksums(step_dir)
        # the params item is saved from the EMA when there is one (a state without params: not read)
        params_like = getattr(abstract_state, "ema_params", None) or getattr(abstract_state, "params", None)
        handler = _local_handler()
        restored = {}
        for item in ("config", "stats"):
            if item == "stats" and not self._has_item(step, item):
                continue
            with _read_fault(step_dir, item), open(os.path.join(step_dir, item, "metadata")) as fh:
                restored[item] = json.load(fh)
        for item, target in (("state", abstract_state), ("params", params_like)):
            if target is None:
                continue
            with _read_fault(step_dir, item):
                tree = handler.restore(epath.Path(step_dir) / item, args=ocp.args.StandardRestore(target))
                self._verify(tree, recorded, step_dir, item)
            if item == "state":
                restored[item] = tree  # params: read to check it; training resumes from ``state``
        if data_iterator is not None and self._has_item(step, "data"):
            with _read_fault(step_dir, "data"):
                self._restore_iterator(step, data_iterator)
        return restored["state"], dict(restored["config"])

    def _restore_iterator(self, step: int, data_iterator: Any) -> None:
        import grain  # heavy: only when a data iterator is checkpointed

        data_dir = os.path.join(self.step_dir(step), "data")
        moved = iterator_state_from_other_count(data_dir, jax.process_index(), jax.process_count())
        if moved is None:  # this process count's own file: grain's handler reads it (in this process only)
            args = grain.checkpoint.CheckpointRestore(data_iterator)
            grain.checkpoint.CheckpointHandler().restore(epath.Path(data_dir), args=args)
            return
        # as grain's handler does: dict state for its iterators, bytes for wrappers
        native = isinstance(data_iterator, grain.DatasetIterator)
        data_iterator.set_state(json.loads(moved) if native else moved.encode())
        data_iterator.start_prefetch()

    @staticmethod
    def _read_checksums(step_dir: str) -> dict | None:
        with _read_fault(step_dir, integrity.CHECKSUMS_DIR):
            recorded = integrity.read(step_dir)
        if recorded is None:
            log.warning("%s records no checksums (saved before they existed, or killed before writing them)", step_dir)
        return recorded

    @staticmethod
    def _verify(tree: Any, recorded: dict | None, step_dir: str, item: str) -> None:
        if recorded is not None:
            checked, total = integrity.verify(tree, recorded.get(item, {}), f"{step_dir}/{item}")
            log.debug("%s/%s: %d of %d recorded shards checked", step_dir, item, checked, total)

    def restore_intact(self, abstract_state: Any, *, data_iterator: Any = None, resume_step: int = 0):
        """``(state, step)`` of the newest checkpoint that reads and verifies (``resume_step`` > 0: that one,
        newer ones moved aside as ``<step>.superseded``); each failing one is moved aside as ``<step>.corrupt``.
        ``(None, None)`` without any checkpoint; :class:`FaultError` when every one fails."""
        steps = self.all_steps()
        if resume_step > 0:
            if resume_step not in steps:
                raise ConfigError(
                    f"train.resume_step={resume_step}: no checkpoint {self.step_dir(resume_step)}; the complete "
                    f"checkpoints under {self.directory} are steps {steps or 'none'}"
                )
            for newer in [s for s in steps if s > resume_step]:
                moved = self._set_aside(newer, "superseded")
                log.warning("train.resume_step=%d: moved checkpoint step %d aside to %s", resume_step, newer, moved)
            steps = [resume_step]
        if not steps:
            return None, None
        lost: list[str] = []
        for step in reversed(steps):
            t0 = time.perf_counter()
            try:
                error = None
                state, _ = self.restore(step, abstract_state, data_iterator=data_iterator)
            except CorruptCheckpointError as err:
                error = err
            agreed = any_process_flagged(str(error) if error else None, f"restore-{step}")
            if agreed is None:
                if lost:
                    log.warning(
                        "resumed from step %d (%.1f s): newer checkpoints unreadable, set aside: %s; steps %d-%d are "
                        "trained again",
                        step,
                        time.perf_counter() - t0,
                        "; ".join(lost),
                        step + 1,
                        steps[-1],
                    )
                return state, step
            moved = self._set_aside(step, "corrupt")
            log.error("%s; moved aside to %s", agreed, moved)
            lost.append(f"step {step} -> {moved}")
        where = f"train.resume_step={resume_step}" if resume_step > 0 else f"every checkpoint under {self.directory}"
        raise FaultError(
            f"no intact checkpoint to resume from: {where} failed to read ({'; '.join(lost)}), see the errors above. "
            "Nothing was deleted; the run does not start over on its own: restore the files, point "
            "train.resume_step at another step, or start a new --workdir."
        )

    def _set_aside(self, step: int, reason: str) -> str:
        """Rename ``<step>`` to ``<step>.<reason>`` (``.<reason>.2`` ... when taken) on process 0; never deletes."""
        target = f"{self.step_dir(step)}.{reason}"
        n = 2
        while os.path.exists(target):
            target, n = f"{self.step_dir(step)}.{reason}.{n}", n + 1
        barrier(f"checkpoint {step} to set aside")  # every process has named the target before process 0 renames
        if jax.process_index() == 0:
            os.rename(self.step_dir(step), target)
        barrier(f"checkpoint {step} set aside")
        self.manager.reload()  # forget the step orbax had listed
        return target

    def _has_item(self, step: int, name: str) -> bool:
        return os.path.isdir(os.path.join(self.step_dir(step), name))

    def wait(self) -> None:
        self._finish_save()

    def close(self) -> None:
        try:
            self._finish_save()
        finally:
            self.manager.close()


def _local_handler() -> ocp.StandardCheckpointHandler:
    """An array item's reader in this process only (orbax's active processes: this one; no barrier). The item's
    handler, not a StandardCheckpointer: that one looks for a step-level _CHECKPOINT_METADATA inside the item
    directory (the manager writes it one level up) and logs a warning for every read."""
    this_process = ocp.options.MultiprocessingOptions(
        primary_host=jax.process_index(), active_processes={jax.process_index()}
    )
    return ocp.StandardCheckpointHandler(multiprocessing_options=this_process)


@contextlib.contextmanager
def _read_fault(step_dir: str, item: str):
    """Read errors of ``item`` (tensorstore, JSON, a missing file, a checksum) as :class:`CorruptCheckpointError`."""
    try:
        yield
    except Exception as err:  # orbax wraps tensorstore's ValueError in a bare Exception
        item_dir = os.path.join(step_dir, item)
        raise CorruptCheckpointError(step_dir, item, _failing_file(err, item_dir), _root_cause(err)) from err


def restore_params(checkpoint_dir: str, abstract_params: Any | None = None) -> tuple[Any, dict, dict]:
    """Load ``(params, config, stats)`` from one step directory ``.../checkpoints/<step>`` in this process,
    verified against the step's checksums (:class:`CorruptCheckpointError` naming the item and file).

    Works for checkpoints written by sharded multi-device or multi-process runs: without
    ``abstract_params`` the arrays come back as host-local numpy-backed arrays on one device.
    Local by design: no barrier or collective with other processes (orbax's active processes are this one),
    so one process of a multi-process job may call it alone (evaluation after training).
    """
    checkpoint_dir = os.path.abspath(checkpoint_dir)
    if not os.path.isdir(os.path.join(checkpoint_dir, "params")):
        raise FileNotFoundError(f"{checkpoint_dir} is not a checkpoint step directory (no 'params' item)")
    handler = _local_handler()
    item_dir = epath.Path(checkpoint_dir) / "params"
    recorded = Checkpointer._read_checksums(checkpoint_dir)
    with _read_fault(checkpoint_dir, "params"):
        if abstract_params is None:
            meta = handler.metadata(item_dir)
            tree = getattr(meta, "item_metadata", meta)
            tree = getattr(tree, "tree", tree)
            device = (jax.local_devices(backend="cpu") or jax.local_devices())[0]
            sharding = jax.sharding.make_single_device_sharding(device)
            abstract_params = jax.tree_util.tree_map(
                lambda m: jax.ShapeDtypeStruct(m.shape, m.dtype, sharding=sharding), tree
            )
        params = handler.restore(item_dir, args=ocp.args.StandardRestore(abstract_params))
        Checkpointer._verify(params, recorded, checkpoint_dir, "params")
    with _read_fault(checkpoint_dir, "config"), open(os.path.join(checkpoint_dir, "config", "metadata")) as fh:
        config = json.load(fh)
    stats_path = os.path.join(checkpoint_dir, "stats", "metadata")
    with _read_fault(checkpoint_dir, "stats"):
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
