"""Weights & Biases logging (``train.loggers``): the demo's first steps with ``WANDB_MODE=offline``, stopped and
resumed, then its evaluation; the offline runs are read back with ``wandb leet inspect --json`` (wandb >= 0.32)."""

from __future__ import annotations

import glob
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from agra_jax.config.errors import ConfigError
from agra_jax.training.metrics import MetricWriter, parse_loggers
from tests.helpers import demo_config


def _inspect(run_dir: str, summary: bool = False):
    """``wandb leet inspect --json`` of one offline run directory: its records (one JSON object a line), or with
    ``summary`` one object (config, summary, state)."""
    cmd = [sys.executable, "-m", "wandb", "leet", "inspect", "--json", *(["--summary"] if summary else []), run_dir]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=300, check=True).stdout
    return json.loads(out) if summary else [json.loads(line) for line in out.splitlines() if line.startswith("{")]


def _history(run_dir: str) -> dict[int, dict]:
    """``{step: logged item}`` (an offline resumed segment counts its steps from 0)."""
    rows = [r["history"] for r in _inspect(run_dir) if r["type"] == "history"]
    return {r["step"].get("num", 0): r["item"] for r in rows}


def test_loggers_field_and_install_hint(monkeypatch, tmp_path):
    assert parse_loggers("tensorboard, wandb") == ("tensorboard", "wandb")
    assert parse_loggers("") == () and parse_loggers(("tensorboard",)) == ("tensorboard",)
    with pytest.raises(ConfigError, match=r"train.loggers='mlflow': unknown \['mlflow'\]"):
        parse_loggers("mlflow")
    monkeypatch.setitem(sys.modules, "wandb", None)  # as if not installed: `import wandb` raises ImportError
    with pytest.raises(ConfigError, match=r"train.loggers='wandb' needs the wandb package: pip install 'agra_jax\["):
        parse_loggers("wandb")
    with pytest.raises(ConfigError, match="pip install"):
        MetricWriter(str(tmp_path), loggers="tensorboard,wandb")


def test_only_process_zero_opens_the_run(monkeypatch, tmp_path):
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_DIR", str(tmp_path / "wb"))
    writer = MetricWriter(str(tmp_path / "run"), loggers="wandb", enabled=False)  # process 1 of a multi-host job
    writer.write(1, {"loss": 1.0})
    writer.close()
    assert not os.path.exists(tmp_path / "run") and not os.path.exists(tmp_path / "wb")


@pytest.mark.slow
def test_demo_logs_metrics_config_and_evaluation_into_one_resumed_run(monkeypatch, tmp_path):
    from agra_jax.demo.recipe import evaluate_demo
    from agra_jax.training.loop import train
    from tests.helpers import build_demo_task

    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_DIR", str(tmp_path / "wb"))
    work = str(tmp_path / "run")
    for stop_after in (2, 0):  # stopped at step 2 (checkpointed), then rerun to the end: one W&B run
        cfg = demo_config(loggers="tensorboard,wandb", stop_after=stop_after, peak_tflops=1.0)  # 1.0: an MFU on CPU
        cfg.toyworld.eval_splits = ("id",)
        train(cfg, work, build_demo_task(cfg, work))
    evaluate_demo(cfg, work)

    run_id = open(os.path.join(work, "wandb_run_id")).read().strip()
    segments = sorted(glob.glob(str(tmp_path / "wb" / "wandb" / f"offline-run-*-{run_id}")))
    assert len(segments) == 3, segments  # training, resumed training, evaluation
    assert len(glob.glob(str(tmp_path / "wb" / "wandb" / "offline-run-*"))) == 3  # no other run
    for seg in segments:
        run = next(r["run"] for r in _inspect(seg) if r["type"] == "run")
        assert run["run_id"] == run_id and run["resume"] and run["project"] == "agra_jax"
    assert os.listdir(os.path.join(work, "tensorboard"))  # both loggers

    # The same scalars as metrics.jsonl, step for step, across the restart.
    first, second = _history(segments[0]), _history(segments[1])
    assert sorted(first) == [2] and sorted(second) == [4]
    logged = {**first, **second}
    records = [json.loads(line) for line in open(os.path.join(work, "metrics.jsonl"))]
    assert [r["step"] for r in records] == [2, 4]
    for rec in records:
        want = {k: v for k, v in rec.items() if k != "step" and v is not None and np.isfinite(v)}
        for key in ("loss", "loss_action", "lr", "step_time_s", "mfu"):
            assert key in want, key
        assert any(k.startswith("grad_norm_") for k in want)
        got = {k: v for k, v in logged[rec["step"]].items() if not k.startswith("_")}
        assert got == want

    # The config, as the run saved it.
    config = _inspect(segments[1], summary=True)["config"]
    assert config["train"]["loggers"] == "tensorboard,wandb" and config["model"]["preset"] == cfg.model.preset
    assert config["data"]["image_size"] == list(cfg.data.image_size)

    # The evaluation's success table and rollout grid.
    report = json.load(open(os.path.join(work, "eval", "eval.json")))
    (item,) = _history(segments[2]).values()
    assert item["eval/id/success"] == report["splits"]["id"]["success"]
    assert item["eval/splits._type"] == "table-file" and item["eval/splits.nrows"] == 1
    assert item["eval/id/rollouts._type"] == "image-file"
    table = json.load(open(os.path.join(segments[2], "files", item["eval/splits.path"])))
    row = dict(zip(table["columns"], table["data"][0], strict=True))
    assert row["split"] == "id" and row["success"] == report["splits"]["id"]["success"]
    assert os.path.exists(os.path.join(segments[2], "files", item["eval/id/rollouts.path"]))
