"""The one config loader: ``--config.data.sources`` as JSON on every config (one or several sources, every
SourceConfig field), every DataConfig field settable from the command line, bad overrides named (issue 24,
items 7 and 9; issue 26, one loader)."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys

import pytest

from agra_jax.config.errors import ConfigError
from agra_jax.config.typed import data_config_from
from agra_jax.data.config import DataConfig, SourceConfig
from tests.helpers import REPO, config_file

# Every SourceConfig field, with values other than the defaults.
ROBOT = {
    "name": "robot",
    "format": "lerobot",
    "path": "/data/robot",
    "weight": 2.5,
    "embodiment_id": 3,
    "video_key": "video.ego_view",
    "state_keys": ["left_arm", "right_arm"],
    "action_keys": ["left_arm"],
    "language_key": "annotation.human.task_description",
    "split": "val",
    "data_dir": "/tfds",
    "episodes": [0, 2, 5],
    "norm": {"action.left_arm": "minmax", "state": "mean_std"},
}
SIM = {"name": "sim", "format": "rlds", "path": "/data/sim", "weight": 0.5}


def test_every_source_config_field_is_in_the_example():
    assert set(ROBOT) == {f.name for f in dataclasses.fields(SourceConfig)}


@pytest.mark.parametrize("name", ["demo", "real", "sim"])
@pytest.mark.parametrize("sources", [[ROBOT], [ROBOT, SIM]], ids=["one", "two"])
def test_json_sources_on_every_config(name, sources):
    config = config_file(name, "", f"--config.data.sources={json.dumps(sources)}")
    data = data_config_from(config, "/work")
    assert [s.name for s in data.sources] == [s["name"] for s in sources]
    robot = data.sources[0]
    assert robot == SourceConfig(
        **{
            **ROBOT,
            "state_keys": ("left_arm", "right_arm"),
            "action_keys": ("left_arm",),
            "episodes": (0, 2, 5),
            "norm": (("action.left_arm", "minmax"), ("state", "mean_std")),
        }
    )
    if len(sources) == 2:
        assert data.sources[1] == SourceConfig("sim", "rlds", "/data/sim", weight=0.5)


def test_bad_sources_are_named():
    with pytest.raises(ValueError, match="expected a JSON list"):
        config_file("demo", "", '--config.data.sources={"name": "robot"}')
    with pytest.raises(ValueError, match="double quotes"):
        config_file("demo", "", "--config.data.sources=[{'name': 'robot'}]")
    typo = [{"name": "r", "format": "lerobot", "path": "/d", "fps": 3}]
    config = config_file("demo", "", f"--config.data.sources={json.dumps(typo)}")
    with pytest.raises(ConfigError, match=r"sources\[0\]: unknown field\(s\) \['fps'\]"):
        data_config_from(config, "/work")
    config = config_file("demo", "", "--config.data.sources=[]")
    with pytest.raises(ConfigError, match="data.sources is empty"):
        data_config_from(config, "/work")
    with pytest.raises(ConfigError, match="data has no field 'sourcez'"):
        config_file("demo", "", "--config.data.sourcez=[]")


# One command-line value per DataConfig field (other than the default), and what DataConfig then holds.
DATA_FLAGS = {
    "num_frames": ("9", 9),
    "frame_stride": ("2", 2),
    "action_horizon": ("8", 8),
    "image_size": ("(48, 80)", (48, 80)),
    "resize_mode": ("crop", "crop"),
    "max_state_dim": ("3", 3),
    "max_action_dim": ("2", 2),
    "norm": ('(("state", "identity"), ("action", "mean_std"))', (("state", "identity"), ("action", "mean_std"))),
    "stats_path": ("{workdir}/s.json", "/work/s.json"),
    "skip_bad_episodes": ("True", True),
    "check_videos": ("False", False),
    "augment": ("True", True),
    "crop_scale": ("0.8", 0.8),
    "color_jitter": ("0.25", 0.25),
    "num_workers": ("2", 2),
    "read_threads": ("7", 7),
    "prefetch": ("5", 5),
}


def test_every_data_field_is_settable_from_the_command_line():
    assert set(DATA_FLAGS) | {"sources"} == {f.name for f in dataclasses.fields(DataConfig)}
    config = config_file("real", "", *(f"--config.data.{k}={v}" for k, (v, _) in DATA_FLAGS.items()),
                         f"--config.data.sources={json.dumps([SIM])}")  # fmt: skip
    data = data_config_from(config, "/work")
    assert {k: getattr(data, k) for k in DATA_FLAGS} == {k: want for k, (_, want) in DATA_FLAGS.items()}


def test_base_data_block_holds_dataconfig_defaults():
    from agra_jax.config.base import base_config

    block = base_config().data
    assert set(block) == {f.name for f in dataclasses.fields(DataConfig)}
    assert block.resize_mode == DataConfig.resize_mode and block.augment is False and block.norm == DataConfig.norm
    assert block.num_frames == 17 and block.frame_stride == 3 and tuple(block.image_size) == (192, 336)


def test_stats_command_takes_json_sources(tmp_path):
    """``python -m agra_jax.data.stats --config=... --config.data.sources='[...]'``: the CLI path of the loader."""
    from agra_jax.data.synthetic import write_lerobot

    root = write_lerobot(str(tmp_path / "ds"), [6, 5])
    sources = json.dumps([{"name": "mine", "format": "lerobot", "path": root}])
    out = tmp_path / "stats.json"
    run = subprocess.run(
        [sys.executable, "-m", "agra_jax.data.stats", "--config=configs/demo.py", f"--config.data.sources={sources}",
         f"--out={out}"],
        cwd=REPO, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert run.returncode == 0, run.stderr[-2000:]
    assert list(json.load(open(out))["sources"]) == ["mine"]
    typo = subprocess.run([sys.executable, "-m", "agra_jax.data.stats", "--config=configs/demo.py",
                           f"--config.data.source={sources}", f"--out={out}"],
                          cwd=REPO, capture_output=True, text=True, timeout=300)  # fmt: skip
    assert typo.returncode != 0 and "override --config.data.source: data has no field 'source'" in typo.stderr


def test_recipes_resolve_from_any_directory(tmp_path, monkeypatch):
    """``real``, ``real.py``, ``configs/real.py``, ``agra_jax/configs/real.py``: the shipped file, from anywhere;
    a file of that name where the user stands wins; an unknown name is refused naming the recipes."""
    from agra_jax.config.loader import RECIPES, load_config, resolve_config

    monkeypatch.chdir(tmp_path)
    shipped = os.path.join(RECIPES, "real.py")
    for form in ("real", "real.py", "configs/real.py", "./configs/real.py", "agra_jax/configs/real.py"):
        assert resolve_config(f"{form}:scale=tiny") == f"{shipped}:scale=tiny", form
    assert load_config("real:scale=tiny").text.max_tokens == 64
    (tmp_path / "configs").mkdir()
    (tmp_path / "configs" / "real.py").write_text("from agra_jax.configs.sim import get_config  # noqa: F401\n")
    assert resolve_config("configs/real.py") == "configs/real.py" and load_config("configs/real.py").name == "sim"
    assert resolve_config("other/real.py") == "other/real.py"
    with pytest.raises(FileNotFoundError, match="shipped recipe: demo, real, sim"):
        load_config("nope")
