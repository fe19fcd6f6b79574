"""A non-editable install used from outside the checkout (issue 33 item 2): the layouts tool, the shipped
recipes by name and by path, and the demo's assets come with the package."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys

from tests.helpers import REPO

# Run from a directory with no configs/ or agra_jax/ in it, importing only the installed copy.
CHECK = """
import os, sys
import agra_jax
from agra_jax.bench.__main__ import DEFAULT_CONFIG
from agra_jax.config.loader import load_config
assert agra_jax.__file__.startswith(sys.argv[1]), agra_jax.__file__
for spec in ("real:scale=tiny", "configs/real.py", "agra_jax/configs/sim.py:scale=tiny", *DEFAULT_CONFIG.values()):
    load_config(spec)
demo = load_config("demo")
assert os.path.isfile(os.path.join(demo.init.vae, "diffusion_pytorch_model.safetensors")), demo.init.vae
assert os.path.isfile(os.path.join(demo.init.video_dit, "config.json")), demo.init.video_dit
print("ok", load_config("real:scale=tiny").text.max_tokens)
"""


def test_installed_copy_works_from_anywhere(tmp_path):
    src, site, cwd = tmp_path / "src", tmp_path / "site", tmp_path / "elsewhere"
    skip = shutil.ignore_patterns("__pycache__", "*.egg-info", "build")
    shutil.copytree(REPO / "agra_jax", src / "agra_jax", ignore=skip)  # a build writes into its source tree
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(REPO / name, src / name)
    pip = [sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation", f"--target={site}"]
    subprocess.run([*pip, str(src)], check=True, capture_output=True, timeout=600)
    cwd.mkdir()
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"} | {"PYTHONPATH": str(site), "JAX_PLATFORMS": "cpu"}

    def run(*args: str) -> str:
        proc = subprocess.run([sys.executable, *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=300)
        assert proc.returncode == 0, f"{args}: exit {proc.returncode}\n{proc.stdout}\n{proc.stderr[-3000:]}"
        return proc.stdout

    assert "--out" in run("-m", "agra_jax.layouts", "--help")
    assert run("-c", CHECK, str(site)).split() == ["ok", "64"]
