"""``bench memory --topology``: the train step compiled by libtpu for a TPU slice from this CPU host.

The tiny real recipe compiles for ``v5p:2x2x1`` through the README's command (JSON rows, fits the chip); a mesh
that does not fill the chips is refused in one line; the compiled step is the training loop's own step function.
Without libtpu these skip with the reason, unless ``AGRA_REQUIRE_LIBTPU=1`` (set by ``.ci/run`` on the lane whose
JAX matches libtpu), which turns the skip into a failure.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from agra_jax.bench.topology import INSTALL_HINT, have_libtpu, slice_name
from tests.helpers import REPO

ROW_KEYS = {
    "topology", "chips", "mesh", "remat", "head_remat", "attention", "per_device_batch", "argument_gb",
    "output_gb", "temp_gb", "peak_gb", "hbm_gb", "fits", "compile_s", "buffers",
}  # fmt: skip


def _need_libtpu():
    if have_libtpu():
        return
    if os.environ.get("AGRA_REQUIRE_LIBTPU") == "1":
        pytest.fail(f"AGRA_REQUIRE_LIBTPU=1 but {INSTALL_HINT}")
    pytest.skip(INSTALL_HINT)


def _bench(*args: str, timeout: float = 900) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "agra_jax.bench", "memory", *args]
    return subprocess.run(cmd, capture_output=True, text=True, cwd=REPO, timeout=timeout)


def test_slice_names():
    assert [slice_name(n) for n in ("v5p:2x2x1", "v5p:2x4x4", "v6e:8x8", "v4:2x4x4")] == [
        "v5p-8",
        "v5p-64",
        "v6e-64",
        "v4-64",
    ]


@pytest.mark.slow  # the whole tiny real step through the TPU compiler (~3 min on 2 cores)
def test_tiny_real_step_compiles_for_v5p_and_fits(tmp_path):
    _need_libtpu()
    out = tmp_path / "rows.json"
    proc = _bench(
        "--config=configs/real.py:scale=tiny",
        "--topology=v5p:2x2x1",
        "--config.train.batch_size=4",
        f"--json={out}",
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "Traceback" not in proc.stderr and "libtpu_init_utils" not in proc.stderr  # libtpu's start is quiet
    (row,) = json.loads(out.read_text())["rows"]
    assert ROW_KEYS <= set(row), ROW_KEYS - set(row)
    assert row["topology"] == "v5p:2x2x1" and row["chips"] == 4 and row["hbm_gb"] == 95.0
    assert row["mesh"] == {"data": 1, "fsdp": 4, "tensor": 1, "context": 1}  # the tiny recipe's fsdp=-1
    assert row["per_device_batch"] == 1 and row["remat"] == "save_attn"  # the config's own batch and policy
    assert 0 < row["peak_gb"] <= row["hbm_gb"] and row["fits"] is True
    assert row["peak_gb"] == pytest.approx(row["argument_gb"] + row["output_gb"] - row["alias_gb"] + row["temp_gb"])
    assert row["buffers"]["top"] and "train_step" in row["buffers"]["top"][0]["op_name"]  # the TPU's assignment
    assert "v5p:2x2x1 (4 chips)" in proc.stdout


def test_a_mesh_that_does_not_fill_the_chips_is_refused():
    _need_libtpu()
    proc = _bench("--config=configs/real.py:scale=tiny", "--topology=v5p:2x2x1", "--config.mesh.fsdp=3", timeout=300)
    assert proc.returncode == 2, proc.stderr[-3000:]
    assert "Traceback" not in proc.stderr
    assert "(1, 3, 1, 1)" in proc.stderr and "4 chips of v5p:2x2x1" in proc.stderr
    proc = _bench("--config=configs/real.py:scale=tiny", "--topology=v5p:2x2x1", "--config.train.batch_size=6")
    assert proc.returncode == 2 and "train.batch_size=6" in proc.stderr and "= 4" in proc.stderr


def test_without_libtpu_the_command_says_how_to_get_it(monkeypatch, capsys):
    """libtpu absent: one line naming the extra, exit 2, before anything is built."""
    from agra_jax.bench import __main__ as bench_main

    monkeypatch.setattr(bench_main, "have_libtpu", lambda: False)
    assert bench_main.main(["memory", "--topology=v5p:2x2x1"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and '.[tpu-aot]' in err and "--topology=v5p:2x2x1" in err


def test_the_compiled_step_is_the_training_loops_step(monkeypatch, tmp_path):
    """``bench memory`` / ``--topology`` compile what ``agra_jax.train`` runs: StepSetup's jitted function is the
    one :func:`agra_jax.training.loop.jit_train_step` builds, around ``make_train_step(task.loss_fn, ...)``."""
    from agra_jax.bench import train as bench_train
    from agra_jax.bench.synthetic import SMOKE_OVERRIDES
    from agra_jax.config.loader import load_config
    from agra_jax.training import loop
    from agra_jax.training.task import WAMTask

    made = []
    original = loop.make_train_step

    def spy(loss_fn, *args, **kwargs):
        made.append(loss_fn)
        return original(loss_fn, *args, **kwargs)

    monkeypatch.setattr(loop, "make_train_step", spy)
    config = load_config("configs/real.py", [*SMOKE_OVERRIDES, "--config.mesh.data=1"])
    setup = bench_train.StepSetup(config, str(tmp_path), donate=True)
    assert bench_train.jit_train_step is loop.jit_train_step
    assert len(made) == 1 and made[0].__func__ is type(setup.task).loss_fn
    assert setup.jitted.__wrapped__.__qualname__ == "make_train_step.<locals>.train_step"
    assert type(setup.task).loss_fn is WAMTask.loss_fn  # the synthetic task changes the data, not the loss
