"""Toy world LeRobot v2.1 export: read back with pyarrow + PyAV, meta consistency, masks, re-creation, CLI."""

from __future__ import annotations

import json
from fractions import Fraction
from pathlib import Path

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from agra_jax.toyworld import Scene, ToyWorldEnv, WorldError, read_ground_truth, read_scene, write_dataset
from agra_jax.toyworld.__main__ import main as cli_main
from agra_jax.toyworld.lerobot_writer import ANNOTATION_KEY, COLUMNS, VIDEO_KEY

H, W, FPS = 48, 80, 10


def _jsonl(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> tuple[Path, dict]:
    root = tmp_path_factory.mktemp("toy") / "ds"
    summary = write_dataset(root, 3, split="semantic", seed=5, height=H, width=W, fps=FPS)
    return root, summary


def _replay(root: Path, row: dict, actions: np.ndarray):
    """Re-create an episode from toyworld/episodes.jsonl and the parquet actions; returns frames, states, masks."""
    scene = Scene.from_dict(row["scene"])
    env = ToyWorldEnv(scene.split, scene.seed, H, W)
    obs = env.reset(scene=scene)
    frames, states, masks = [obs["image"]], [obs["state"]], [obs["mask"]]
    for a in actions[:-1]:
        obs, _, done, info = env.step(a)
        frames.append(obs["image"])
        states.append(obs["state"])
        masks.append(obs["mask"])
    assert done and info["success"]
    return np.stack(frames), np.stack(states), np.stack(masks), scene


def test_meta_files_are_consistent(dataset):
    root, summary = dataset
    info = json.loads((root / "meta/info.json").read_text())
    assert info["codebase_version"] == "v2.1" and info["fps"] == FPS
    assert info["total_episodes"] == 3 and info["total_videos"] == 3 and info["splits"] == {"train": "0:3"}
    assert info["data_path"] == "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
    assert info["video_path"] == "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
    feats = info["features"]
    assert set(feats) == set(COLUMNS) | {VIDEO_KEY}
    assert feats["observation.state"]["shape"] == [4] and feats["action"]["shape"] == [3]
    assert feats[VIDEO_KEY]["dtype"] == "video" and feats[VIDEO_KEY]["shape"] == [H, W, 3]
    assert feats[VIDEO_KEY]["info"]["video.codec"] == "h264" and feats[VIDEO_KEY]["info"]["video.fps"] == FPS
    episodes, tasks = _jsonl(root / "meta/episodes.jsonl"), _jsonl(root / "meta/tasks.jsonl")
    assert [e["episode_index"] for e in episodes] == [0, 1, 2]
    assert sum(e["length"] for e in episodes) == info["total_frames"] == summary["frames"]
    assert [t["task_index"] for t in tasks] == list(range(len(tasks))) == list(range(info["total_tasks"]))
    assert {e["tasks"][0] for e in episodes} == {t["task"] for t in tasks}
    modality = json.loads((root / "meta/modality.json").read_text())
    for group, width in (("state", 4), ("action", 3)):
        spans = sorted((v["start"], v["end"]) for v in modality[group].values())
        assert spans[0][0] == 0 and spans[-1][1] == width
        assert all(a[1] == b[0] for a, b in zip(spans, spans[1:], strict=False))
    assert modality["video"]["top"]["original_key"] == VIDEO_KEY
    assert "annotation." + next(iter(modality["annotation"])) == ANNOTATION_KEY
    ep_stats = _jsonl(root / "meta/episodes_stats.jsonl")
    stats = json.loads((root / "meta/stats.json").read_text())
    assert stats["action"]["count"] == [info["total_frames"]]
    assert np.asarray(stats[VIDEO_KEY]["mean"]).shape == (3, 1, 1)
    states = np.concatenate(
        [np.stack(pq.read_table(p)["observation.state"].to_pylist()) for p in sorted(root.glob("data/*/*.parquet"))]
    )
    np.testing.assert_allclose(stats["observation.state"]["mean"], states.mean(0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(stats["observation.state"]["std"], states.std(0), rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(stats["observation.state"]["q50"], np.quantile(states, 0.5, axis=0), rtol=1e-6)
    assert [s["episode_index"] for s in ep_stats] == [0, 1, 2]
    tw = json.loads((root / "toyworld/info.json").read_text())
    assert tw["split"] == "semantic" and tw["world"]["classes"][:4] == ["background", "table", "robot", "container"]


def test_parquet_video_and_masks_read_back(dataset):
    root, _ = dataset
    info = json.loads((root / "meta/info.json").read_text())
    tasks = {t["task_index"]: t["task"] for t in _jsonl(root / "meta/tasks.jsonl")}
    rows = _jsonl(root / "toyworld/episodes.jsonl")
    start = 0
    for ep, row in zip(_jsonl(root / "meta/episodes.jsonl"), rows, strict=True):
        i, n = ep["episode_index"], ep["length"]
        table = pq.read_table(root / info["data_path"].format(episode_chunk=0, episode_index=i))
        assert table.column_names == list(COLUMNS) and table.num_rows == n
        assert table.schema.field("observation.state").type == pa.list_(pa.float32(), 4)
        assert table.schema.field("action").type == pa.list_(pa.float32(), 3)
        assert table.schema.field("timestamp").type == pa.float32()
        for c in ("frame_index", "episode_index", "index", "task_index", ANNOTATION_KEY):
            assert table.schema.field(c).type == pa.int64()
        col = {c: table[c].to_numpy() for c in COLUMNS[2:]}
        assert np.array_equal(col["frame_index"], np.arange(n)) and np.all(col["episode_index"] == i)
        assert np.array_equal(col["index"], start + np.arange(n))
        np.testing.assert_allclose(col["timestamp"], np.arange(n) / FPS, atol=1e-6)
        assert np.all(col["task_index"] == col[ANNOTATION_KEY])
        assert tasks[int(col["task_index"][0])] == ep["tasks"][0] == row["scene"]["instruction"]
        assert col["next.done"].tolist() == [False] * (n - 1) + [True] and col["next.reward"][-1] == 1.0
        start += n
        state, action = np.stack(table["observation.state"].to_pylist()), np.stack(table["action"].to_pylist())
        assert (
            np.all(action[:, :2] >= -1)
            and np.all(action[:, :2] <= 1)
            and np.all((action[:, 2] >= 0) & (action[:, 2] <= 1))
        )
        np.testing.assert_array_equal(action[-1], [0, 0, 0])
        frames, states, inter, _ = _replay(root, row, action)
        np.testing.assert_allclose(state, states, atol=1e-6)  # actions re-create the states exactly
        video = root / info["video_path"].format(episode_chunk=0, video_key=VIDEO_KEY, episode_index=i)
        with av.open(str(video)) as c:
            stream = c.streams.video[0]
            assert stream.codec_context.name == "h264" and Fraction(stream.average_rate) == FPS
            decoded = [(float(f.pts * stream.time_base), f.to_ndarray(format="rgb24")) for f in c.decode(stream)]
        times, images = np.array([t for t, _ in decoded]), np.stack([im for _, im in decoded])
        np.testing.assert_allclose(times, col["timestamp"], atol=1e-3)
        assert images.shape == (n, H, W, 3)
        err = np.abs(images.astype(np.int16) - frames.astype(np.int16))
        assert err.max() <= 3 and err.mean() < 0.5, (err.max(), err.mean())
        masks = read_ground_truth(root, i)
        assert read_scene(root, i) == Scene.from_dict(row["scene"])
        assert masks["class_map"].shape == masks["instance_map"].shape == (n, H, W)
        assert masks["class_map"].dtype == np.uint8 and masks["interaction"].dtype == bool
        assert np.array_equal(masks["interaction"], inter)


def test_reads_back_through_the_data_reader(dataset):
    from agra_jax.data.config import SourceConfig
    from agra_jax.data.sources.lerobot import LeRobotSource

    root, _ = dataset
    src = LeRobotSource(SourceConfig(name="toy", format="lerobot", path=str(root), language_key=ANNOTATION_KEY))
    assert src.num_episodes == 3 and src.state_dim == 4 and src.action_dim == 3
    row = _jsonl(root / "toyworld/episodes.jsonl")[1]
    low = src.low_dim(1)
    frames, states, _, scene = _replay(root, row, low.action)
    np.testing.assert_allclose(low.state, states, atol=1e-6)
    assert set(low.instruction.tolist()) == {scene.instruction}
    idx = np.array([0, len(frames) // 2, len(frames) - 1])
    got = src.frames(1, idx)
    assert np.abs(got.astype(np.int16) - frames[idx].astype(np.int16)).max() <= 3


def test_cli_writes_a_dataset_and_rejects_bad_input(tmp_path, capsys):
    out = tmp_path / "cli"
    assert cli_main([f"--out={out}", "--episodes=1", "--split=instance", "--seed=2"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["episodes"] == 1 and summary["split"] == "instance"
    assert (out / "data/chunk-000/episode_000000.parquet").exists()
    assert (out / f"videos/chunk-000/{VIDEO_KEY}/episode_000000.mp4").exists()
    with pytest.raises(SystemExit) as refused:  # not empty, no --overwrite: a refusal (agra_jax.cli)
        cli_main([f"--out={out}", "--episodes=1"])
    assert refused.value.code == 2 and "not empty" in capsys.readouterr().err
    with pytest.raises(WorldError, match="width"):
        write_dataset(tmp_path / "bad", 1, width=90)
    with pytest.raises(WorldError, match="split"):
        write_dataset(tmp_path / "bad", 1, split="ood")
    assert not (tmp_path / "bad").exists()
