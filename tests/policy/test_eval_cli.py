"""``python -m agra_jax.eval``: offline action error per horizon step on held-out toy-world episodes."""

import json

import numpy as np

from agra_jax import eval as eval_cli
from tests.helpers import demo_policy


def test_offline_error_on_heldout_toyworld(demo_checkpoint, tmp_path, monkeypatch):
    monkeypatch.setattr(eval_cli, "load_policy", demo_policy)
    out = tmp_path / "eval"
    argv = [f"--checkpoint={demo_checkpoint}", f"--out={out}", "--episodes=1", "--window_stride=6", "--batch=4"]
    rep = eval_cli.main([*argv, "--closed_loop_episodes=0"])
    on_disk = json.loads((out / "eval_offline.json").read_text())
    off = on_disk["offline"]
    k = demo_policy(demo_checkpoint).cfg.action.action_horizon
    assert "heldout_id_seed1" in off["data"]  # fresh episodes, a seed the training set (seed 0) did not use
    assert off["episodes"] == 1 and off["windows"] >= 2
    for unit in ("normalized", "raw"):
        for key in ("mse_per_step", "mae_per_step"):
            per_step = np.asarray(off[unit][key])
            assert per_step.shape == (k,) and np.all(np.isfinite(per_step)) and np.all(per_step > 0)
        assert off[unit]["mse"] > 0
    counts = np.asarray(off["windows_per_step"])
    assert counts[0] == off["windows"] and np.all(np.diff(counts) <= 0)  # steps past the episode end masked
    assert rep["out"] == str(out)
    # the untrained-ish demo policy is not an oracle: its error is far from zero, and reproducible
    again = eval_cli.main([*argv, "--closed_loop_episodes=0"])
    assert again["offline"]["normalized"]["mse_per_step"] == off["normalized"]["mse_per_step"]
