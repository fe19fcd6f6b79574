"""A corrupt episode video mid-run: one paragraph naming the episode, its parquet and mp4 files and the field that
skips such episodes; with ``data.skip_bad_episodes=True`` the run trains without it and counts it in metrics.jsonl."""

from __future__ import annotations

import glob
import json
import os
import shutil

import pytest

from agra_jax.config.errors import ConfigError
from tests.faults.common import fault_config, run
from tests.helpers import build_demo_task


def test_corrupt_episode_named_then_skipped(reference, tmp_path):
    work = str(tmp_path / "w")
    shutil.copytree(reference, work, ignore=shutil.ignore_patterns("checkpoints", "metrics.jsonl"))
    cfg = fault_config(num_steps=1)
    first = int(next(build_demo_task(cfg, work).data_iterator(2, 0, 1))["episode_index"][0])
    (video,) = glob.glob(os.path.join(work, "data", "*", "videos", "*", "*", f"episode_{first:06d}.mp4"))
    with open(video, "r+b") as fh:
        fh.write(os.urandom(os.path.getsize(video)))
    with pytest.raises(ConfigError) as err:
        run(work, cfg)
    message = str(err.value)
    assert "\n" not in message and f"episode {first} " in message and ".parquet" in message, message
    assert video in message and "--config.data.skip_bad_episodes=True" in message
    cfg.data.skip_bad_episodes = True
    assert run(work, cfg)["final_step"] == 1
    with open(os.path.join(work, "metrics.jsonl")) as fh:
        assert [json.loads(line)["skipped_episodes"] for line in fh] == [1]
