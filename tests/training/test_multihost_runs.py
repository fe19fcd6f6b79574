"""Multi-process runs end, on loopback (``launch/local.sh``, 2 processes x 1 CPU device, data-parallel, the
``tiny`` preset), in one shared sequence of runs on one workdir:

1. the README's multi-process demo command, evaluation included, exits 0 (the reference losses);
2. SIGTERM to process 1 only: every process stops at the same step, checkpoints it once and exits 0;
3. the same command again, then ``kill -9`` of process 1: process 0 exits non-zero within the README's bound,
   naming the step it was in; no process is left; the steps it ran equal the reference's;
4. the same command in 1 process x 8 devices (data-parallel) resumes the 2-process checkpoint (data position
   included) and continues with the reference's losses.

One device per process, data-parallel (one all-reduce of the gradients per step): XLA:CPU's gloo collectives
between several fake devices of a process, and its reduce-scatter (FSDP), abort or hang now and then
(docs/known_issues.md). A phase that fails with a stall or starved heartbeats (the same page) is run
once more from its workdir as it was, and says so; a second failure, or any other, fails the test.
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

from tests.helpers import xla_flags

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
NUM_STEPS = 5  # room after a SIGTERM stop at step 2 or 3 for a resumed step before the kill
# The README's command (launch/local.sh 2 1 ... tiny, data=2) shrunk to a test: fewer episodes, one split.
ARGS = (
    "--config=configs/demo.py",
    f"--config.train.num_steps={NUM_STEPS}",
    "--config.mesh.data=2",
    "--config.mesh.fsdp=1",
    "--config.model.preset=tiny",
    "--config.init.video_dit=",
    "--config.init.allow_random=True",  # the tiny preset has no shipped weights
    "--config.toyworld.episodes=6",
    "--config.toyworld.eval_episodes=1",
    "--config.toyworld.eval_splits=('id',)",
    "--config.train.log_every=1",
    "--config.train.checkpoint_every=2",
    "--config.train.loggers=",
    "--config.vae.preset=micro",
    "--config.train.fast_compile=True",
)
# README: a dead peer fails the job within 2 minutes on loopback.
PEER_DEATH_BOUND_S = 120


def _start(workdir: str, log_name: str, nproc: int, heartbeat_s: int = 300) -> subprocess.Popen:
    """``heartbeat_s``: launch/local.sh's heartbeat timeout. Its default (60 s) only where a peer is killed: in
    CI a cold compile beside the other xdist worker once starved both processes' heartbeats for over 60 s
    (2026-12-18), and the runs that must end normally have no dead peer to detect."""
    cache = os.path.abspath(os.environ["AGRA_TEST_XLA_CACHE"])
    args = [*ARGS, f"--workdir={workdir}", f"--config.train.compilation_cache={cache}"]
    env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHON=sys.executable, AGRA_HEARTBEAT_TIMEOUT_S=str(heartbeat_s))
    if nproc > 1:
        env["XLA_FLAGS"] = os.environ.get("AGRA_TEST_XLA_FLAGS", "")  # launch/local.sh adds devices and timeouts
        cmd = ["bash", "launch/local.sh", str(nproc), "1", *args]
    else:
        timeouts = "--xla_cpu_collective_timeout_seconds=1800 --xla_cpu_collective_call_terminate_timeout_seconds=1800"
        env["XLA_FLAGS"] = xla_flags(8, timeouts)
        cmd = [sys.executable, "-m", "agra_jax.train", *args, "--config.mesh.data=8"]  # 8 devices, data-parallel
    log = open(os.path.join(os.path.dirname(workdir), log_name), "w")  # a file: an unread pipe would block
    proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    proc.log_path = log.name
    _STARTED.append(proc)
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


class _Stalled(AssertionError):
    """A run still going after its bound: XLA:CPU's fake-device collectives deadlocked (docs/known_issues.md)."""


# The coordination service's line when a cold compile beside another job starved every heartbeat
# (docs/known_issues.md): a healthy run's failure, like a stall.
STARVED_HEARTBEATS = "stopped sending heartbeats"
_STARTED: list[subprocess.Popen] = []  # the runs of the current phase (``_start`` records them)


def _healthy_run_failure(err: AssertionError) -> str | None:
    """``"stalled"`` / ``"heartbeats starved"`` when ``err`` is one of those, else ``None``."""
    if isinstance(err, _Stalled):
        return "stalled"
    return "heartbeats starved" if any(STARVED_HEARTBEATS in _log(p) for p in _STARTED) else None


def _phase(workdir: str, run):
    """``run(prefix)`` (``prefix``: of its log names), once more from a copy of ``workdir`` as it was if the first
    attempt stalls or its heartbeats starve; any other failure, or a second one, fails the test. A healthy phase
    takes ~2 min on the 2-core VM, however loaded."""
    backup = f"{workdir}.before"
    shutil.rmtree(backup, ignore_errors=True)
    if os.path.exists(workdir):
        shutil.copytree(workdir, backup)
    for attempt in range(2):
        _STARTED.clear()
        try:
            return run(f"{attempt}.")
        except AssertionError as err:
            failure = _healthy_run_failure(err)
            for proc in _STARTED:
                if proc.poll() is None:
                    os.killpg(proc.pid, signal.SIGKILL)
                    proc.wait()
            if failure is None or attempt == 1:
                raise
            print(f"{workdir}: {failure} (docs/known_issues.md): the phase once more")
            shutil.rmtree(workdir, ignore_errors=True)
            if os.path.exists(backup):
                shutil.copytree(backup, workdir)


def _run_to_the_end(workdir: str, log_name: str, nproc: int, stall_s: int = 420) -> subprocess.Popen:
    """A run to its end (exit 0); :class:`_Stalled` if still going after ``stall_s``."""
    proc = _start(workdir, log_name, nproc)
    try:
        code = proc.wait(timeout=stall_s)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
        raise _Stalled(f"{workdir}: stalled ({stall_s} s)\n{_tail(proc)}") from None
    assert code == 0, _tail(proc)
    return proc


def _steps(workdir: str) -> list[int]:
    root = os.path.join(workdir, "checkpoints")
    return sorted(int(s) for s in os.listdir(root) if s.isdigit() and os.path.isdir(os.path.join(root, s, "state")))


@pytest.mark.slow
@pytest.mark.usefixtures("one_cli_test_at_a_time")
def test_multihost_runs_end_and_resume_exactly(tmp_path):
    ref, work = str(tmp_path / "ref"), str(tmp_path / "run")

    # 1. the README's command, evaluation included: every process exits 0
    proc = _phase(ref, lambda prefix: _run_to_the_end(ref, f"{prefix}ref.log", 2))
    _nothing_left(proc)
    reference = _losses(ref)
    assert sorted(reference) == list(range(1, NUM_STEPS + 1))
    assert json.load(open(os.path.join(ref, "eval", "eval.json")))["splits"]["id"]["success"] >= 0

    # 2. SIGTERM to process 1 alone: all agree on one step, checkpoint it and exit 0
    def sigterm_process_1(prefix: str):
        proc = _start(work, f"{prefix}term.log", 2)
        _wait_until(lambda: 1 in _losses(work), proc, 600, "step 1")
        os.kill(_training_pid(proc, 1), signal.SIGTERM)
        t0 = time.time()
        assert _finish(proc, 300, "after SIGTERM to process 1") == 0, _tail(proc)
        return proc, time.time() - t0

    proc, term_s = _phase(work, sigterm_process_1)
    stopped = _steps(work)[-1]
    assert stopped < NUM_STEPS, "the run was not stopped"
    log = _log(proc)
    # (process 0's line may follow its progress bar's carriage returns on one output line: count, not prefixes)
    said = log.count(f"SIGTERM (process 1): checkpointed step {stopped}, exiting")
    assert said == 2, f"{said} of 2 processes said they stopped at step {stopped}:\n{_tail(proc)}"
    assert "evaluation skipped" in log
    _nothing_left(proc)

    # 3. the same command; kill -9 of process 1 once it has run a step: process 0 fails fast, naming its step
    def run_past_the_stop(prefix: str):
        proc = _start(work, f"{prefix}kill.log", 2, heartbeat_s=60)  # the README's bound: the launcher's default
        _wait_until(lambda: max(_losses(work), default=0) > stopped, proc, 600, f"step {stopped + 1}")
        return proc

    proc = _phase(work, run_past_the_stop)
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
    proc = _phase(work, lambda prefix: _run_to_the_end(work, f"{prefix}one.log", 1))
    assert f"resumed from {work}/checkpoints/{resume_from}" in _log(proc)
    resumed = _losses(work)
    assert sorted(resumed) == list(range(1, NUM_STEPS + 1))
    for step in range(resume_from + 1, NUM_STEPS + 1):  # 1 x 8 vs 2 x 1 devices: the same maths, rtol as elsewhere
        np.testing.assert_allclose(resumed[step], reference[step], rtol=2e-5, err_msg=f"step {step}")
    print(
        f"SIGTERM to process 1 -> every process exited 0 in {term_s:.1f} s (stopped at step {stopped}); "
        f"kill -9 of process 1 -> process 0 exited {code} after {death_to_exit_s:.1f} s; "
        f"resumed from checkpoint {resume_from} in 1 process; losses: reference {reference}, "
        f"after the kill (2 processes) {after_kill}, resumed in 1 process {resumed}"
    )
    shutil.rmtree(ref, ignore_errors=True)
