"""``launch/gpu_check.sh --smoke``: the GPU check's code path on CPU writes every section in the JSON schema, with
grain, tensorflow, PyAV, tensorboardX, torch and PIL unimportable (the train / memory / infer benchmarks need none);
a failure stops the run with exit 1 and keeps what was measured; sections past the deadline are skipped (exit 2)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from agra_jax.bench.synthetic import SMOKE_OVERRIDES
from tests.helpers import xla_flags

ROOT = Path(__file__).resolve().parents[2]


# Installed as sitecustomize.py: every Python process of the run finds these packages unimportable.
BLOCKER = """
import sys

BLOCKED = {"grain", "tensorflow", "tensorflow_datasets", "av", "tensorboardX", "torch", "PIL"}


class Block:
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in BLOCKED:
            raise ModuleNotFoundError(f"No module named {name!r} (blocked: the benchmarks must run without it)")


sys.meta_path.insert(0, Block())
"""


def _env(blocked: Path | None = None) -> dict[str, str]:
    """One CPU device, the test session's persistent XLA cache (identical programs compile once); with
    ``blocked`` (a directory) the loader's packages, torch and PIL cannot be imported."""
    path = str(ROOT)
    if blocked is not None:
        blocked.mkdir(exist_ok=True)
        (blocked / "sitecustomize.py").write_text(BLOCKER)
        path = f"{blocked}{os.pathsep}{path}"
    env = dict(os.environ, JAX_PLATFORMS="cpu", XLA_FLAGS=xla_flags(1), PYTHONPATH=path)
    if os.environ.get("AGRA_TEST_XLA_CACHE"):
        env["AGRA_JAX_CACHE_DIR"] = os.path.abspath(os.environ["AGRA_TEST_XLA_CACHE"])
    return env


def _timing(t: dict) -> None:
    assert 0 < t["min_s"] <= t["median_s"] <= t["p90_s"] and len(t["times"]) >= 1


@pytest.mark.slow
def test_gpu_check_smoke_writes_every_section(tmp_path):
    """The train, memory (budget, compiled memory, buffers) and infer paths, with the blocked packages."""
    out = tmp_path / "out"
    proc = subprocess.run(
        ["bash", str(ROOT / "launch/gpu_check.sh"), "--smoke", "--out", str(out)],
        capture_output=True, text=True, env=_env(tmp_path / "blocked"), timeout=600,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "[" in proc.stdout and "train: done" in proc.stdout  # timestamped progress
    report = json.loads((out / "gpu_check.json").read_text())
    assert report["schema"] == "agra_jax.gpu_check/1" and report["mode"] == "smoke" and report["status"] == "ok"
    assert report["finished"] and report["failure"] is None
    sections = report["sections"]
    assert list(sections) == ["env", "attention", "train", "infer_b1", "infer_b8", "infer_vae_b1", "train_alt"]
    assert sections.pop("train_alt")["status"] == "not_requested"  # the second remat policy: GPU runs only
    assert all(s["status"] == "ok" and s["seconds"] >= 0 for s in sections.values())

    env = sections["env"]["result"]
    assert env["backend"] == "cpu" and env["n_devices"] == 1 and env["versions"]["jax"]

    attention = sections["attention"]["result"]
    assert {"video self", "video cross (text)", "bridge self", "target encoder (dinov2)"} <= set(attention)
    for row in attention.values():
        assert row["cudnn"] == {"available": False, "why": "cuDNN attention needs a GPU (backend cpu)"}
        xla = row["xla"]
        assert xla["fwd_ms"] > 0 and xla["fwd_bwd_ms"] > 0
        assert xla["out_rel_err"] < 2e-2 and xla["grad_rel_err"] < 2e-2  # bf16 against fp32

    train = sections["train"]["result"]
    _timing(train["step"])
    assert train["per_device_batch"] >= 1 and train["batch_size"] == train["per_device_batch"] * train["n_devices"]
    assert train["compile_s"] > 0 and train["tflop_per_step"] > 0 and train["tflops_per_device"] > 0
    assert train["mfu"] is None and train["peak_tflops"] is None  # no bf16 peak for a CPU
    assert train["loss"] == train["loss"]  # finite on zero weights
    assert train["compiled_memory"]["peak_gb"] > 0 and train["budget"]["total_gb"] > 0
    assert train["video_remat"] == train["plan"][0]["video_remat"] and train["attempts"][-1]["outcome"] == "ran"
    assert "top" in train["buffers"] or "unavailable" in train["buffers"]  # a compilation-cache hit has no dump

    for name, batch, vae in (("infer_b1", 1, False), ("infer_b8", 2, False), ("infer_vae_b1", 1, True)):
        r = sections[name]["result"]
        assert r["batch_size"] == batch and r["with_vae"] is vae and r["compile_s"] > 0
        assert 0 < r["latency_ms_median"] <= r["latency_ms_p90"]
        _timing(r["timing"])

    table = (out / "gpu_check.md").read_text()
    assert "| section | figure | value |" in table and "step time median / p90" in table
    assert "latency per chunk, batch 1" in table


def test_gpu_check_stops_at_the_first_failure(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "agra_jax.bench", "check", "--smoke", f"--out={tmp_path}", "--config=configs/none.py"],
        capture_output=True, text=True, env=_env(), cwd=ROOT, timeout=300,
    )  # fmt: skip
    assert proc.returncode == 1, proc.stderr[-2000:]
    assert "configs/none.py" in proc.stderr  # the clear message names the cause
    report = json.loads((tmp_path / "gpu_check.json").read_text())
    assert report["status"] == "failed" and "configs/none.py" in report["failure"]["error"]
    assert report["sections"]["env"]["status"] == "ok"  # measured before the failure, kept
    assert report["sections"]["train"]["status"] == "pending"


def test_gpu_check_skips_what_the_deadline_leaves_no_time_for(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "agra_jax.bench", "check", "--smoke", f"--out={tmp_path}", "--deadline-s=5"],
        capture_output=True, text=True, env=_env(), cwd=ROOT, timeout=300,
    )  # fmt: skip
    assert proc.returncode == 2, proc.stdout[-2000:] + proc.stderr[-2000:]
    report = json.loads((tmp_path / "gpu_check.json").read_text())
    assert report["status"] == "incomplete" and report["sections"]["env"]["status"] == "ok"
    for name in ("attention", "train", "infer_b1", "infer_b8", "infer_vae_b1"):
        section = report["sections"][name]
        assert section["status"] == "skipped" and "deadline" in section["why"], (name, section)
    assert "skipped" in (tmp_path / "gpu_check.md").read_text()


def test_bench_memory_runs_without_the_loader_and_torch_packages(tmp_path):
    """The CLI entry (the smoke test above runs the train and infer functions, compiled, the same way)."""
    env = _env(tmp_path / "blocked")
    proc = subprocess.run([sys.executable, "-c", "import torch"], capture_output=True, text=True, env=env)
    assert proc.returncode != 0 and "blocked" in proc.stderr  # the blocker is in force in every process
    argv = ["memory", "--config=configs/real.py", *SMOKE_OVERRIDES, "--devices=1", "--per-device-batch=2"]
    code = (
        f"from agra_jax.bench.__main__ import main\nassert main({[*argv, '--remat=save_attn', '--no-compile']!r}) == 0"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=ROOT, timeout=300)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "analytic budget" in proc.stdout and "video DiT residuals (save_attn)" in proc.stdout
