"""Noise at import and start (issue 33, item 7): ``train --help`` and the demo's first step (tiny widths) put no
library warning on stderr -- no Python warning, no absl WARNING/ERROR record from a module outside agra_jax.
(XLA's C++ alarms, ``*.cc``, say that a compile was slow on a loaded machine, not that a call is wrong.)"""

from __future__ import annotations

import os
import re
import subprocess
import sys

from tests.e2e.cli import env
from tests.helpers import REPO

OURS = {name for _, _, files in os.walk(os.path.join(REPO, "agra_jax")) for name in files if name.endswith(".py")}
ABSL_RECORD = re.compile(r"^[WEF]\d{4} [\d:.]+\s+\d+ (?P<file>[\w.]+):\d+\] (?P<message>.*)")
FIRST_STEP = (
    "--config=demo", "--config.model.preset=tiny", "--config.init.video_dit=", "--config.init.allow_random=True",
    "--config.train.num_steps=1", "--config.train.batch_size=2", "--config.toyworld.episodes=2",
    "--config.toyworld.eval_episodes=0",
)  # fmt: skip


def library_warnings(stderr: str) -> list[str]:
    found = []
    for line in stderr.splitlines():
        record = ABSL_RECORD.match(line)
        if record and record["file"] not in OURS and not record["file"].endswith(".cc"):
            found.append(line)
        elif not record and re.search(r"\b[A-Z]\w*Warning\b|^WARNING", line):
            found.append(line)
    return found


def _train(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "agra_jax.train", *args], cwd=REPO, env=env(), capture_output=True, text=True,
        timeout=900,
    )  # fmt: skip


def test_library_warnings_are_recognised():
    assert library_warnings("W1222 09:23:23.703263 1397 type_handler_registry.py:108] Type handler registry")
    assert library_warnings("/x/y.py:3: FutureWarning: something")
    assert not library_warnings("I1222 09:22:56.316339 1397 recipe.py:44] wrote 4 toy-world episodes")
    assert not library_warnings("W1222 09:22:56.316339 1397 train.py:70] stopped at step 1 of 2")
    assert not library_warnings("E1222 09:35:07.666391   32142 slow_operation_alarm.cc:140] The operation took 8m")


def test_help_and_the_first_demo_step_are_quiet(tmp_path):
    run = _train("--help")
    assert run.returncode == 0 and not library_warnings(run.stderr), run.stderr[-3000:]
    run = _train(*FIRST_STEP, f"--workdir={tmp_path}")
    assert run.returncode == 0, run.stderr[-3000:]
    assert not library_warnings(run.stderr), "\n".join(library_warnings(run.stderr))
