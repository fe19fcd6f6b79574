"""Run by the fault tests in a subprocess: restore a fault workdir's checkpoint ``--from``, save it again as step
``--to`` asynchronously, and SIGKILL this process at ``--kill``: ``first_array`` (orbax starts writing arrays),
``mid_arrays`` (the first array data file is on disk), ``commit`` (just before the step directory's rename).
``--processes=2 --process_id=I --coordinator=HOST:PORT``: one of two processes; only ``--kill_process`` dies."""

from __future__ import annotations

import argparse
import glob
import os
import signal
import sys
import threading
import time

import jax
from orbax.checkpoint import type_handlers
from orbax.checkpoint._src.path import async_path


def _die() -> None:
    print(f"fault_run: SIGKILL to process {jax.process_index()} at {time.time():.3f}", file=sys.stderr, flush=True)
    os.kill(os.getpid(), signal.SIGKILL)


def arm(moment: str, root: str, step: int) -> None:
    tmp = os.path.join(root, f"{step}.orbax-checkpoint-tmp")
    if moment == "first_array":
        serialize = type_handlers.ArrayHandler.serialize

        async def killing_serialize(self, *args, **kwargs):
            _die()
            return await serialize(self, *args, **kwargs)

        type_handlers.ArrayHandler.serialize = killing_serialize
    elif moment == "mid_arrays":

        def watch():
            while not glob.glob(f"{tmp}*/state/ocdbt.process_*/d/*"):
                time.sleep(0.001)
            _die()

        threading.Thread(target=watch, daemon=True).start()
    elif moment == "commit":
        rename = async_path.rename

        async def killing_rename(src, dst, *args, **kwargs):
            if os.path.basename(str(dst)) == str(step):
                _die()
            return await rename(src, dst, *args, **kwargs)

        async_path.rename = killing_rename
    else:
        raise SystemExit(f"unknown --kill={moment}")


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--workdir", required=True)
    p.add_argument("--from", dest="source", type=int, required=True)
    p.add_argument("--to", type=int, required=True)
    p.add_argument("--kill", required=True)
    p.add_argument("--processes", type=int, default=1)
    p.add_argument("--process_id", type=int, default=0)
    p.add_argument("--coordinator", default="")
    p.add_argument("--kill_process", type=int, default=0)
    args = p.parse_args()
    if args.processes > 1:
        jax.distributed.initialize(args.coordinator, args.processes, args.process_id)
    from agra_jax.training import mesh as mesh_lib
    from agra_jax.training.checkpoints import Checkpointer
    from agra_jax.training.loop import build_state_fns
    from tests.faults.common import fault_config
    from tests.helpers import build_demo_task

    cfg = fault_config(mesh_data=args.processes)
    task = build_demo_task(cfg, args.workdir)
    mesh = mesh_lib.make_mesh((cfg.mesh.data, 1, 1, 1))
    with jax.set_mesh(mesh):
        abstract_state, *_ = build_state_fns(task, cfg, mesh)
        it = task.data_iterator(cfg.train.batch_size // args.processes, args.process_id, args.processes)
        ck = Checkpointer(os.path.join(args.workdir, "checkpoints"), async_save=True)
        state, _ = ck.restore(args.source, abstract_state, data_iterator=it)
        if args.process_id == args.kill_process:
            arm(args.kill, ck.directory, args.to)
        ck.save(args.to, state, params=state.params, config={}, stats=task.stats, data_iterator=it, force=True)
        ck.close()
    raise SystemExit(f"step {args.to} saved: the kill at {args.kill} did not happen")


if __name__ == "__main__":
    main()
