"""Refusals are paragraphs, not tracebacks (issue 33, item 3): every entry point ends bad input in one paragraph on
stderr naming the flag or field, with exit code 2 (``agra_jax.cli``); ``--debug`` shows the traceback. Each case
stops before anything compiles. (A changed-config resume: ``tests/training/test_resume_config.py``.)"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from tests.e2e.cli import env
from tests.helpers import REPO
from tests.policy.test_verify_inputs import _perturb_safetensors, trained  # noqa: F401  (a fixture)

NOWHERE = json.dumps([{"name": "robot", "format": "lerobot", "path": "/nonexistent/robot"}])
CASES = {
    "mistyped field": (["agra_jax.train", "--config=demo", "--workdir={tmp}", "--config.train.num_stepz=3"],
                       "train has no field 'num_stepz'"),
    "missing --workdir": (["agra_jax.train", "--config=demo"], "--workdir is required"),
    "unknown flag": (["agra_jax.train", "--config=demo", "--workdir={tmp}", "--bogus"], "'bogus'"),
    "missing config file": (["agra_jax.train", "--config=nope.py", "--workdir={tmp}"], "--config=nope.py"),
    "empty data.sources": (["agra_jax.train", "--config=real:scale=tiny", "--workdir={tmp}",
                            "--config.init.allow_random=True"], "data.sources is empty"),
    "missing dataset path": (["agra_jax.train", "--config=real:scale=tiny", "--workdir={tmp}",
                              "--config.init.allow_random=True", f"--config.data.sources={NOWHERE}"],
                             "data.sources[0].path=/nonexistent/robot"),
    "eval --checkpoint": (["agra_jax.eval", "--checkpoint={tmp}/none"], "--checkpoint={tmp}/none"),
    "serve --checkpoint": (["agra_jax.serve", "--checkpoint={tmp}/none"], "--checkpoint={tmp}/none"),
    "convert --checkpoint": (["agra_jax.convert", "to-torch", "--checkpoint={tmp}/none", "--out={tmp}/out"],
                             "--checkpoint={tmp}/none"),
    "convert --src": (["agra_jax.convert", "to-jax", "--kind=cosmos", "--src={tmp}/none", "--out={tmp}/out"],
                      "--src={tmp}/none"),
    "data.stats --path": (["agra_jax.data.stats", "--path={tmp}/none", "--out={tmp}/s.json"], "--path={tmp}/none"),
    "data.stats empty": (["agra_jax.data.stats", "--config=real", "--out={tmp}/s.json"], "data.sources is empty"),
    "bench --config": (["agra_jax.bench", "train", "--config=nope.py"], "--config=nope.py"),
}  # fmt: skip


def _run(args: list[str], tmp, extra_env: dict | None = None) -> subprocess.CompletedProcess:
    args = [a.replace("{tmp}", str(tmp)) for a in args]
    return subprocess.run(
        [sys.executable, "-m", *args], cwd=REPO, env=dict(env(), **(extra_env or {})), capture_output=True, text=True,
        timeout=300,
    )  # fmt: skip


def _refused(run: subprocess.CompletedProcess, field: str, code: int = 2) -> None:
    assert run.returncode == code and "Traceback" not in run.stderr, (run.returncode, run.stderr[-3000:])
    assert field in run.stderr and ": error: " in run.stderr, run.stderr[-3000:]


@pytest.mark.parametrize("case", sorted(CASES))
def test_bad_input_ends_in_one_paragraph_exit_2(case, tmp_path):
    args, field = CASES[case]
    _refused(_run(args, tmp_path), field.replace("{tmp}", str(tmp_path)))


def test_debug_shows_the_traceback(tmp_path):
    args, _ = CASES["missing dataset path"]
    for run in (_run([*args, "--debug"], tmp_path), _run(args, tmp_path, {"AGRA_DEBUG": "1"})):
        assert run.returncode == 1 and "Traceback" in run.stderr and "MissingPathError" in run.stderr


def test_a_changed_fingerprinted_file_is_refused(trained, tmp_path):  # noqa: F811
    step, vae, _, _ = trained
    _perturb_safetensors(os.path.join(vae, "diffusion_pytorch_model.safetensors"))
    for args in (["agra_jax.eval", f"--checkpoint={step}", f"--out={tmp_path}/eval"],
                 ["agra_jax.convert", "to-torch", f"--checkpoint={step}", f"--out={tmp_path}/torch"]):  # fmt: skip
        _refused(_run(args, tmp_path), "init.vae")
