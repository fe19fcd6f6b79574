"""SIGKILL during an asynchronous save (before the first array, mid-arrays, just before orbax's final rename):
the next start removes the partial step and resumes from the previous one, with the uninterrupted losses."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from tests.faults.common import Records, copy_run, losses, run
from tests.helpers import REPO, xla_flags


def _kill_run(work: str, moment: str) -> subprocess.CompletedProcess:
    env = dict(os.environ, JAX_PLATFORMS="cpu", XLA_FLAGS=xla_flags(1), PYTHONPATH=str(REPO))
    cmd = [sys.executable, "-m", "tests.faults.fault_run", f"--workdir={work}", "--from=3", "--to=6"]
    cmd.append(f"--kill={moment}")
    return subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=600)


@pytest.mark.parametrize("moment", ["first_array", "mid_arrays", "commit"])
def test_kill_during_async_save(moment, reference, restorer, tmp_path):
    work = copy_run(reference, str(tmp_path / "w"), steps=(3,))
    proc = _kill_run(work, moment)
    assert proc.returncode == -9, proc.stderr[-3000:]
    root = os.path.join(work, "checkpoints")
    partial = [d for d in os.listdir(root) if d.startswith("6.orbax-checkpoint-tmp")]
    assert partial and "6" not in os.listdir(root), os.listdir(root)
    if moment == "mid_arrays":  # the full rerun: cleaned, resumed from 3, the uninterrupted losses
        with Records() as rec:
            assert run(work)["final_step"] == 6
        assert losses(work) == losses(reference)
        assert sorted(os.listdir(root)) == ["3", "6"]
    else:
        with Records() as rec:
            _, step = restorer(work)
        assert step == 3 and sorted(os.listdir(root)) == ["3"]
    assert f"removed {root}/{partial[0]}" in rec.text, rec.text
