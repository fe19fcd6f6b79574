"""Bad input: each case raises a DataError naming the file and episode; skip_bad_episodes logs and counts."""

import json
import logging
import os

import numpy as np
import pytest

from agra_jax.data.config import DataError, SourceConfig
from agra_jax.data.normalize import compute_stats
from agra_jax.data.pipeline import make_train_iterator
from agra_jax.data.sources.lerobot import LeRobotSource
from agra_jax.data.synthetic import action_of, frame_image, write_lerobot, write_video
from tests.data.fixtures import rewrite_episode_parquet

LENGTHS = [6, 7, 5, 6]


@pytest.fixture
def root(tmp_path):
    return write_lerobot(str(tmp_path / "ds"), LENGTHS)


def video(root, ep):
    return f"{root}/videos/chunk-000/observation.images.front/episode_{ep:06d}.mp4"


def parquet(root, ep):
    return f"{root}/data/chunk-000/episode_{ep:06d}.parquet"


def source(root) -> LeRobotSource:
    return LeRobotSource(SourceConfig(name="toy", format="lerobot", path=root))


def test_corrupt_video(root):
    with open(video(root, 1), "wb") as f:
        f.write(os.urandom(2000))
    with pytest.raises(DataError, match=r"toy episode 1 .*episode_000001.mp4"):
        source(root).frames(1, np.array([0, 2]))


def test_truncated_video(root):
    path = video(root, 2)
    data = open(path, "rb").read()
    with open(path, "wb") as f:
        f.write(data[: len(data) // 2])
    with pytest.raises(DataError, match=r"episode 2 .*episode_000002.mp4"):
        source(root).frames(2, np.arange(LENGTHS[2]))


def test_short_video(root):
    write_video(video(root, 0), [frame_image(0, t) for t in range(LENGTHS[0] - 2)], "libx264")
    src = source(root)
    src.frames(0, np.array([0, 3]))  # the frames that exist still decode
    with pytest.raises(DataError, match=r"episode 0 .*episode_000000.mp4 has no frame at t=0.5000s"):
        src.frames(0, np.array([0, LENGTHS[0] - 1]))


def test_missing_column(root):
    rewrite_episode_parquet(root, 3, LENGTHS[3], drop="action")
    with pytest.raises(DataError, match=r"toy episode 3 .*episode_000003.parquet lacks column\(s\) \['action'\]"):
        source(root).low_dim(3)


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_non_finite_actions(root, bad):
    act = action_of(1, LENGTHS[1])
    act[4, 2] = bad
    rewrite_episode_parquet(root, 1, LENGTHS[1], action=act)
    with pytest.raises(DataError, match=r"episode 1 .*episode_000001.parquet.*non-finite.*frame 4 dim 2"):
        source(root).low_dim(1)


def test_dims_disagree_with_modality(root):
    mod_path = f"{root}/meta/modality.json"
    mod = json.load(open(mod_path))
    mod["action"]["hand"]["end"] = 6  # action is 4-D
    json.dump(mod, open(mod_path, "w"))
    with pytest.raises(DataError, match=r"modality.json: action.hand slice \[3:6\] disagrees with 'action' of width 4"):
        source(root)


def test_parquet_width_disagrees_with_info(root):
    rewrite_episode_parquet(root, 2, LENGTHS[2], action=np.zeros((LENGTHS[2], 3), np.float32))
    with pytest.raises(DataError, match=r"episode 2 .*episode_000002.parquet.*column 'action' has shape \(5, 3\)"):
        source(root).low_dim(2)


def test_missing_stats(root, tmp_path):
    cfg = {"sources": [{"name": "toy", "format": "lerobot", "path": root}], "image_size": (32, 48)}
    kw = dict(batch_size_per_process=1, process_index=0, process_count=1, seed=0)
    with pytest.raises(DataError, match=r"source toy \(stats file <none.*no normalisation stats for 'state'"):
        make_train_iterator(cfg, **kw)
    with pytest.raises(DataError, match=r"stats file .*nope.json not found"):
        make_train_iterator(dict(cfg, stats_path=str(tmp_path / "nope.json")), **kw)
    json.dump({"format": "agra_jax.stats/1", "sources": {"other": {}}}, open(tmp_path / "s.json", "w"))
    with pytest.raises(DataError, match=r"stats file .*s.json holds sources \['other'\], not 'toy': it was written "
                       "for another mixture"):  # fmt: skip
        make_train_iterator(dict(cfg, stats_path=str(tmp_path / "s.json")), **kw)
    stats = json.load(open(tmp_path / "s.json"))
    stats["sources"]["toy"] = {g: compute_stats(np.zeros((3, 2))) for g in ("state", "action")}  # same name, 2 dims
    json.dump(stats, open(tmp_path / "s.json", "w"))
    with pytest.raises(DataError, match=r"source toy \(stats file .*s.json\): state stats have 2 dims, the data has 5"):
        make_train_iterator(dict(cfg, stats_path=str(tmp_path / "s.json")), **kw)


def test_skip_bad_episodes_logs_each_and_count(root, caplog):
    rewrite_episode_parquet(root, 1, LENGTHS[1], drop="observation.state")
    with open(video(root, 3), "wb") as f:
        f.write(b"not a video")
    cfg = {
        "sources": [{"name": "toy", "format": "lerobot", "path": root}],
        "image_size": (32, 48),
        "norm": {"state": "identity", "action": "identity"},
    }
    kw = dict(batch_size_per_process=4, process_index=0, process_count=1, seed=0)
    it = make_train_iterator(cfg, **kw)
    with pytest.raises(DataError):  # without the opt-in, the bad episodes fail loudly
        for _ in range(12):
            next(it)
    with caplog.at_level(logging.WARNING, logger="agra_jax.data.pipeline"):
        it = make_train_iterator(dict(cfg, skip_bad_episodes=True), **kw)
    msgs = [r.getMessage() for r in caplog.records]
    assert any("episode 1" in m and "observation.state" in m for m in msgs)
    assert any("episode 3" in m and "episode_000003.mp4" in m for m in msgs)
    assert any("skipped 2 of 4 episodes" in m for m in msgs)
    episodes = np.concatenate([next(it)["episode_index"] for _ in range(6)])
    assert set(episodes) == {0, 2}
