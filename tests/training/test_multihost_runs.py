"""Multi-process runs end, on loopback (``launch/local.sh``, 2 processes x 4 fake CPU devices, the ``tiny``
preset), in one shared sequence of runs on one workdir:

1. the README's multi-process demo command, evaluation included, exits 0 (the reference losses);
2. SIGTERM to process 1 only: every process stops at the same step, checkpoints it once and exits 0;
3. the same command again, then ``kill -9`` of process 1: process 0 exits non-zero within the README's bound,
   naming the step it was in; no process is left; the steps it ran equal the reference's;
4. the same command in 1 process x 8 devices resumes the 2-process checkpoint (data position included) and
   continues with the reference's losses.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
NUM_STEPS = 5  # room after a SIGTERM stop at step 2 or 3 for a resumed step before the kill
# The README's command (launch/local.sh 2 4 ... tiny, fsdp=4) shrunk to a test: fewer episodes, one split.
ARGS = (
    "--config=configs/demo.py",
    f"--config.train.num_steps={NUM_STEPS}",
    "--config.mesh.data=2",
    "--config.mesh.fsdp=4",
    "--config.model.preset=tiny",
    "--config.init.video_dit=",
    "--config.init.allow_random=True",  # the tiny preset has no shipped weights
    "--config.toyworld.episodes=6",
    "--config.toyworld.eval_episodes=1",
    "--config.toyworld.eval_splits=('id',)",
    "--config.train.log_every=1",
    "--config.train.checkpoint_every=2",
    "--config.train.tensorboard=False",
    "--config.vae.preset=micro",
    "--config.train.fast_compile=True",
)
# README: a dead peer fails the job within 2 minutes on loopback.
PEER_DEATH_BOUND_S = 120


def _start(workdir: str, log_name: str, nproc: int) -> subprocess.Popen:
    cache = os.path.abspath(os.environ["AGRA_TEST_XLA_CACHE"])
    args = [*ARGS, f"--workdir={workdir}", f"--config.train.compilation_cache={cache}"]
    env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHON=sys.executable)
    if nproc > 1:
        env["XLA_FLAGS"] = ""  # launch/local.sh sets the device count and the timeouts
        cmd = ["bash", "launch/local.sh", str(nproc), "4", *args]
    else:
        timeouts = "--xla_cpu_collective_timeout_seconds=1800 --xla_cpu_collective_call_terminate_timeout_seconds=1800"
        env["XLA_FLAGS"] = f"--xla_force_host_platform_device_count=8 {timeouts}"
        cmd = [sys.executable, "-m", "agra_jax.train", *args]
    log = open(os.path.join(os.path.dirname(workdir), log_name), "w")  # a file: an unread pipe would block
    proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    proc.log_path = log.name
    return proc


def _log(proc) -> str:
    with open(proc.log_path) as fh:
        return fh.read()


def _tail(proc, lines: int = 40) -> str:
    """The last ``lines`` lines of each process's output (``[pN]``-prefixed by launch/local.sh)."""
    by_process: dict[str, list[str]] = {}
    for line in _log(proc).splitlines():
        by_process.setdefault(line[:4] if line.startswith("[p") else "", []).append(line)
    return "\n".join(line for group in by_process.values() for line in group[-lines:])


def _session(sid: int) -> list[str]:
    """Command lines of the processes still alive in session ``sid`` (the launcher's)."""
    out = []
    for pid in filter(str.isdigit, os.listdir("/proc")):
        try:
            with open(f"/proc/{pid}/stat") as fh:
                fields = fh.read().rsplit(")", 1)[1].split()
            if fields[0] != "Z" and int(fields[3]) == sid:
                with open(f"/proc/{pid}/cmdline", "rb") as fh:
                    out.append(fh.read().replace(b"\0", b" ").decode())
        except (FileNotFoundError, ProcessLookupError, IndexError):
            continue
    return out


def _nothing_left(proc, timeout: float = 10.0) -> None:
    """No process of the launcher's session outlives it (output pipes may take a moment to drain)."""
    t0 = time.time()
    while (left := _session(proc.pid)) and time.time() - t0 < timeout:
        time.sleep(0.2)
    assert not left, f"processes left running: {left}"


def _training_pid(proc, process_id: int) -> int:
    """The pid of training process ``process_id`` under the launcher."""
    for pid in filter(str.isdigit, os.listdir("/proc")):
        try:
            with open(f"/proc/{pid}/cmdline", "rb") as fh:
                argv = fh.read().split(b"\0")
            if os.getsid(int(pid)) == proc.pid and f"--process_id={process_id}".encode() in argv:
                return int(pid)
        except (FileNotFoundError, ProcessLookupError):
            continue
    raise AssertionError(f"no training process {process_id} under the launcher\n{_tail(proc)}")


def _losses(workdir: str) -> dict[int, float]:
    path = os.path.join(workdir, "metrics.jsonl")
    if not os.path.exists(path):
        return {}
    with open(path) as fh:
        return {r["step"]: r["loss"] for r in map(json.loads, fh) if "loss" in r}


def _wait_until(condition, proc, timeout: float, what: str) -> None:
    t0 = time.time()
    while not condition():
        if proc.poll() is not None:
            raise AssertionError(f"exited ({proc.returncode}) before {what}:\n{_tail(proc)}")
        if time.time() - t0 > timeout:
            os.killpg(proc.pid, signal.SIGKILL)
            raise AssertionError(f"timed out ({timeout} s) waiting for {what}:\n{_tail(proc)}")
        time.sleep(0.2)


def _finish(proc, timeout: float, what: str) -> int:
    try:
        return proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
        raise AssertionError(f"{what}: still running after {timeout} s\n{_tail(proc)}") from None


def _run_to_the_end(workdir: str, log_name: str, nproc: int, stall_s: int = 420) -> subprocess.Popen:
    """A run to its end (exit 0), started once more from a copy of ``workdir`` if still going after ``stall_s``:
    XLA:CPU's in-process collectives between fake devices deadlock now and then (docs/known_issues.md) where
    a healthy run takes ~2 min on the 2-core VM, however loaded. A second stall fails the test."""
    backup = f"{workdir}.before"
    if os.path.exists(workdir):
        shutil.copytree(workdir, backup)
    for attempt in range(2):
        proc = _start(workdir, f"{attempt}.{log_name}", nproc)
        try:
            code = proc.wait(timeout=stall_s)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
            shutil.rmtree(workdir)
            if os.path.exists(backup):
                shutil.copytree(backup, workdir)
            continue
        assert code == 0, _tail(proc)
        return proc
    pytest.fail(f"{workdir}: stalled twice ({stall_s} s each)\n{_tail(proc)}")


@pytest.fixture
def one_cli_test_at_a_time(tmp_path_factory):
    """Never alongside the other multi-process CLI tests, whichever xdist workers run them (the lock file of
    tests/training/test_train_demo.py)."""
    import fcntl

    root = tmp_path_factory.getbasetemp()
    root = root.parent if os.environ.get("PYTEST_XDIST_WORKER") else root  # shared by the workers
    with open(root / "cli_training.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        yield


def _steps(workdir: str) -> list[int]:
    root = os.path.join(workdir, "checkpoints")
    return sorted(int(s) for s in os.listdir(root) if s.isdigit() and os.path.isdir(os.path.join(root, s, "state")))


@pytest.mark.slow
@pytest.mark.usefixtures("one_cli_test_at_a_time")
def test_multihost_runs_end_and_resume_exactly(tmp_path):
    ref, work = str(tmp_path / "ref"), str(tmp_path / "run")

    # 1. the README's command, evaluation included: every process exits 0
    proc = _run_to_the_end(ref, "ref.log", 2)
    _nothing_left(proc)
    reference = _losses(ref)
    assert sorted(reference) == list(range(1, NUM_STEPS + 1))
    assert json.load(open(os.path.join(ref, "eval", "eval.json")))["splits"]["id"]["success"] >= 0

    # 2. SIGTERM to process 1 alone: all agree on one step, checkpoint it and exit 0
    proc = _start(work, "term.log", 2)
    _wait_until(lambda: 1 in _losses(work), proc, 600, "step 1")
    os.kill(_training_pid(proc, 1), signal.SIGTERM)
    t0 = time.time()
    assert _finish(proc, 300, "after SIGTERM to process 1") == 0, _tail(proc)
    term_s = time.time() - t0
    stopped = _steps(work)[-1]
    assert stopped < NUM_STEPS, "the run was not stopped"
    log = _log(proc)
    # (process 0's line may follow its progress bar's carriage returns on one output line: count, not prefixes)
    said = log.count(f"SIGTERM (process 1): checkpointed step {stopped}, exiting")
    assert said == 2, f"{said} of 2 processes said they stopped at step {stopped}:\n{_tail(proc)}"
    assert "evaluation skipped" in log
    _nothing_left(proc)

    # 3. the same command; kill -9 of process 1 once it has run a step: process 0 fails fast, naming its step
    proc = _start(work, "kill.log", 2)
    _wait_until(lambda: max(_losses(work), default=0) > stopped, proc, 600, f"step {stopped + 1}")
    victim = _training_pid(proc, 1)
    os.kill(victim, signal.SIGKILL)
    t0 = time.time()
    code = _finish(proc, PEER_DEATH_BOUND_S, "process 0 after kill -9 of process 1")
    death_to_exit_s = time.time() - t0
    assert code != 0
    log = _log(proc)
    # inside the step's collective (at once) or at its stop-agreement barrier (after the heartbeat timeout)
    assert re.search(r"process 0 of 2 failed during (barrier '[^']+' in )?train step \d", log), _tail(proc)
    _nothing_left(proc)
    after_kill = _losses(work)
    for step in range(stopped + 1, max(after_kill) + 1):  # the resumed steps equal the uninterrupted run's
        np.testing.assert_allclose(after_kill[step], reference[step], rtol=1e-6, err_msg=f"step {step}")
    resume_from = _steps(work)[-1]
    assert resume_from < NUM_STEPS, "process 1 was killed after the last step"

    # 4. the same command in 1 process x 8 devices: the 2-process checkpoint restores, data position included
    proc = _run_to_the_end(work, "one.log", 1)
    assert f"resumed from {work}/checkpoints/{resume_from}" in _log(proc)
    resumed = _losses(work)
    assert sorted(resumed) == list(range(1, NUM_STEPS + 1))
    for step in range(resume_from + 1, NUM_STEPS + 1):  # 1 x 8 vs 2 x 4 devices: the same maths, rtol as elsewhere
        np.testing.assert_allclose(resumed[step], reference[step], rtol=2e-5, err_msg=f"step {step}")
    print(
        f"SIGTERM to process 1 -> every process exited 0 in {term_s:.1f} s (stopped at step {stopped}); "
        f"kill -9 of process 1 -> process 0 exited {code} after {death_to_exit_s:.1f} s; "
        f"resumed from checkpoint {resume_from} in 1 process; losses: reference {reference}, "
        f"after the kill (2 processes) {after_kill}, resumed in 1 process {resumed}"
    )
    shutil.rmtree(ref, ignore_errors=True)
