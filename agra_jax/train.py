"""Training entry point.

    python -m agra_jax.train --config=configs/<name>.py[:variant=...] --workdir=DIR [--config.a.b=value ...]

The resolved config is printed and saved to ``WORKDIR/config.json``. Rerunning the same command on
a workdir resumes from its latest complete checkpoint; a rerun with another config (or other input files)
stops before the first step with the list of changes (``agra_jax.training.resume``). Multi-process: see
``agra_jax.training.multihost`` and ``launch/``.
"""

from __future__ import annotations

import json
import logging
import os
import sys

import jax
from absl import app, flags
from absl import logging as absl_logging

from agra_jax import cli
from agra_jax.config.loader import define_config
from agra_jax.demo.recipe import evaluate_demo, prepare_toyworld_data
from agra_jax.training import multihost
from agra_jax.training.loop import train
from agra_jax.training.resume import check_resume
from agra_jax.training.task import build_task

_CONFIG = define_config(help_string="Training config file (configs/*.py[:args]); --config.a.b=value overrides.")
_WORKDIR = flags.DEFINE_string("workdir", None, "Run directory (checkpoints, metrics, plots).")
_COORDINATOR = flags.DEFINE_string("coordinator", None, "host:port of process 0 for multi-process runs.")
_NUM_PROCESSES = flags.DEFINE_integer("num_processes", None, "Number of processes.")
_PROCESS_ID = flags.DEFINE_integer("process_id", None, "This process's index.")


def main(argv: list[str]) -> None:
    """Train; then every process leaves the distributed runtime together, and process 0 alone evaluates the
    demo (a local restore). Any failure of a multi-process run exits at once (``multihost.fail_fast``)."""
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments: {argv[1:]}")
    if _WORKDIR.value is None:
        raise app.UsageError("--workdir is required")

    if not flags.FLAGS["verbosity"].present:  # orbax/grain INFO lines would drown the progress bar
        absl_logging.set_verbosity(absl_logging.WARNING)
        logging.getLogger().setLevel(logging.WARNING)  # libraries on the std logger (orbax) inherit the root's
        logging.getLogger("agra_jax").setLevel(logging.INFO)
    multihost.initialize(_COORDINATOR.value, _NUM_PROCESSES.value, _PROCESS_ID.value)

    config = _CONFIG.value
    if config.train.compilation_cache:
        jax.config.update("jax_compilation_cache_dir", os.path.expanduser(config.train.compilation_cache))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    workdir = os.path.abspath(_WORKDIR.value)
    os.makedirs(workdir, exist_ok=True)
    toyworld = "toyworld" in config and config.toyworld.enabled
    if toyworld:  # the demo recipe: generate its dataset and stats into the workdir first
        prepare_toyworld_data(config, workdir)
    task = build_task(config, workdir)  # validates every field before anything compiles
    check_resume(config, workdir, task.stats["fingerprints"])  # before config.json is rewritten
    if jax.process_index() == 0:
        resolved = config.to_json_best_effort(indent=2)
        print(resolved)
        with open(os.path.join(workdir, "config.json"), "w") as fh:
            fh.write(resolved)
    last = train(config, workdir, task)
    multihost.leave()  # after the last collective; what follows uses no multi-process primitive
    if jax.process_index() == 0:
        print(json.dumps({k: v for k, v in last.items() if v is not None}, indent=None))
        if toyworld and last["final_step"] < config.train.num_steps:
            logging.getLogger("agra_jax").warning(
                "stopped at step %d of %d: evaluation skipped; rerun the same command to resume",
                last["final_step"],
                config.train.num_steps,
            )
        elif toyworld:
            evaluate_demo(config, workdir)


def run() -> None:
    logging.basicConfig(level=logging.INFO, stream=sys.stderr, format="%(asctime)s %(name)s: %(message)s")
    cli.absl_main(multihost.fail_fast(main))


if __name__ == "__main__":
    run()
