"""The launchers deliver signals to the training processes and end the job when one process fails, run
with stub ``srun`` / ``scontrol`` / ``gcloud`` / ``python`` on PATH (no scheduler, no JAX: seconds)."""

from __future__ import annotations

import os
import signal
import stat
import subprocess
import time

import pytest

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

# A stand-in for `python -m agra_jax.train ...`: records its start and any SIGTERM in $STUB_DIR, exits 0 on
# SIGTERM (as the training loop does after its checkpoint), and otherwise runs until killed, or for
# $STUB_FAIL_AFTER seconds then exits 7 when its --process_id is $STUB_FAIL_ID. Not killed, it ends after at least
# 60 s and records that in $STUB_DIR/ran_out.
TRAINER = r"""#!/usr/bin/env bash
id=0
for a in "$@"; do case "$a" in --process_id=*) id="${a#*=}";; esac; done
trap 'echo "$id" >> "$STUB_DIR/got_term"; exit 0' TERM
echo "$id" >> "$STUB_DIR/started"
if [ "${STUB_FAIL_ID:-x}" = "$id" ]; then sleep "${STUB_FAIL_AFTER:-1}"; exit 7; fi
for _ in $(seq 600); do sleep 0.1; done
echo "$id" >> "$STUB_DIR/ran_out"
"""


def _script(path, text: str) -> None:
    path.write_text(text)
    path.chmod(path.stat().st_mode | stat.S_IEXEC)


@pytest.fixture
def stubs(tmp_path):
    """A bin/ of stubs first on PATH, a venv whose activate puts it there, and the record dir."""
    bin_dir = tmp_path / "venv" / "bin"
    bin_dir.mkdir(parents=True)
    _script(bin_dir / "python", TRAINER)
    # srun runs its command (the real srun forwards the signals it receives to the tasks)
    _script(bin_dir / "srun", '#!/usr/bin/env bash\nwhile [[ "$1" == --* ]]; do shift; done\nexec "$@"\n')
    _script(bin_dir / "scontrol", '#!/usr/bin/env bash\necho "$*" >> "$STUB_DIR/scontrol"\n')
    # one TPU worker: gcloud ... --command CMD runs CMD here
    _script(
        bin_dir / "gcloud",
        '#!/usr/bin/env bash\nwhile [ "$#" -gt 0 ]; do [ "$1" = --command ] && exec bash -c "$2"; shift; done\n'
        "exit 9\n",
    )
    (bin_dir / "activate").write_text(f'export PATH="{bin_dir}:$PATH"\n')
    env = dict(os.environ, PATH=f"{bin_dir}:{os.environ['PATH']}", STUB_DIR=str(tmp_path))
    env.update(AGRA_VENV=str(tmp_path / "venv"), PYTHON=str(bin_dir / "python"))
    return tmp_path, env


def _records(root, name: str) -> list[str]:
    path = root / name
    return path.read_text().split() if path.exists() else []


def _wait_for(root, name: str, count: int, proc, timeout: float = 20.0) -> None:
    t0 = time.time()
    while len(_records(root, name)) < count:
        assert proc.poll() is None, f"launcher exited {proc.returncode} early: {proc.communicate()}"
        assert time.time() - t0 < timeout, f"{name}: {_records(root, name)}"
        time.sleep(0.05)


def _launch(cmd, env) -> subprocess.Popen:
    return subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def test_slurm_sbatch_forwards_sigterm_to_the_training_and_requeues(stubs):
    root, env = stubs
    env["SLURM_JOB_ID"] = "4242"
    proc = _launch(["bash", "launch/slurm.sbatch", "--config=configs/real.py", "--workdir=/w"], env)
    _wait_for(root, "started", 1, proc)
    proc.send_signal(signal.SIGTERM)  # what --signal=B:TERM@300 does: the batch shell only
    out, _ = proc.communicate(timeout=20)
    assert proc.returncode == 0, out
    assert _records(root, "got_term") == ["0"], out  # the training process heard it
    assert (root / "scontrol").read_text().strip() == "requeue 4242"
    script = open(os.path.join(REPO, "launch", "slurm.sbatch")).read()
    assert "#SBATCH --requeue" in script and "#SBATCH --signal=B:TERM@300" in script


def test_slurm_sbatch_without_signal_passes_the_exit_code_and_does_not_requeue(stubs):
    root, env = stubs
    env.update(SLURM_JOB_ID="4243", STUB_FAIL_ID="0", STUB_FAIL_AFTER="0")
    proc = _launch(["bash", "launch/slurm.sbatch", "--workdir=/w"], env)
    out, _ = proc.communicate(timeout=20)
    assert proc.returncode == 7, out
    assert _records(root, "scontrol") == []


def test_local_sh_forwards_sigterm_to_every_process(stubs):
    root, env = stubs
    proc = _launch(["bash", "launch/local.sh", "3", "1", "--workdir=/w"], env)
    _wait_for(root, "started", 3, proc)
    proc.send_signal(signal.SIGTERM)
    out, _ = proc.communicate(timeout=20)
    assert proc.returncode == 0, out
    assert sorted(_records(root, "got_term")) == ["0", "1", "2"], out


def test_local_sh_fails_the_job_when_one_process_fails(stubs):
    root, env = stubs
    env.update(STUB_FAIL_ID="1", STUB_FAIL_AFTER="1", AGRA_PEER_GRACE_S="1")
    t0 = time.time()
    proc = _launch(["bash", "launch/local.sh", "2", "1", "--workdir=/w"], env)
    out, _ = proc.communicate(timeout=120)
    assert proc.returncode == 7, out  # the failed process's code
    assert _records(root, "ran_out") == [], out  # the survivor was killed after the 1 s grace
    # 1 s to fail + 1 s grace, not the survivor's 60 s (CI's load once stretched the start-up to 30 s)
    assert time.time() - t0 < 60, out
    assert "process 1 exited with code 7" in out and "killing the processes still running" in out, out


def test_tpu_vm_sh_sends_sigterm_to_the_workers(stubs):
    root, env = stubs
    env.update(AGRA_PIDFILE=str(root / "train.pid"), AGRA_DIR=REPO)
    proc = _launch(["bash", "launch/tpu_vm.sh", "my-tpu", "us-central2-b", "--workdir=/w"], env)
    _wait_for(root, "started", 1, proc)
    proc.send_signal(signal.SIGTERM)
    out, _ = proc.communicate(timeout=20)
    assert proc.returncode == 0, out
    assert _records(root, "got_term") == ["0"], out
