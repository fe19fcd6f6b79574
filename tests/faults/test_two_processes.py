"""Checkpoint faults under two processes (``launch/local.sh 2 1``, data-parallel, the tiny preset, 3 steps,
a checkpoint every step), each followed by the same ``python -m agra_jax.train`` command on the same workdir:

* SIGKILL of process 1 inside the asynchronous save of step 2, as it starts serializing its arrays (process 0
  writes its own meanwhile; in data parallel process 1 owns no replica-0 shard, so a kill once array files are on
  disk can come after process 1 has reached orbax's commit barrier, and step 2 commits: seen 2026-12-22): process 0
  ends on its own (the dead peer, in its next step's collective or barrier), step 2 never commits, and the rerun
  removes the partial step, resumes from step 1 and ends with the losses of an uninterrupted two-process run;
* corrupt bytes that only one process reads: process 1's data-iterator file in step 3, a CRC32 of step 2 that
  only process 0 checks (it holds every replica-0 shard): both processes agree on each verdict, process 0 alone
  renames each to ``<step>.corrupt``, and the run resumes from step 1 with the uninterrupted losses.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time

import pytest

from tests.faults.common import copy_run, losses
from tests.helpers import REPO, once_per_run

STEPS = 3
ARGS = (
    "--config=configs/demo.py",
    "--config.model.preset=tiny",
    "--config.init.video_dit=",
    "--config.init.allow_random=True",
    "--config.vae.preset=micro",
    "--config.toyworld.episodes=4",
    "--config.toyworld.eval_episodes=0",  # no evaluation after training
    "--config.train.batch_size=2",
    "--config.mesh.data=2",
    f"--config.train.num_steps={STEPS}",
    "--config.train.checkpoint_every=1",
    "--config.train.log_every=1",
    "--config.train.loggers=",
    "--config.train.fast_compile=True",
)
RUN_TIMEOUT_S = 420
STEP_TIMEOUT_S = 240  # a step takes seconds; a run's compile (minutes when cold) is not under it


def _local(work: str, name: str, *, kill: str = "", heartbeat_s: int = 300) -> tuple[int, str, float]:
    """``launch/local.sh 2 1 ARGS --workdir=work``: ``(exit code, output, wall s)``. ``kill``: ``AGRA_FAULT_KILL``
    (:mod:`tests.faults.kill_train`). ``heartbeat_s``: 300 where no peer dies (a cold compile beside another
    job once starved 60 s heartbeats, tests/training/test_multihost_runs.py), the launcher's 60 where one does."""
    cache = os.path.abspath(os.environ["AGRA_TEST_XLA_CACHE"])
    env = dict(os.environ, PYTHON=sys.executable, AGRA_HEARTBEAT_TIMEOUT_S=str(heartbeat_s))
    env["AGRA_STEP_TIMEOUT_S"] = str(STEP_TIMEOUT_S)  # a stalled step ends its run with every thread's stack
    env["XLA_FLAGS"] = os.environ.get("AGRA_TEST_XLA_FLAGS", "")  # launch/local.sh adds devices and timeouts
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(REPO), env.get("PYTHONPATH")]))
    if kill:
        shim = os.path.join(os.path.dirname(work), "python_with_kill")
        with open(shim, "w") as fh:
            fh.write(f'#!/bin/sh\nexec "{sys.executable}" -m tests.faults.kill_train "$@"\n')
        os.chmod(shim, 0o755)
        env.update(PYTHON=shim, AGRA_FAULT_KILL=kill)
    cmd = ["bash", "launch/local.sh", "2", "1", *ARGS, f"--workdir={work}", f"--config.train.compilation_cache={cache}"]
    path = os.path.join(os.path.dirname(work), f"{name}.log")
    t0 = time.time()
    with open(path, "w") as log:  # a file: an unread pipe would block the processes' logging
        proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
        try:
            code = proc.wait(timeout=RUN_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            _kill_training(proc.pid)  # the launcher's output filters then flush what they hold, and it ends
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
            code = None
    wall = time.time() - t0
    with open(path) as fh:
        text = fh.read()
    assert code is not None, f"{name}: still running after {RUN_TIMEOUT_S} s\n{text[-6000:]}"
    return code, text, wall


def _kill_training(sid: int) -> None:
    """SIGKILL the training processes of the launcher's session ``sid`` (not its output filters)."""
    for pid in filter(str.isdigit, os.listdir("/proc")):
        try:
            with open(f"/proc/{pid}/cmdline", "rb") as fh:
                argv = fh.read().split(b"\0")
            if os.getsid(int(pid)) == sid and b"agra_jax.train" in argv:
                os.kill(int(pid), signal.SIGKILL)
        except (FileNotFoundError, ProcessLookupError):
            continue


def _lines(text: str, process: int) -> str:
    return "\n".join(line for line in text.splitlines() if line.startswith(f"[p{process}]"))


@pytest.fixture(scope="session")
def two_process_reference(tmp_path_factory) -> str:
    """One uninterrupted two-process run (checkpoints 1, 2, 3), trained once per test run."""

    def build(workdir: str) -> str:
        code, text, _ = _local(workdir, "reference")
        assert code == 0, text[-6000:]
        assert sorted(losses(workdir)) == list(range(1, STEPS + 1))
        return workdir

    return once_per_run(tmp_path_factory, "fault_reference_2p", build)


@pytest.mark.slow
@pytest.mark.usefixtures("one_cli_test_at_a_time")
def test_one_of_two_processes_killed_mid_save(two_process_reference, tmp_path):
    work = copy_run(two_process_reference, str(tmp_path / "w"), steps=(1,))
    root = os.path.join(work, "checkpoints")
    code, text, killed_s = _local(work, "killed", kill="first_array:1:2", heartbeat_s=60)
    end = time.time()
    died = re.search(r"fault_run: SIGKILL to process 1 at ([\d.]+)", text)
    assert code == 128 + signal.SIGKILL and died, text[-6000:]  # local.sh: the first failure's code
    assert "local.sh: process 1 exited with code 137" in text, text[-6000:]
    assert re.search(r"process 0 of 2 failed during", text), text[-6000:]  # ended on its own, named
    partial = [d for d in os.listdir(root) if d.startswith("2.orbax-checkpoint-tmp")]
    assert partial and sorted(d for d in os.listdir(root) if d.isdigit()) == ["1"], os.listdir(root)

    code, text, rerun_s = _local(work, "rerun")
    assert code == 0, text[-6000:]
    assert f"removed {root}/{partial[0]}" in _lines(text, 0), text[-6000:]
    for p in (0, 1):
        assert f"resumed from {work}/checkpoints/1" in _lines(text, p), text[-6000:]
    assert losses(work) == losses(two_process_reference)
    assert sorted(os.listdir(root)) == ["1", "2", "3"]
    print(
        f"killed run {killed_s:.0f} s (process 0 ended {end - float(died.group(1)):.1f} s after the kill, "
        f"launcher included); rerun {rerun_s:.0f} s; losses {losses(work)}"
    )


def _flip_recorded_crc(step_dir: str) -> str:
    """One bit of the first recorded CRC32 of the ``state`` item (process 0's file: it records every shard)."""
    path = os.path.join(step_dir, "checksums", "process_0.json")
    with open(path) as fh:
        record = json.load(fh)
    entries = next(v for v in record["items"]["state"].values() if v)
    entries[0][1] ^= 1
    with open(path, "w") as fh:
        json.dump(record, fh)
    return path


@pytest.mark.slow
@pytest.mark.usefixtures("one_cli_test_at_a_time")
def test_two_processes_agree_on_corrupt_checkpoints(two_process_reference, tmp_path):
    work = copy_run(two_process_reference, str(tmp_path / "w"), steps=(1, 2, 3))
    root = os.path.join(work, "checkpoints")
    with open(os.path.join(root, "1", "checksums", "process_1.json")) as fh:
        assert not any(json.load(fh)["items"]["state"].values()), "process 1 records no replica-0 shard"
    data_1 = os.path.join(root, "3", "data", "process_1-of-2.json")
    with open(data_1, "r+b") as fh:  # read by process 1 alone
        fh.write(b"\0\0\0")
    _flip_recorded_crc(os.path.join(root, "2"))  # checked by process 0 alone

    code, text, rerun_s = _local(work, "rerun")
    assert code == 0, text[-6000:]
    for p in (0, 1):  # every process states the same verdicts, naming the process that found each
        mine = _lines(text, p)
        assert re.search(rf"checkpoints/3: item 'data' .*\(process 1\); moved aside to {root}/3\.corrupt", mine), text
        assert re.search(rf"checkpoints/2: item 'state' .*CRC32.*\(process 0\); moved aside to {root}/2\.corrupt", mine)
        assert f"resumed from {work}/checkpoints/1" in mine, text[-6000:]
    assert sorted(os.listdir(root)) == ["1", "2", "2.corrupt", "3", "3.corrupt"]  # renamed once each
    assert losses(work) == losses(two_process_reference)
    print(f"rerun {rerun_s:.0f} s; losses {losses(work)}")
