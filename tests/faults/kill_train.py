"""``python -m agra_jax.train`` with a SIGKILL armed, as one process of ``launch/local.sh``: the launcher's
``PYTHON`` is a shim running ``python -m tests.faults.kill_train -m agra_jax.train ARGS``; this arms
:func:`tests.faults.fault_run.arm` for ``AGRA_FAULT_KILL=<moment>:<process>:<step>`` when ``--process_id`` is
``<process>`` (``--workdir``'s checkpoints, the save of ``<step>``), then runs the entry point unchanged."""

from __future__ import annotations

import os
import runpy
import sys

from tests.faults.fault_run import arm


def _flag(args: list[str], name: str) -> str | None:
    prefix = f"--{name}="
    return next((a[len(prefix) :] for a in args if a.startswith(prefix)), None)


def main() -> None:
    if sys.argv[1:3] != ["-m", "agra_jax.train"]:
        raise SystemExit(f"usage: python -m tests.faults.kill_train -m agra_jax.train ARGS (got {sys.argv[1:3]})")
    args = sys.argv[3:]
    moment, process, step = os.environ["AGRA_FAULT_KILL"].split(":")
    if _flag(args, "process_id") == process:
        arm(moment, os.path.join(os.path.abspath(_flag(args, "workdir")), "checkpoints"), int(step))
    sys.argv = ["agra_jax.train", *args]
    runpy.run_module("agra_jax.train", run_name="__main__", alter_sys=True)


if __name__ == "__main__":
    main()
