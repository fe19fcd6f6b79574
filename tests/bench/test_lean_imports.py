"""The lean benchmark path (issue 33, item 9): ``bench train|infer|memory`` on every shipped config start and trace
their programs with grain, tensorflow(-datasets), PyAV, tensorboardX and torch unimportable -- the demo config
included (its assets' paths, the toy world's segmentation targets). One process, tracing only (nothing compiles)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

from agra_jax.bench.synthetic import SMOKE_OVERRIDES
from agra_jax.config.loader import RECIPES
from tests.bench.test_gpu_check import BLOCKER, ROOT
from tests.helpers import xla_flags

LEAN = BLOCKER.replace(', "PIL"', "")  # the toy world's renderer (the demo's targets) may use PIL

# What each benchmark builds before it compiles, per config: train (the synthetic task, its step, a batch),
# memory (the same step lowered), infer (the sampler traced).
SCRIPT = """
import json, sys, tempfile
import jax, numpy as np
import agra_jax.bench.__main__  # every module the command line imports
from agra_jax.bench.infer import InferBench
from agra_jax.bench.synthetic import random_batch
from agra_jax.bench.train import StepSetup
from agra_jax.config.loader import load_config

for name, overrides in json.loads(sys.argv[1]).items():
    config = load_config(name, overrides)
    with tempfile.TemporaryDirectory() as tmp:
        setup = StepSetup(config, tmp)
        with setup.context():
            setup.jitted.trace(setup.abstract_state, setup.frozen, setup.batch)
        random_batch(setup.task, 2, np.random.default_rng(0))
    bench = InferBench(config)
    obs, image, rest = bench._inputs(1, 0)
    jax.eval_shape(bench.model_jit, bench.params, obs, *rest)
    print("lean", name, flush=True)
"""


def test_every_shipped_config_benchmarks_without_the_heavy_packages(tmp_path):
    names = sorted(f[:-3] for f in os.listdir(RECIPES) if f.endswith(".py") and f != "__init__.py")
    assert {"demo", "real", "sim"} <= set(names)
    (tmp_path / "sitecustomize.py").write_text(LEAN)
    env = dict(os.environ, JAX_PLATFORMS="cpu", XLA_FLAGS=xla_flags(1), PYTHONPATH=f"{tmp_path}{os.pathsep}{ROOT}")
    overrides = {name: [*SMOKE_OVERRIDES, "--config.mesh.data=1"] for name in names}
    run = subprocess.run(
        [sys.executable, "-c", SCRIPT, json.dumps(overrides)], cwd=ROOT, env=env, capture_output=True, text=True,
        timeout=600,
    )  # fmt: skip
    assert run.returncode == 0, run.stderr[-4000:]
    assert run.stdout.split("\n")[:-1] == [f"lean {name}" for name in names], run.stdout
