"""Image-stored LeRobot sets (``use_videos=False``) train and evaluate: one demo-model run on a mixture of every form
(v2.1 / v3.0; embedded PNG, embedded JPEG, path-only files), then ``agra_jax.eval`` on each version's image set."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from agra_jax.data.normalize import save_stats
from agra_jax.data.stats import mixture_stats
from agra_jax.data.synthetic import write_lerobot
from tests.helpers import demo_config

FORMS = [("v2.1", "png"), ("v2.1", "path"), ("v3.0", "jpeg"), ("v3.0", "path")]


@pytest.mark.slow
def test_image_stored_mixture_trains_and_evaluates(tmp_path):
    from agra_jax import eval as eval_cli
    from agra_jax.policy import load_policy
    from agra_jax.training.loop import train
    from agra_jax.training.task import build_task

    sources = []
    for i, (version, form) in enumerate(FORMS):
        root = write_lerobot(str(tmp_path / f"{version}_{form}"), [12, 9, 10], version=version, images=form,
                             state_dim=4, action_dim=3, modality=None)  # fmt: skip
        sources.append({"name": f"{version}_{form}", "format": "lerobot", "path": root, "embodiment_id": i})
    cfg = demo_config(num_steps=2, log_every=1, checkpoint_every=2)
    cfg.toyworld.enabled = False
    cfg.model.variant = "wam"  # no AGRA target: the segmentation target reads toy-world masks only
    cfg.model.num_embodiments = len(FORMS)
    cfg.data.sources = sources
    cfg.data.stats_path = str(tmp_path / "stats.json")
    save_stats(cfg.data.stats_path, mixture_stats({"sources": sources}))
    work = str(tmp_path / "run")
    task = build_task(cfg, work)
    seen = np.concatenate([next(task.data_iterator(8, 0, 1))["embodiment_id"] for _ in range(1)])
    assert set(seen.tolist()) == set(range(len(FORMS))), seen  # the first batch reads every form

    last = train(cfg, work, task)
    assert last["final_step"] == 2 and np.isfinite(last["loss"]) and np.isfinite(last["loss_action"])
    with open(os.path.join(work, "metrics.jsonl")) as fh:
        assert [json.loads(line)["step"] for line in fh] == [1, 2]

    policy = load_policy(work)
    for version in ("v2.1", "v3.0"):
        data = sources[[s["name"] for s in sources].index(f"{version}_path")]["path"]
        out = str(tmp_path / f"eval_{version}")
        args = ["--checkpoint", work, "--data", data, "--episodes", "2", "--batch", "4", "--out", out]
        report = eval_cli.evaluate(eval_cli.parser().parse_args(args), policy=policy)["offline"]
        assert report["windows"] == 6 and np.isfinite(report["raw"]["mse"]), report
        assert os.path.exists(os.path.join(out, "eval_offline.json"))
