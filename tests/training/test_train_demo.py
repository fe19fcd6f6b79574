"""End-to-end training on the toy world: logs, checkpoints, exact resume (in-process and after
SIGTERM / kill -9 of the CLI) and sharded == unsharded; multi-process runs: test_multihost_runs.py."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from tests.helpers import demo_config, xla_flags

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def _losses(workdir):
    with open(os.path.join(workdir, "metrics.jsonl")) as fh:
        return {r["step"]: r["loss"] for r in map(json.loads, fh)}


def _train(workdir, **train):
    from agra_jax.training.loop import train as run
    from tests.helpers import build_demo_task

    cfg = demo_config(**train)
    return run(cfg, workdir, build_demo_task(cfg, workdir))


def test_demo_checkpoint_has_everything(demo_checkpoint):
    ckpt = os.path.join(demo_checkpoint, "checkpoints", "4")
    for item in ("state", "params", "config", "stats", "data"):
        assert os.path.isdir(os.path.join(ckpt, item)), item
    records = [json.loads(line) for line in open(os.path.join(demo_checkpoint, "metrics.jsonl"))]
    assert [r["step"] for r in records] == [2, 4]
    for key in ("loss", "loss_video", "loss_action", "loss_agra", "lr", "step_time_s", "tflops_per_device"):
        assert key in records[0], key
    assert all(np.isfinite(r["loss"]) for r in records)


def test_closed_loop_evaluation_report(demo_checkpoint, tmp_path):
    from agra_jax.demo.recipe import evaluate

    evaluate(demo_checkpoint, ["semantic"], 1, str(tmp_path), execute=16)
    split = json.load(open(tmp_path / "eval.json"))["splits"]["semantic"]
    assert 0 <= split["success"] <= 1 and 0 <= split["grasp"] <= 1 and os.path.exists(split["grid"])
    assert np.isfinite(split["image_reliance"]) and split["noise_change"] > 0


@pytest.mark.slow
def test_stop_and_resume_equals_uninterrupted(tmp_path, demo_checkpoint):
    a = str(tmp_path / "a")
    assert _train(a, stop_after=2)["final_step"] == 2
    assert _train(a)["final_step"] == 4
    assert _losses(a) == _losses(demo_checkpoint)  # bit for bit, data iterator included


@pytest.mark.slow
def test_sharded_equals_unsharded(tmp_path, demo_checkpoint):
    from agra_jax.training.loop import train
    from tests.helpers import build_demo_task

    cfg = demo_config()
    cfg.mesh.data, cfg.mesh.fsdp = 1, 1  # one device
    work = str(tmp_path / "single")
    train(cfg, work, build_demo_task(cfg, work))
    single, sharded = _losses(work), _losses(demo_checkpoint)  # the fixture shards the batch over 2 devices
    assert single.keys() == sharded.keys()
    np.testing.assert_allclose(list(single.values()), list(sharded.values()), rtol=2e-5)


def _cli(workdir, *extra, devices=2):
    # 8 fake devices share 2 cores with the other tests: XLA:CPU's default 40 s collective timeout
    # aborted a healthy but starved run (all devices reached the rendezvous, just late).
    timeouts = "--xla_cpu_collective_timeout_seconds=1800 --xla_cpu_collective_call_terminate_timeout_seconds=1800"
    env = dict(
        os.environ,
        JAX_PLATFORMS="cpu",
        XLA_FLAGS=xla_flags(devices, timeouts),
        PYTHON=sys.executable,
    )
    args = [
        "--config=configs/demo.py",
        f"--workdir={workdir}",
        "--config.toyworld.episodes=6",
        "--config.toyworld.eval_episodes=0",
        "--config.train.batch_size=8",
        "--config.train.log_every=1",
        "--config.train.checkpoint_every=2",
        "--config.train.loggers=",
        "--config.vae.preset=micro",
        "--config.train.fast_compile=True",
        f"--config.train.compilation_cache={os.path.abspath(os.environ['AGRA_TEST_XLA_CACHE'])}",
        *extra,
    ]
    cmd = [sys.executable, "-m", "agra_jax.train", *args]
    # Output goes to a file: a pipe nobody reads fills up and blocks the child's logging threads.
    log = open(f"{workdir}.log", "a")
    proc = subprocess.Popen(
        cmd, cwd=REPO, env=env, stdout=log, stderr=subprocess.STDOUT, text=True, start_new_session=True
    )
    proc.log_path = log.name
    return proc


_FAULTHANDLER_FRAME = re.compile(r'^  File ".*", line \d+ in ')


def _tail(proc, lines: int = 30) -> str:
    """The last ``lines`` lines of each process's output ([pN]-prefixed by launch/local.sh), without
    faulthandler's frame dumps, so one process's crash dump cannot hide the other's traceback."""
    with open(proc.log_path) as fh:
        text = fh.read().splitlines()
    by_process: dict[str, list[str]] = {}
    for line in text:
        prefix = line[: line.index("]") + 1] if line.startswith("[p") and "]" in line else ""
        body = line[len(prefix) :]
        if _FAULTHANDLER_FRAME.match(body) or body.startswith(("Extension modules:", "Thread 0x")) or not body.strip():
            continue
        by_process.setdefault(prefix, []).append(line)
    return "\n".join(line for group in by_process.values() for line in group[-lines:])


def _wait_for(path, proc, timeout=600):
    t0 = time.time()
    while not os.path.exists(path):
        if proc.poll() is not None:
            raise AssertionError(f"training exited early:\n{_tail(proc)}")
        if time.time() - t0 > timeout:
            proc.kill()
            raise AssertionError(f"timed out waiting for {path}")
        time.sleep(0.2)


@pytest.mark.slow
@pytest.mark.usefixtures("one_cli_test_at_a_time")
def test_sigterm_and_kill9_resume_bit_exact(tmp_path):
    # One device: signals and resume are what this pins (sharding is pinned elsewhere); XLA:CPU's in-process
    # collectives between fake devices deadlocked here 2 runs in 3 (device threads in different all-reduces).
    steps = "--config.train.num_steps=8"
    work, ref = str(tmp_path / "run"), str(tmp_path / "ref")
    proc = _cli(ref, steps, devices=1)
    assert proc.wait(timeout=900) == 0, _tail(proc)
    with open(proc.log_path) as fh:  # orbax's absl INFO lines (~200 a demo run) stay out of the CLI's output
        assert not [line for line in fh if re.match(r"I\d{4} .*checkpoint", line)], "orbax INFO lines printed"
    # SIGTERM after the first checkpoint: the process checkpoints where it is and exits cleanly
    proc = _cli(work, steps, devices=1)
    _wait_for(os.path.join(work, "checkpoints", "2", "params"), proc)
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=300) == 0
    steps_after_term = sorted(int(s) for s in os.listdir(os.path.join(work, "checkpoints")) if s.isdigit())
    assert steps_after_term[-1] >= 2 and steps_after_term[-1] < 8
    # kill -9 mid-run: restart resumes from the latest complete checkpoint
    proc = _cli(work, steps, devices=1)
    target = steps_after_term[-1] + 2 - steps_after_term[-1] % 2
    _wait_for(os.path.join(work, "checkpoints", str(target), "params"), proc)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=60)
    proc = _cli(work, steps, devices=1)
    assert proc.wait(timeout=900) == 0, _tail(proc)
    assert _losses(work) == _losses(ref)
