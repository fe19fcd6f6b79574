"""Resume that cannot mix two experiments (issue 24, item 5): a rerun on a workdir whose latest checkpoint has
another config stops before the first step listing ``field: old -> new`` and leaves config.json alone;
run-length fields may change; ``train.allow_config_change=True`` resumes and logs the diff; the stats file is
held to the same rule by its content hash."""

from __future__ import annotations

import json
import logging
import os
import shutil
import subprocess
import sys

import pytest

from agra_jax.config.errors import ConfigChangedError
from agra_jax.data.normalize import load_stats, save_stats
from agra_jax.training.fingerprints import run_fingerprints
from agra_jax.training.resume import check_resume
from tests.helpers import REPO, config_file, demo_config, xla_flags

# tests.helpers.demo_config() (the demo_checkpoint fixture's run) as command-line flags
SAME_RUN = ("--config.toyworld.episodes=6", "--config.toyworld.eval_episodes=1", "--config.train.num_steps=4",
            "--config.mesh.data=2", "--config.train.log_every=2", "--config.train.checkpoint_every=4",
            "--config.train.async_checkpoint=False", "--config.train.loggers=",
            "--config.train.fast_compile=True", "--config.train.compilation_cache=")  # fmt: skip


@pytest.fixture
def rerun(demo_checkpoint, tmp_path):
    """A copy of the demo run's workdir (checkpoints, data, stats) to rerun on."""
    work = tmp_path / "work"
    shutil.copytree(demo_checkpoint, work, ignore=shutil.ignore_patterns("eval", "*.log"))
    return str(work)


def _check(config, workdir):
    check_resume(config, workdir, run_fingerprints(config, workdir, target=False))


def test_same_run_and_longer_run_resume(rerun):
    same = config_file("demo", "", *SAME_RUN)
    assert json.loads(demo_config().to_json_best_effort()) == json.loads(same.to_json_best_effort())
    _check(config_file("demo", "", *SAME_RUN), rerun)
    _check(config_file("demo", "", *SAME_RUN, "--config.train.num_steps=600", "--config.train.log_every=50"), rerun)


def test_changed_config_stops_the_cli_before_the_first_step(rerun):
    env = dict(os.environ, JAX_PLATFORMS="cpu", XLA_FLAGS=xla_flags(2))
    run = subprocess.run(
        [sys.executable, "-m", "agra_jax.train", "--config=configs/demo.py", f"--workdir={rerun}", *SAME_RUN,
         "--config.model.lambda_agra=0.5", "--config.optim.action_lr=0.01"],
        cwd=REPO, env=env, capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert run.returncode == 2 and "Traceback" not in run.stderr, run.stderr[-3000:]  # a refusal (agra_jax.cli)
    assert "model.lambda_agra: 0.1 -> 0.5" in run.stderr, run.stderr[-3000:]
    assert "optim.action_lr: 0.003 -> 0.01" in run.stderr and "allow_config_change=True" in run.stderr
    assert not os.path.exists(os.path.join(rerun, "config.json"))  # nothing rewritten
    assert sorted(os.listdir(os.path.join(rerun, "checkpoints"))) == ["4"]


def test_allow_config_change_resumes_and_logs_the_diff(rerun, caplog):
    allow = ("--config.model.lambda_agra=0.5", "--config.train.allow_config_change=True")
    config = config_file("demo", "", *SAME_RUN, *allow)
    with caplog.at_level(logging.WARNING, logger="agra_jax.train"):
        _check(config, rerun)
    assert "model.lambda_agra: 0.1 -> 0.5" in caplog.text


def test_changed_stats_file_stops_the_rerun(rerun):
    config = config_file("demo", "", *SAME_RUN)
    stats_path = os.path.join(rerun, "stats.json")
    stats = load_stats(stats_path)
    source = next(iter(stats))
    stats[source]["action"]["q99"][0] += 0.25  # e.g. recomputed on another episode mix
    save_stats(stats_path, stats)
    with pytest.raises(ConfigChangedError, match=rf"data.stats_path: {stats_path} changed \(size \d+ -> \d+, sha256"):
        _check(config, rerun)
    stats[source]["action"]["q99"][0] -= 0.25
    save_stats(stats_path, stats)  # the same content again: the same run
    _check(config, rerun)
