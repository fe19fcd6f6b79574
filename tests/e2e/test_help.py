"""``--help`` (issue 33, item 4): every entry point prints its usage and its flags and exits 0 (absl's help flags
exit 1; ``agra_jax.cli`` answers them itself); nothing is built."""

from __future__ import annotations

import subprocess
import sys

import pytest

from tests.e2e.cli import env
from tests.helpers import REPO

# entry point -> flags its help must name
ENTRY_POINTS = {
    "agra_jax.train": ("--config", "--workdir", "--config.a.b=value", "--debug"),
    "agra_jax.data.stats": ("--config", "--out", "--path", "--format"),
    "agra_jax.data.embed_text": ("--config", "--model", "--out", "--instructions"),
    "agra_jax.eval": ("--checkpoint", "--data", "--split"),
    "agra_jax.analyze": ("--checkpoint", "--out", "attention"),
    "agra_jax.serve": ("--checkpoint", "--protocol", "--port", "--max_batch"),
    "agra_jax.bench": ("--config", "train", "memory", "infer"),
    "agra_jax.convert": ("to-torch", "to-jax"),
    "agra_jax.toyworld": ("--out", "--episodes", "--split"),
    "agra_jax.layouts": ("--out",),
    "agra_jax.demo.fit_vae": ("--out", "--steps"),
    "agra_jax.demo.pretrain_video": ("--out", "--steps"),
    "agra_jax.demo.grounding": ("--checkpoint",),
    "agra_jax.demo.goal_oracle": ("--state",),
    "agra_jax.demo.table1": ("--workdir", "--smoke"),
}


@pytest.mark.parametrize("module", sorted(ENTRY_POINTS))
def test_help_exits_0_with_usage_and_flags(module):
    run = subprocess.run(
        [sys.executable, "-m", module, "--help"], cwd=REPO, env=env(), capture_output=True, text=True, timeout=300
    )
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-2000:]
    missing = [flag for flag in ENTRY_POINTS[module] if flag not in run.stdout]
    assert not missing and "Traceback" not in run.stderr, (missing, run.stdout[-3000:])
