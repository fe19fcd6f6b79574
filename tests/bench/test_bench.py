"""Benchmark harness at tiny sizes: timing/override helpers, the agra_jax-vs-PyTorch step comparison
(same weights, same inputs: equal losses), the train-step bench (FLOPs / MFU bookkeeping) and the AOT
memory bench of the same step on the fixture's 2-device mesh (full remat needs less temporary memory; the budget and
the largest buffers beside it), inference
latency rows and the loader-vs-consumption ratio. The benchmark runs themselves are not tests."""

from __future__ import annotations

import re
import subprocess
import sys

import pytest

from agra_jax.bench.common import summarize, time_calls
from agra_jax.compile_cache import FAST_COMPILE as FAST
from agra_jax.config.loader import apply_overrides
from tests.helpers import demo_config


def _tiny_demo(**train):
    cfg = demo_config(**train)
    apply_overrides(cfg, ["--config.data.num_frames=5", "--config.toyworld.episodes=4"])
    return cfg


def test_time_calls_counts_warmup_and_reports_median():
    calls = []
    r = time_calls(lambda: calls.append(1), warmup=2, iters=3)
    assert len(calls) == 5 and len(r["times"]) == 3
    assert r["min_s"] <= r["median_s"] <= max(r["times"]) and r["first_s"] is not None
    assert summarize([3.0, 1.0, 2.0])["median_s"] == 2.0
    with pytest.raises(ValueError, match="iters"):
        time_calls(lambda: None, iters=0)


def test_overrides_parse_types_and_name_bad_fields():
    cfg = demo_config()
    apply_overrides(cfg, ["--config.train.batch_size=4", "--config.model.variant=wam", "config.optim.video_lr=1"])
    assert cfg.train.batch_size == 4 and cfg.model.variant == "wam" and cfg.optim.video_lr == 1.0
    with pytest.raises(ValueError, match="train.batchsize"):
        apply_overrides(cfg, ["--config.train.batchsize=4"])
    with pytest.raises(ValueError, match="expected"):
        apply_overrides(cfg, ["--config.train.batch_size"])


@pytest.mark.slow
def test_compare_torch_same_loss_and_speedup_line():
    from agra_jax.bench.compare_torch import compare_torch, format_compare

    r = compare_torch(_tiny_demo(), batch_size=2, warmup=1, iters=2, compile_options=FAST, torch_threads=1)
    print(f"\n{format_compare(r)}")
    assert r["loss_rel_err"] <= 1e-5, r["loss_rel_err"]  # both sides compute the same loss
    assert r["jax"]["median_s"] > 0 and r["torch"]["median_s"] > 0
    assert r["speedup_vs_torch"] == pytest.approx(r["torch"]["median_s"] / r["jax"]["median_s"])
    assert re.fullmatch(r"speedup_vs_torch: \d+\.\d\d", format_compare(r).splitlines()[-1])


@pytest.mark.slow  # two compiles of the whole demo step (VAE, targets, model, optimiser)
def test_bench_train_flops_mfu_and_memory(tmp_path):
    from agra_jax.bench.memory import bench_memory, format_memory
    from agra_jax.bench.train import bench_train, format_train
    from tests.helpers import build_demo_task

    cfg = _tiny_demo(peak_tflops=0.5)
    apply_overrides(cfg, ["--config.model.video_remat=none"])  # keeps every residual; full remat below saves
    r = bench_train(cfg, workdir=str(tmp_path), warmup=1, iters=2, compile_options=FAST)
    print(f"\n{format_train(r)}")
    flops = build_demo_task(cfg, str(tmp_path)).flops_per_step(8)
    assert r["batch_size"] == 8 and r["n_devices"] == cfg.mesh.data == 2  # the demo fixture's mesh
    assert r["tflop_per_step"] == pytest.approx(flops / 1e12) and flops > 0
    assert r["samples_per_s"] == pytest.approx(8 / r["step"]["median_s"])
    assert r["tflops_per_device"] == pytest.approx(flops / r["step"]["median_s"] / 2 / 1e12)
    assert r["mfu"] == pytest.approx(r["tflops_per_device"] / 0.5)
    assert r["loss"] == r["loss"] and r["compile_s"] > 0  # finite loss, compile timed

    # The same step (batch 8 on the 2-device mesh), abstract inputs, full remat: less temporary memory.
    (row,) = bench_memory(cfg, remat=("full",), per_device_batch=4, workdir=str(tmp_path), compile_options=FAST)
    print(format_memory([row]))
    assert row["n_devices"] == 2 and row["batch_size"] == 8
    assert 0 < row["temp_gb"] < r["temp_gb"], (row["temp_gb"], r["temp_gb"])
    assert row["peak_gb"] > row["state_gb"] > 0 and row["fits"] and row["hbm_gb"] == 80.0
    assert row["budget"]["total_gb"] > row["state_gb"] and row["buffers"]["top"][0]["gb"] > 0  # explained


def test_infer_rows():
    from agra_jax.bench.infer import bench_infer

    rows = bench_infer(_tiny_demo(), batch_sizes=(2,), warmup=1, iters=2, compile_options=FAST)
    assert [r["batch_size"] for r in rows] == [2]
    for r in rows:
        assert 0 < r["model"]["median_s"] and 0 < r["with_vae"]["median_s"]
        assert r["chunks_per_s"] == pytest.approx(r["batch_size"] / r["with_vae"]["median_s"])


def test_loader_ratio_against_consumption():
    from agra_jax.bench.data import bench_loader, format_loader

    r = bench_loader(consume=2.0, batch_size=2, num_batches=1)
    assert r["ratio"] == pytest.approx(r["samples_per_s"] / 2.0)
    assert r["workers_for_1.5x"] >= 1 and "ratio" in format_loader(r)


def test_cli_help_lists_benchmarks():
    out = subprocess.run([sys.executable, "-m", "agra_jax.bench", "--help"], capture_output=True, text=True, check=True)
    for what in ("train", "memory", "infer", "data", "vae", "--compare-torch"):
        assert what in out.stdout
