"""The pixel baseline (``python -m agra_jax.demo.baseline``): its windows are the data pipeline's, the command
trains, checkpoints, resumes and writes the demo evaluator's ``eval.json``, and a changed run is refused."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from agra_jax.config.errors import ConfigChangedError
from agra_jax.config.loader import load_config
from agra_jax.data.pipeline import open_mixture
from agra_jax.data.windows import make_window, window_index
from agra_jax.demo import baseline
from agra_jax.demo.baseline_data import load_windows, resolved_data_config
from agra_jax.demo.baseline_policy import BaselinePolicy, checkpoint_steps
from agra_jax.demo.recipe import prepare_toyworld_data
from tests.helpers import xla_flags

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
TINY = ["--config.toyworld.episodes=3", "--log_every=2", "--checkpoint_every=2", "--widths=8,16", "--width=32"]
SPLIT_FIELDS = ("success", "grasp", "grasp_any", "reach_any", "drops_per_episode", "image_reliance", "grid")


def test_windows_are_the_pipelines(tmp_path):
    config = load_config("configs/demo.py", ["toyworld.episodes=2"])
    prepare_toyworld_data(config, str(tmp_path))
    data = resolved_data_config(config, str(tmp_path))
    w = load_windows(data, config.text.max_tokens, config.text.dim)
    mix = open_mixture(data)
    rows = window_index(mix.sources[0], mix.positions[0])
    assert len(w) == len(rows) and w.arrays["image"].shape[1:] == (64, 96, 3)
    for i in (0, len(rows) // 2, len(rows) - 1):  # the frame cache serves the frames the source decodes
        p, t = rows[i]
        ref = make_window(mix.sources[0], mix.normalizers[0], mix.spec, int(p), int(t), 0, mix.instruction_ids)
        np.testing.assert_array_equal(w.arrays["image"][i], ref["video"][0])
        np.testing.assert_array_equal(w.arrays["actions"][i], ref["actions"])
        assert w.vocab[w.arrays["instruction_id"][i]] == mix.vocab[ref["instruction_id"]]


def _run(out: str, *args: str) -> subprocess.CompletedProcess:
    env = dict(
        os.environ,
        JAX_PLATFORMS="cpu",
        XLA_FLAGS=xla_flags(1),
        JAX_COMPILATION_CACHE_DIR=os.path.abspath(os.environ["AGRA_TEST_XLA_CACHE"]),
        JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
    )
    cmd = [sys.executable, "-m", "agra_jax.demo.baseline", f"--out={out}", *TINY, *args]
    return subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=900)


@pytest.mark.slow
def test_cli_trains_resumes_and_writes_eval_json(tmp_path):
    out = str(tmp_path / "run")
    first = _run(out, "--steps=2", "--eval_episodes=0")
    assert first.returncode == 0, first.stderr[-3000:]
    assert checkpoint_steps(out) == [2]
    second = _run(out, "--steps=4", "--eval_episodes=1", "--eval_splits=id,semantic")
    assert second.returncode == 0, second.stderr[-3000:]
    assert "resuming" in second.stdout and checkpoint_steps(out) == [2, 4]
    with open(os.path.join(out, "eval", "eval.json")) as fh:
        report = json.load(fh)
    assert report["checkpoint"] == os.path.join(out, "checkpoints", "4") and report["episodes"] == 1
    assert list(report["splits"]) == ["id", "semantic"]
    for split in report["splits"].values():
        assert set(SPLIT_FIELDS) <= set(split) and 0.0 <= split["success"] <= 1.0
        assert os.path.exists(split["grid"])
    with open(os.path.join(out, "train.json")) as fh:
        record = json.load(fh)
    assert record["steps"] == 4 and [s for s, _ in record["losses"]] == [2, 4]
    assert record["method"].startswith("Diffusion Policy")

    policy = BaselinePolicy(out)  # the policy acts on a raw observation: a chunk within the action box
    obs = {"image": np.zeros((2, 64, 96, 3), np.uint8), "state": np.zeros((2, 4), np.float32)}
    chunk = policy.sample_actions(
        dict(obs, instruction=["put the red ball in the blue box"] * 2),
        action_noise=np.zeros(policy.action_noise_shape(2), np.float32),
    )
    assert chunk.shape == (2, 16, 3) and np.isfinite(chunk).all()

    with pytest.raises(ConfigChangedError, match="train"):  # another definition on the same --out
        baseline.main([f"--out={out}", *TINY, "--lr=0.5", "--steps=4"])
