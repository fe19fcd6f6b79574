"""Multi-process start-up: ``jax.distributed.initialize`` explicit (flags/env) or auto-detected.

Explicit: ``--coordinator=HOST:PORT --num_processes=N --process_id=I`` or the environment variables
``AGRA_COORDINATOR``, ``AGRA_NUM_PROCESSES``, ``AGRA_PROCESS_ID``. ``AGRA_HEARTBEAT_TIMEOUT_S`` (default
JAX's 100 s) is how long the coordination service waits for a silent process before it declares it dead
and aborts every process: ``launch/local.sh`` raises it, since processes sharing a few loaded cores can
go quiet for longer. Otherwise JAX's cluster
auto-detection covers SLURM (``SLURM_NTASKS`` > 1), Open MPI, Kubernetes/JobSet and Cloud TPU
multi-host slices. A single process with none of these runs without initialising.
On CPU the cross-process collectives use gloo.
"""

from __future__ import annotations

import os

import jax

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
    if os.environ.get("JAX_PLATFORMS", "") == "cpu" or not _has_accelerator_env():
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
            return True
        return False
    if _in_cluster():
        jax.distributed.initialize(**_heartbeat_kwargs())
        _orbax_uses_coordination_barriers()
        return True
    return False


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
    from absl import flags
    from orbax.checkpoint._src.multihost import multihost as _  # noqa: F401  (defines the flag)

    if "experimental_orbax_use_distributed_barrier" in flags.FLAGS:
        flags.FLAGS.experimental_orbax_use_distributed_barrier = True


def barrier(name: str, timeout_s: float = 1800.0) -> None:
    """Block until every process reaches ``name``; a no-op in a single process.

    Uses the coordination service (not a device collective), so one process may spend minutes writing
    data or compiling while the others wait: gloo's first collective gives up after 30 s, which is
    why the loop meets here after compiling and before the first step runs.
    """
    if jax.process_count() == 1:
        return
    from jax._src import distributed

    client = distributed.global_state.client
    if client is None:  # initialised by another runtime (e.g. a TPU slice): fall back to a device collective
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)
        return
    client.wait_at_barrier(name, int(timeout_s * 1000))


def _in_cluster() -> bool:
    if (_env_int("SLURM_NTASKS") or 1) > 1:
        return True
    if (_env_int("OMPI_COMM_WORLD_SIZE") or 1) > 1:
        return True
    return any(os.environ.get(k) for k in _CLUSTER_ENV[2:])


def _has_accelerator_env() -> bool:
    return bool(os.environ.get("CUDA_VISIBLE_DEVICES") or os.environ.get("TPU_WORKER_HOSTNAMES"))
