"""The fault tests' run: the demo recipe with the tiny model, 4 episodes, batch 2, 6 steps, checkpoints at 3 and 6."""

from __future__ import annotations

import json
import logging
import os
import shutil

from tests.helpers import demo_config

STEPS, EVERY = 6, 3


def fault_config(mesh_data: int = 1, **train):
    cfg = demo_config(**{"num_steps": STEPS, "checkpoint_every": EVERY, "log_every": 1, **train})
    cfg.model.preset = "tiny"
    cfg.init.video_dit = ""
    cfg.init.allow_random = True
    cfg.mesh.data = mesh_data
    cfg.train.batch_size = 2
    cfg.toyworld.episodes = 4
    return cfg


def run(workdir: str, cfg=None, **train) -> dict:
    from agra_jax.training.loop import train as train_loop
    from tests.helpers import build_demo_task

    cfg = cfg or fault_config(**train)
    return train_loop(cfg, workdir, build_demo_task(cfg, workdir))


def losses(workdir: str) -> dict[int, float]:
    with open(os.path.join(workdir, "metrics.jsonl")) as fh:
        return {r["step"]: r["loss"] for r in map(json.loads, fh)}


def copy_run(reference: str, dst: str, *, steps=(3, 6)) -> str:
    """A copy of the reference workdir (its data, stats, metrics) with checkpoints ``steps`` only."""
    shutil.copytree(reference, dst, ignore=shutil.ignore_patterns("checkpoints"))
    for step in steps:
        shutil.copytree(os.path.join(reference, "checkpoints", str(step)), os.path.join(dst, "checkpoints", str(step)))
    return dst


def zero_bytes(path: str, offset: int, count: int = 4096) -> None:
    with open(path, "r+b") as fh:
        fh.seek(offset)
        fh.write(b"\0" * count)


def largest_file(directory: str) -> str:
    files = [os.path.join(d, f) for d, _, names in os.walk(directory) for f in names]
    return max(files, key=os.path.getsize)


class Records(logging.Handler):
    """The ``agra_jax.train`` log lines of a block (``with Records() as rec: ...; rec.text``)."""

    def __init__(self):
        super().__init__(logging.DEBUG)
        self.lines: list[str] = []

    def emit(self, record):
        self.lines.append(record.getMessage())

    @property
    def text(self) -> str:
        return "\n".join(self.lines)

    def __enter__(self):
        logger = logging.getLogger("agra_jax.train")
        self._level = logger.level
        logger.setLevel(logging.INFO)
        logger.addHandler(self)
        return self

    def __exit__(self, *exc):
        logger = logging.getLogger("agra_jax.train")
        logger.removeHandler(self)
        logger.setLevel(self._level)
