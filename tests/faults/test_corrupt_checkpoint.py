"""Corrupt bytes in each checkpoint item: named, set aside as ``<step>.corrupt``, resumed from the newest intact
checkpoint; ``train.resume_step``; no intact checkpoint left; the policy-side reads verify the same checksums."""

from __future__ import annotations

import glob
import json
import os
import re
import subprocess
import sys

import pytest

from agra_jax.config.errors import ConfigError, FaultError
from agra_jax.training.checkpoints import CorruptCheckpointError, restore_params
from tests.faults.common import Records, copy_run, largest_file, losses, run, zero_bytes
from tests.helpers import REPO, xla_flags


def _zero_data(step_dir: str, item: str, offset: int) -> str:
    path = largest_file(os.path.join(step_dir, item, "ocdbt.process_0", "d"))
    zero_bytes(path, offset)
    return path


def _flip_recorded_crc(step_dir: str, item: str) -> str:
    """One bit of one array's recorded CRC32: the data decompresses cleanly and only the checksum sees that the
    bytes read are not the bytes written (zeroing data bytes lands on a zstd frame header in some layouts)."""
    path = os.path.join(step_dir, "checksums", "process_0.json")
    with open(path) as fh:
        record = json.load(fh)
    entries = next(iter(record["items"][item].values()))
    entries[0][1] ^= 1
    with open(path, "w") as fh:
        json.dump(record, fh)
    return path


# (item, how): a recorded checksum that does not match clean data; at offset 0 zstd fails
CORRUPTIONS = {
    "state-checksum": ("state", lambda d: _flip_recorded_crc(d, "state"), "CRC32"),
    "state-zstd": ("state", lambda d: _zero_data(d, "state", 0), "ZSTD"),
    "params": ("params", lambda d: _zero_data(d, "params", 4096), "CRC32|ZSTD"),
    "data": ("data", lambda d: zero_bytes(os.path.join(d, "data", "process_0-of-1.json"), 0, 3), "data"),
    "stats": ("stats", lambda d: zero_bytes(os.path.join(d, "stats", "metadata"), 10, 3), "JSON"),
    "checksums": ("checksums", lambda d: zero_bytes(os.path.join(d, "checksums", "process_0.json"), 0, 3), "checksum"),
}


@pytest.mark.parametrize("kind", sorted(CORRUPTIONS))
def test_corrupt_item_is_set_aside_and_the_previous_restored(kind, reference, restorer, tmp_path):
    work = copy_run(reference, str(tmp_path / "w"))
    item, corrupt, reason = CORRUPTIONS[kind]
    corrupt(os.path.join(work, "checkpoints", "6"))
    with Records() as rec:
        _, step = restorer(work)
    assert step == 3
    assert sorted(os.listdir(os.path.join(work, "checkpoints"))) == ["3", "6.corrupt"]
    assert f"checkpoints/6: item '{item}'" in rec.text and re.search(reason, rec.text), rec.text
    assert "resumed from step 3" in rec.text and "steps 4-6 are trained again" in rec.text


def test_corrupt_latest_resumes_to_the_uninterrupted_losses(reference, tmp_path):
    work = copy_run(reference, str(tmp_path / "w"))
    _zero_data(os.path.join(work, "checkpoints", "6"), "state", 4096)
    assert run(work, num_steps=6)["final_step"] == 6
    assert losses(work) == losses(reference)
    assert sorted(os.listdir(os.path.join(work, "checkpoints"))) == ["3", "6", "6.corrupt"]


def test_resume_step(reference, restorer, tmp_path):
    work = copy_run(reference, str(tmp_path / "w"))
    with pytest.raises(ConfigError, match=r"train.resume_step=5: no checkpoint .* steps \[3, 6\]"):
        restorer(work, resume_step=5)
    with Records() as rec:
        _, step = restorer(work, resume_step=3)
    assert step == 3 and "moved checkpoint step 6 aside" in rec.text
    assert sorted(os.listdir(os.path.join(work, "checkpoints"))) == ["3", "6.superseded"]


def test_no_intact_checkpoint_stops_in_one_paragraph(reference, restorer, tmp_path):
    work = copy_run(reference, str(tmp_path / "w"))
    for step in (3, 6):
        _zero_data(os.path.join(work, "checkpoints", str(step)), "state", 4096)
    with pytest.raises(FaultError, match="no intact checkpoint to resume from") as err:
        restorer(work)
    assert "\n" not in str(err.value) and "step 6 ->" in str(err.value) and "step 3 ->" in str(err.value)
    assert sorted(os.listdir(os.path.join(work, "checkpoints"))) == ["3.corrupt", "6.corrupt"]


def test_policy_reads_verify_the_parameters(reference, tmp_path):
    work = copy_run(reference, str(tmp_path / "w"), steps=(6,))
    restore_params(os.path.join(work, "checkpoints", "6"))  # intact: reads
    _zero_data(os.path.join(work, "checkpoints", "6"), "params", 4096)
    with pytest.raises(CorruptCheckpointError, match=r"checkpoints/6: item 'params'.*(CRC32|ZSTD)"):
        restore_params(os.path.join(work, "checkpoints", "6"))


def _cli(work: str, *extra: str) -> subprocess.CompletedProcess:
    env = dict(os.environ, JAX_PLATFORMS="cpu", XLA_FLAGS=xla_flags(1))
    args = ["--config=demo", f"--workdir={work}", "--config.model.preset=tiny", "--config.init.video_dit="]
    args += ["--config.init.allow_random=True", "--config.toyworld.episodes=4", "--config.train.batch_size=2"]
    args += ["--config.mesh.data=1", "--config.train.num_steps=6", "--config.train.checkpoint_every=3"]
    args += ["--config.train.log_every=1", "--config.vae.preset=micro"]
    args += ["--config.train.fast_compile=True", "--config.toyworld.eval_episodes=1", *extra]
    cmd = [sys.executable, "-m", "agra_jax.train", *args]
    return subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=600)


def test_cli_exit_codes(reference, tmp_path):
    work = copy_run(reference, str(tmp_path / "w"))
    bad = _cli(work, "--config.train.resume_step=5")
    assert bad.returncode == 2, bad.stderr[-3000:]
    assert "train.resume_step=5: no checkpoint" in bad.stderr and "[3, 6]" in bad.stderr
    for step in (3, 6):
        _zero_data(os.path.join(work, "checkpoints", str(step)), "state", 4096)
    fault = _cli(work)
    assert fault.returncode == 3, fault.stderr[-3000:]
    assert "no intact checkpoint to resume from" in fault.stderr and "Traceback" not in fault.stderr
    assert sorted(glob.glob(os.path.join(work, "checkpoints", "*.corrupt")))
