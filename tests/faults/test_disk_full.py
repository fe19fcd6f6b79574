"""A full disk during a save (a small tmpfs under WORKDIR/checkpoints): the pre-save warning, one paragraph
(exit 3 via FaultError), the previous checkpoint intact, and a rerun after freeing space resumes exactly."""

from __future__ import annotations

import os
import shutil
import subprocess

import pytest

from agra_jax.training.checkpoints import DiskFullError, dir_bytes
from tests.faults.common import Records, losses, run


@pytest.fixture
def small_disk(tmp_path, reference):
    mount = tmp_path / "w" / "checkpoints"
    mount.mkdir(parents=True)
    size = int(dir_bytes(os.path.join(reference, "checkpoints", "3")) * 1.5)
    result = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(mount)], capture_output=True)
    if result.returncode:
        pytest.skip(f"cannot mount a tmpfs (needs root): {result.stderr.decode().strip()}")
    yield str(mount)
    subprocess.run(["umount", str(mount)], check=True)


def test_disk_full_then_rerun_resumes_exactly(reference, small_disk, tmp_path):
    work = str(tmp_path / "w")
    shutil.copytree(reference, work, ignore=shutil.ignore_patterns("checkpoints"), dirs_exist_ok=True)
    shutil.copytree(os.path.join(reference, "checkpoints", "3"), os.path.join(small_disk, "3"))
    with Records() as rec, pytest.raises(DiskFullError) as err:
        run(work)
    message = str(err.value)
    assert "\n" not in message and "while writing checkpoint step 6" in message, message
    assert "last complete checkpoint is step 3" in message and "one checkpoint takes" in message
    assert "checkpoint step 6 may not fit" in rec.text and "short by" in rec.text, rec.text
    subprocess.run(["mount", "-o", "remount,size=64m", small_disk], check=True)  # space freed
    with Records() as rec:
        assert run(work)["final_step"] == 6
    assert "never committed" in rec.text, rec.text  # the half-written step 6, removed
    assert losses(work) == losses(reference)
    assert sorted(os.listdir(small_disk)) == ["3", "6"]
