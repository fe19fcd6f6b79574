"""``python -m agra_jax.convert``: argument handling and clear errors for a missing checkpoint item, an unknown
kind or a config that does not match the saved weights (all raised before anything is written)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys

import pytest

from agra_jax.config.errors import ConfigError
from agra_jax.convert.__main__ import main
from agra_jax.convert.keymaps import KeyMapError


def _partial_checkpoint(demo_checkpoint, dest, items):
    from agra_jax.policy import resolve_checkpoint

    step = resolve_checkpoint(demo_checkpoint)
    os.makedirs(dest)
    for item in items:
        shutil.copytree(os.path.join(step, item), os.path.join(dest, item))
    return str(dest)


def test_help_runs_as_a_module():
    out = subprocess.run(
        [sys.executable, "-m", "agra_jax.convert", "--help"], capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0 and "to-torch" in out.stdout and "to-jax" in out.stdout


@pytest.mark.parametrize("missing", ["stats", "config", "params"])
def test_missing_checkpoint_item(demo_checkpoint, tmp_path, missing):
    items = [i for i in ("params", "config", "stats") if i != missing]
    step = _partial_checkpoint(demo_checkpoint, tmp_path / "4", items)
    with pytest.raises(FileNotFoundError, match=rf"lacks item\(s\) \['{missing}'\]"):
        main(["to-torch", f"--checkpoint={step}", f"--out={tmp_path / 'out'}"])
    assert not os.path.exists(tmp_path / "out")


def test_not_a_checkpoint(tmp_path):
    with pytest.raises(FileNotFoundError, match="no checkpoint under"):
        main(["to-torch", f"--checkpoint={tmp_path}", f"--out={tmp_path / 'out'}"])


def test_config_weights_mismatch(demo_checkpoint, tmp_path):
    step = _partial_checkpoint(demo_checkpoint, tmp_path / "4", ("params", "config", "stats"))
    meta = os.path.join(step, "config", "metadata")
    with open(meta) as fh:
        config = json.load(fh)
    config["model"]["max_state_dim"] += 2  # the saved state encoder is narrower than this config's
    with open(meta, "w") as fh:
        json.dump(config, fh)
    with pytest.raises(KeyMapError, match=r"state_encoder.*shape"):
        main(["to-torch", f"--checkpoint={step}", f"--out={tmp_path / 'out'}"])
    assert not os.path.exists(tmp_path / "out")


def test_policy_assets_required(demo_checkpoint, tmp_path):
    step = _partial_checkpoint(demo_checkpoint, tmp_path / "4", ("params", "config", "stats"))
    with open(os.path.join(step, "stats", "metadata"), "w") as fh:
        json.dump({"mean": [0.0]}, fh)
    with pytest.raises(ValueError, match="policy assets"):
        main(["to-torch", f"--checkpoint={step}", f"--out={tmp_path / 'out'}"])


def test_bad_arguments(tmp_path, capsys):
    with pytest.raises(SystemExit):
        main(["to-torch", f"--checkpoint={tmp_path}", f"--out={tmp_path}", "--dtype=float16"])
    assert "invalid choice: 'float16'" in capsys.readouterr().err
    with pytest.raises(ConfigError, match="--set 'oops': expected FIELD=VALUE"):  # the CLI wrapper: exit 2
        main(["to-jax", "--kind=cosmos", f"--src={tmp_path}", f"--out={tmp_path}", "--set", "oops"])
    with pytest.raises(SystemExit) as exit_info:  # a refusal naming the flag (argparse: exit 2)
        main(["to-jax", "--kind=cosmos", f"--src={tmp_path / 'nothing'}", f"--out={tmp_path / 'o'}"])
    assert exit_info.value.code == 2 and f"--src={tmp_path / 'nothing'}: no such file" in capsys.readouterr().err
    with pytest.raises(FileNotFoundError, match="not a converted-weights directory"):
        main(["to-torch", f"--src={tmp_path}", f"--out={tmp_path / 'o'}"])
