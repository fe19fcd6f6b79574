"""Multi-process runs: start-up, barriers, the stop agreement, and failing fast when a peer dies or stalls.

Start-up: ``jax.distributed.initialize`` explicit (``--coordinator=HOST:PORT --num_processes=N --process_id=I``
or ``AGRA_COORDINATOR``, ``AGRA_NUM_PROCESSES``, ``AGRA_PROCESS_ID``) or auto-detected (SLURM with
``SLURM_NTASKS`` > 1, Open MPI, Kubernetes/JobSet, Cloud TPU multi-host slices). A single process with none of
these runs without initialising. On CPU the cross-process collectives use gloo.

Failure model (every wait is bounded and names itself):

* a dead process: the coordination service declares it dead after ``AGRA_HEARTBEAT_TIMEOUT_S`` (JAX's default
  100 s; ``launch/local.sh`` 60 s) and terminates every other process; the leader's death (process 0, which hosts
  the service) ends the others at once, and peers inside a collective (gloo: "Connection closed by peer")
  fail at once. :func:`fail_fast` turns any exception of a multi-process run into an immediate exit 1 that
  names what the process was waiting for, without the distributed shutdown (which would wait for the dead
  peer up to its own 300 s timeout);
* a stuck process (alive, heartbeating, never reaching the next collective): gloo and NCCL wait for it
  indefinitely, so :class:`StallWatchdog` ends a process whose training loop has not moved for
  ``AGRA_STEP_TIMEOUT_S`` (default 600 s) with exit code 3 and the stalled step's name;
* barriers (:func:`barrier`) time out after ``timeout_s`` with :class:`PeerError` naming the barrier.

End of run: :func:`leave` -- every process leaves the distributed runtime together after the last collective;
work after it (evaluation, export) is local to one process and uses no multi-process primitive.
"""

from __future__ import annotations

import faulthandler
import functools
import json
import logging
import os
import sys
import threading
import time
import traceback

import jax
import numpy as np
from absl import flags
from jax._src import distributed
from jax.experimental import multihost_utils

log = logging.getLogger("agra_jax.multihost")

# Exit codes: a failure of a multi-process run (``fail_fast``), and a stalled training loop (``StallWatchdog``).
EXIT_FAILED = 1
EXIT_STALLED = 3

_CLUSTER_ENV = (
    "SLURM_NTASKS",
    "OMPI_COMM_WORLD_SIZE",
    "JOBSET_NAME",
    "TPU_WORKER_HOSTNAMES",
    "MEGASCALE_COORDINATOR_ADDRESS",
)


def _env_int(name: str) -> int | None:
    value = os.environ.get(name)
    return None if value in (None, "") else int(value)


def initialize(coordinator: str | None = None, num_processes: int | None = None, process_id: int | None = None) -> bool:
    """Initialise the distributed runtime when this is a multi-process job; returns whether it did."""
    coordinator = coordinator or os.environ.get("AGRA_COORDINATOR") or None
    num_processes = num_processes if num_processes is not None else _env_int("AGRA_NUM_PROCESSES")
    process_id = process_id if process_id is not None else _env_int("AGRA_PROCESS_ID")
    gloo = os.environ.get("JAX_PLATFORMS", "") == "cpu" or not _has_accelerator_env()
    if gloo:
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
    if coordinator:
        if num_processes is None or process_id is None:
            raise ValueError(
                "--coordinator needs --num_processes and --process_id (or AGRA_NUM_PROCESSES/AGRA_PROCESS_ID)"
            )
        if num_processes > 1:
            jax.distributed.initialize(
                coordinator, num_processes=num_processes, process_id=process_id, **_heartbeat_kwargs()
            )
            _orbax_uses_coordination_barriers()
            _no_cached_gloo_programs(gloo)
            return True
        return False
    if _in_cluster():
        jax.distributed.initialize(**_heartbeat_kwargs())
        _orbax_uses_coordination_barriers()
        _no_cached_gloo_programs(gloo)
        return True
    return False


def _no_cached_gloo_programs(gloo: bool) -> None:
    """From jax 0.11 on (seen on 0.12.1; 0.10.2 is fine) a multi-process CPU program loaded from the persistent
    compilation cache hangs in its first gloo collective: such a job compiles afresh instead."""
    if gloo and jax.__version_info__ >= (0, 11):
        jax.config.update("jax_enable_compilation_cache", False)


def _heartbeat_kwargs() -> dict[str, int]:
    value = _env_int("AGRA_HEARTBEAT_TIMEOUT_S")
    if value is None:
        return {}
    if value <= 0:
        raise ValueError(f"AGRA_HEARTBEAT_TIMEOUT_S must be a positive number of seconds, got {value}")
    return {"heartbeat_timeout_seconds": value}


def _orbax_uses_coordination_barriers() -> None:
    """Orbax syncs processes with a device collective by default (on CPU: gloo, 30 s context set-up);
    its absl flag switches it to the coordination service's barrier, which waits for slow peers."""
    from orbax.checkpoint._src.multihost import multihost as _  # noqa: F401  (defines the flag)

    if "experimental_orbax_use_distributed_barrier" in flags.FLAGS:
        flags.FLAGS.experimental_orbax_use_distributed_barrier = True


class PeerError(RuntimeError):
    """Another process did not arrive (dead, stuck, or slower than the timeout)."""


# What this process is doing or waiting for, for the messages of ``fail_fast`` and ``StallWatchdog``.
_activity = "start-up"


def set_activity(what: str) -> None:
    global _activity
    _activity = what


def activity() -> str:
    return _activity


def _client():
    return distributed.global_state.client


def barrier(name: str, timeout_s: float = 1800.0, *, during: str | None = None) -> None:
    """Block until every process reaches ``name``; a no-op in a single process; :class:`PeerError` after
    ``timeout_s``, naming the barrier.

    Uses the coordination service (not a device collective), so one process may spend minutes writing
    data or compiling while the others wait: gloo's first collective gives up after 30 s, which is
    why the loop meets here after compiling and before the first step runs. ``during`` (e.g. the step) goes
    into this process's activity for :func:`fail_fast`'s message.
    """
    if jax.process_count() == 1:
        return
    set_activity(f"barrier {name!r}" + (f" in {during}" if during else ""))
    client = _client()
    if client is None:  # initialised by another runtime (e.g. a TPU slice): fall back to a device collective
        multihost_utils.sync_global_devices(name)
        return
    try:
        client.wait_at_barrier(name, int(timeout_s * 1000))
    except Exception as err:  # jax.errors.JaxRuntimeError: DEADLINE_EXCEEDED, or a peer set to ERROR
        raise PeerError(
            f"process {jax.process_index()}: barrier {name!r} failed before all {jax.process_count()} processes "
            f"arrived (timeout {timeout_s:.0f} s): {err}"
        ) from err


def any_process_flagged(reason: str | None, check: int, timeout_s: float | None = None) -> str | None:
    """Agree across processes whether any of them raised a flag (e.g. received SIGTERM): every process calls
    this with the same ``check`` number (one per training step) and gets the same answer -- ``None`` or
    ``"<reason> (process i)"`` of the lowest flagged process -- so all of them stop at the same step.

    Coordination service, not a device collective (no wait on the device queue): a flagged process writes
    ``agra/flag/<check>/<i>`` before a barrier, every process lists ``agra/flag/<check>/`` after it, so a flag
    raised after this check is seen by all at the next one. Cost on loopback (2 processes, 2-core AMD EPYC VM):
    ~2 ms per check (``process_allgather`` of the flag: ~6 ms; docs/multihost.md).
    """
    if jax.process_count() == 1:
        return reason
    timeout_s = step_timeout_s() if timeout_s is None else timeout_s
    client = _client()
    if client is None:  # another runtime: a device all-gather of the flags
        flags = np.asarray(multihost_utils.process_allgather(np.asarray([reason is not None], np.int32))).ravel()
        hit = np.flatnonzero(flags)
        return f"{reason or 'stop flag'} (process {int(hit[0])})" if hit.size else None
    prefix = f"agra/flag/{check}/"
    if reason is not None:
        client.key_value_set(f"{prefix}{jax.process_index():06d}", reason)
    before = activity()
    # the coordination service reuses a barrier id (a new round each time): no state piles up per step
    barrier("agra stop agreement", timeout_s, during=before)
    set_activity(before)
    entries = sorted(client.key_value_dir_get(prefix))
    if not entries:
        return None
    key, value = entries[0]
    return f"{value} (process {int(key.rsplit('/', 1)[1])})"


def step_timeout_s() -> float:
    """``AGRA_STEP_TIMEOUT_S`` (default 600): the longest a training step of a multi-process run may take."""
    value = os.environ.get("AGRA_STEP_TIMEOUT_S", "") or "600"
    try:
        seconds = float(value)
    except ValueError:
        seconds = -1.0
    if seconds <= 0:
        raise ValueError(f"AGRA_STEP_TIMEOUT_S must be a positive number of seconds, got {value!r}")
    return seconds


class StallWatchdog:
    """Ends this process with :data:`EXIT_STALLED` when :meth:`beat` is not called for ``timeout_s``.

    The loop beats once per step; a peer stuck inside a collective (alive, so the heartbeat does not
    catch it) holds every other process in that collective forever (gloo, NCCL), and this turns it into
    a failed job whose log names the step. Inactive in a single process."""

    def __init__(self, timeout_s: float, enabled: bool):
        self.timeout_s, self.enabled = timeout_s, enabled
        self._what, self._since = None, 0.0
        self._stop = threading.Event()
        self._thread = None

    def beat(self, what: str) -> None:
        if not self.enabled:
            return
        self._what, self._since = what, time.monotonic()
        set_activity(what)
        if self._thread is None:
            self._thread = threading.Thread(target=self._watch, name="agra-stall-watchdog", daemon=True)
            self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
            self._thread = None

    def _watch(self) -> None:
        while not self._stop.wait(min(5.0, self.timeout_s / 4)):
            waited = time.monotonic() - self._since
            if waited > self.timeout_s:
                log.critical(
                    "process %d of %d: %s has not completed after %.0f s (AGRA_STEP_TIMEOUT_S=%.0f): another "
                    "process is stuck or dead inside a collective; exiting with code %d so the job ends",
                    jax.process_index(),
                    jax.process_count(),
                    self._what,
                    waited,
                    self.timeout_s,
                    EXIT_STALLED,
                )
                faulthandler.dump_traceback(file=sys.stderr, all_threads=True)
                _exit_now(EXIT_STALLED)


def _exit_now(code: int) -> None:
    """Exit without Python's teardown: ``jax.distributed``'s atexit shutdown would wait for a failed peer."""
    for stream in (sys.stdout, sys.stderr):  # logging's StreamHandlers write to stderr and flush each record
        stream.flush()
    os._exit(code)


def fail_fast(main):
    """Decorate an entry point: in a multi-process run, an exception ends this process at once with
    :data:`EXIT_FAILED` after logging it with what the process was waiting for (``activity``)."""

    @functools.wraps(main)
    def run(*args, **kwargs):
        try:
            return main(*args, **kwargs)
        except (Exception, KeyboardInterrupt):
            if _client() is None:  # single process (or after ``leave``): the normal exit path
                raise
            log.critical(
                "process %d of %d failed during %s (a peer that died or stalled shows here first as a failed "
                "collective or barrier; see every process's log); exiting with code %d without the distributed "
                "shutdown, which would wait for the failed peer:\n%s",
                jax.process_index(),
                jax.process_count(),
                activity(),
                EXIT_FAILED,
                traceback.format_exc(),
            )
            _exit_now(EXIT_FAILED)

    return run


def leave() -> None:
    """Every process, after its last collective (checkpoints committed): leave the distributed runtime
    together. What follows is local to each process (no barrier, collective or orbax multi-process sync):
    a process that still works (process 0's evaluation) keeps no peer waiting, and a peer that ends
    leaves nobody waiting for it."""
    if _client() is None:
        return
    barrier("end of training", step_timeout_s())
    set_activity("distributed shutdown")
    jax.distributed.shutdown()
    set_activity("local work after training")


def iterator_state_from_other_count(data_dir: str, process_index: int, process_count: int) -> str | None:
    """This process's data-iterator state (JSON) from a checkpoint's ``data`` item written by another process
    count, or ``None`` when that item has this count's files (grain's handler reads those).

    The pipeline's state is a position in one process-count-independent stream (``agra_jax.data.pipeline``):
    ``{"next_index": k}`` counts local elements, ``L = B / n`` per global batch, so the same position on
    ``n'`` processes is ``k n / n'`` for every process."""
    own = os.path.join(data_dir, f"process_{process_index}-of-{process_count}.json")
    if os.path.exists(own):
        return None
    saved = sorted(f for f in os.listdir(data_dir) if f.startswith("process_") and f.endswith(".json"))
    if not saved:
        raise FileNotFoundError(f"{data_dir}: no data-iterator state (process_<i>-of-<n>.json)")
    counts = {int(f[: -len(".json")].rsplit("-of-", 1)[1]) for f in saved}
    if len(counts) != 1 or len(saved) != next(iter(counts)):
        raise ValueError(f"{data_dir}: inconsistent data-iterator files {saved}")
    n_saved = counts.pop()
    positions = set()
    for name in saved:
        with open(os.path.join(data_dir, name)) as fh:
            state = json.load(fh)
        if not (isinstance(state, dict) and set(state) == {"next_index"} and isinstance(state["next_index"], int)):
            raise ValueError(
                f"{data_dir}/{name}: data-iterator state {state!r} cannot be moved from {n_saved} to {process_count} "
                "processes (only the in-process pipeline's {'next_index': k} can; data.num_workers > 0 cannot)"
            )
        positions.add(state["next_index"])
    if len(positions) != 1:
        raise ValueError(f"{data_dir}: the processes saved different positions {sorted(positions)}")
    moved, remainder = divmod(positions.pop() * n_saved, process_count)
    if remainder:
        raise ValueError(f"{data_dir}: position not divisible between {process_count} processes")
    return json.dumps({"next_index": moved})


def _in_cluster() -> bool:
    if (_env_int("SLURM_NTASKS") or 1) > 1:
        return True
    if (_env_int("OMPI_COMM_WORLD_SIZE") or 1) > 1:
        return True
    return any(os.environ.get(k) for k in _CLUSTER_ENV[2:])


def _has_accelerator_env() -> bool:
    return bool(os.environ.get("CUDA_VISIBLE_DEVICES") or os.environ.get("TPU_WORKER_HOSTNAMES"))
