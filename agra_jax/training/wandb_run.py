"""The workdir's Weights & Biases run (``train.loggers`` with ``wandb``; ``pip install 'agra_jax[wandb]'``).

One workdir, one W&B run: its id is kept in ``WORKDIR/wandb_run_id``, so a restarted or resumed job, and the
demo's evaluation after training, log into the same run (``resume="allow"``). Only process 0 opens it. Files go
to ``$WANDB_DIR`` or else ``WORKDIR/wandb/``; W&B's own variables apply (``WANDB_PROJECT``, default
``agra_jax``; ``WANDB_ENTITY``; ``WANDB_NAME``, default the workdir's name; ``WANDB_MODE=offline``, then
``wandb sync``). A resumed run re-logs the steps past its checkpoint that W&B already holds: resume is exact, so
W&B keeps the first copy of each step and drops the identical repeat.
"""

from __future__ import annotations

import os
import secrets
from collections.abc import Mapping

import jax

RUN_ID_FILE = "wandb_run_id"


def run_id(workdir: str) -> str:
    """The workdir's W&B run id, created on first use."""
    path = os.path.join(workdir, RUN_ID_FILE)
    if not os.path.exists(path):
        os.makedirs(workdir, exist_ok=True)
        with open(path, "w") as fh:
            fh.write(secrets.token_hex(6) + "\n")
    with open(path) as fh:
        return fh.read().strip()


def open_run(workdir: str, config: Mapping | None = None):
    """Start or resume the workdir's W&B run; ``config`` (the resolved run config) updates its config."""
    import wandb  # optional extra: parse_loggers has said how to install it

    workdir = os.path.abspath(workdir)
    wandb_dir = os.environ.get("WANDB_DIR") or os.path.join(workdir, "wandb")
    os.makedirs(wandb_dir, exist_ok=True)
    run = wandb.init(
        id=run_id(workdir),
        resume="allow",
        dir=wandb_dir,
        project=os.environ.get("WANDB_PROJECT") or "agra_jax",
        name=os.environ.get("WANDB_NAME") or os.path.basename(workdir),
    )
    if config:
        run.config.update(dict(config), allow_val_change=True)  # a rerun may change run length, mesh, ...
    return run


def log_evaluation(workdir: str, report: Mapping) -> None:
    """The demo's closed-loop report (``eval.json``) into the workdir's run, from process 0: the per-split table
    ``eval/splits``, ``eval/<split>/success`` and the rollout grids ``eval/<split>/rollouts``."""
    if jax.process_index() != 0 or not report.get("splits"):
        return
    import wandb

    splits = report["splits"]
    columns = ["split"] + [k for k, v in next(iter(splits.values())).items() if isinstance(v, int | float)]
    table = wandb.Table(columns=columns, data=[[name] + [row[c] for c in columns[1:]] for name, row in splits.items()])
    record = {"eval/splits": table}
    for name, row in splits.items():
        record[f"eval/{name}/success"] = row["success"]
        record[f"eval/{name}/rollouts"] = wandb.Image(row["grid"], caption=f"{name}: success {row['success']:.3f}")
    run = open_run(workdir)
    try:
        run.log(record)
    finally:
        run.finish()
