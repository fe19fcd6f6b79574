"""Datasets written by lerobot itself (``LeRobotDataset.create`` / ``add_frame`` / ``save_episode`` / ``finalize``)
read by ``LeRobotSource`` exactly as lerobot's own reader returns them, stats equal to numpy over those frames, and
a run that trains, loads and evaluates on them.

Three sets: video-stored with lerobot's default codec (AV1) and every episode in one file (``from_timestamp``
offsets), video-stored h264 with one file per episode and two files per chunk (``chunk-000/file-001``,
``chunk-001/...``; data parquet likewise), and image-stored (``use_videos=False``: PNG bytes in the parquet). Video
frames are compared exactly: both sides decode with PyAV (lerobot's ``pyav`` backend); PNG is lossless, so
image-stored frames also equal the frames written.

Needs lerobot (``pip install "lerobot[dataset]==0.6.1"``, Python >= 3.12: the Python 3.12 lane of ``.ci/run``).
Without it these skip with that reason, unless ``AGRA_REQUIRE_LEROBOT=1`` (set by ``.ci/run`` on that lane), which
turns the skip into a failure.
"""

from __future__ import annotations

import glob
import importlib.util
import json
import os

import numpy as np
import pytest

from agra_jax.data.config import SourceConfig
from agra_jax.data.normalize import save_stats
from agra_jax.data.sources.lerobot import LeRobotSource
from agra_jax.data.stats import mixture_stats
from agra_jax.data.synthetic import FPS, H, W, action_of, frame_image, state_of
from tests.helpers import demo_config

INSTALL_HINT = 'lerobot is not installed (Python >= 3.12: pip install "lerobot[dataset]==0.6.1")'
KEY = "observation.images.front"
LENGTHS = [9, 6, 11, 8]
TASKS = ["pick the red cube", "open the drawer"]
STATE_DIM, ACTION_DIM = 4, 3
# name -> (use_videos, codec, several files): lerobot's default codec (libsvtav1), h264, image-stored
SETS = {"av1": (True, None, False), "h264": (True, "h264", True), "png": (False, None, False)}


def _need_lerobot():
    if importlib.util.find_spec("lerobot") is not None:
        return
    if os.environ.get("AGRA_REQUIRE_LEROBOT") == "1":
        pytest.fail(f"AGRA_REQUIRE_LEROBOT=1 but {INSTALL_HINT}")
    pytest.skip(INSTALL_HINT)


def _write(root: str, use_videos: bool, codec: str | None, several_files: bool) -> None:
    """One dataset through lerobot's recording API, frames and vectors from ``agra_jax.data.synthetic``."""
    from lerobot.configs.video import RGBEncoderConfig
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    camera = {"dtype": "video" if use_videos else "image", "shape": (H, W, 3), "names": ["height", "width", "channels"]}
    features = {
        KEY: camera,
        "observation.state": {"dtype": "float32", "shape": (STATE_DIM,), "names": None},
        "action": {"dtype": "float32", "shape": (ACTION_DIM,), "names": None},
    }
    kwargs = {}
    if codec:
        kwargs["rgb_encoder"] = RGBEncoderConfig(vcodec=codec)
    if several_files:  # every episode rolls over to a new data and video file
        kwargs.update(video_files_size_in_mb=1e-6, data_files_size_in_mb=1e-6)
    ds = LeRobotDataset.create(repo_id=f"local/{os.path.basename(root)}", fps=FPS, features=features, root=root,
                               use_videos=use_videos, video_backend="pyav", **kwargs)  # fmt: skip
    if several_files:
        ds.meta.update_chunk_settings(chunks_size=2)  # two files per chunk directory
    for ep, n in enumerate(LENGTHS):
        state, action = state_of(ep, n, STATE_DIM), action_of(ep, n, ACTION_DIM)
        for t in range(n):
            ds.add_frame({KEY: frame_image(ep, t), "observation.state": state[t], "action": action[t],
                          "task": TASKS[ep % 2]})  # fmt: skip
        ds.save_episode()
    ds.finalize()


def _lerobot_episodes(root: str) -> list[dict[str, np.ndarray]]:
    """Every episode as lerobot's reader returns it (``pyav`` backend): frames uint8 ``[T, H, W, 3]``, vectors."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset(f"local/{os.path.basename(root)}", root=root, video_backend="pyav", return_uint8=True)
    items = sorted((ds[i] for i in range(len(ds))), key=lambda it: (int(it["episode_index"]), int(it["frame_index"])))
    out = []
    for ep in range(len(LENGTHS)):
        rows = [it for it in items if int(it["episode_index"]) == ep]
        image = np.stack([it[KEY].numpy() for it in rows]).transpose(0, 2, 3, 1)  # CHW -> HWC
        if image.dtype != np.uint8:  # image-stored: float in [0, 1], from uint8
            image = np.round(image * 255).astype(np.uint8)
        out.append({
            "image": image,
            "state": np.stack([it["observation.state"].numpy() for it in rows]),
            "action": np.stack([it["action"].numpy() for it in rows]),
            "task": [it["task"] for it in rows],
            "frame_index": [int(it["frame_index"]) for it in rows],
        })  # fmt: skip
    return out


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    """``{name: (root, lerobot's episodes)}`` for the three sets."""
    _need_lerobot()
    base = tmp_path_factory.mktemp("lerobot_writer")
    out = {}
    for name, spec in SETS.items():
        root = str(base / name)
        _write(root, *spec)
        out[name] = root, _lerobot_episodes(root)
    return out


def _source(root: str) -> LeRobotSource:
    return LeRobotSource(SourceConfig(name="lr", format="lerobot", path=root))


def test_layouts_are_lerobots(written):
    av1, h264, png = (written[k][0] for k in SETS)
    assert glob.glob(f"{av1}/videos/{KEY}/chunk-*/file-*.mp4") == [f"{av1}/videos/{KEY}/chunk-000/file-000.mp4"]
    files = sorted(os.path.relpath(p, f"{h264}/videos/{KEY}") for p in glob.glob(f"{h264}/videos/{KEY}/*/*.mp4"))
    assert files == ["chunk-000/file-000.mp4", "chunk-000/file-001.mp4", "chunk-001/file-000.mp4",
                     "chunk-001/file-001.mp4"]  # fmt: skip
    assert len(glob.glob(f"{h264}/data/chunk-*/file-*.parquet")) == len(LENGTHS)
    assert not os.path.exists(f"{png}/videos") and glob.glob(f"{png}/data/chunk-000/file-000.parquet")
    for root, kind, codec in ((av1, "video", "av1"), (h264, "video", "h264"), (png, "image", None)):
        src = _source(root)
        assert src.version == "v3.0" and src.video_key == KEY and src.image_stored == (kind == "image")
        assert src.features[KEY]["dtype"] == kind and (src.state_dim, src.action_dim) == (STATE_DIM, ACTION_DIM)
        if codec:
            assert src.features[KEY]["info"]["video.codec"] == codec


@pytest.mark.parametrize("name", list(SETS))
def test_frames_and_vectors_equal_lerobots_reader(written, name):
    root, episodes = written[name]
    src = _source(root)
    assert src.num_episodes == len(LENGTHS) and src.instructions() == sorted(TASKS)
    for pos, (n, ref) in enumerate(zip(LENGTHS, episodes, strict=True)):
        assert src.episode_index(pos) == pos and src.length(pos) == n and ref["frame_index"] == list(range(n))
        low = src.low_dim(pos)
        np.testing.assert_array_equal(low.state, ref["state"])
        np.testing.assert_array_equal(low.action, ref["action"])
        np.testing.assert_array_equal(low.state, state_of(pos, n, STATE_DIM))
        assert list(low.instruction) == ref["task"] == [TASKS[pos % 2]] * n
        np.testing.assert_array_equal(src.frames(pos, np.arange(n)), ref["image"])  # pixel for pixel
        idx = np.array([n - 1, 0, 3, 3, n // 2])  # any order, repeats: the same frames
        np.testing.assert_array_equal(src.frames(pos, idx), ref["image"][idx])
        truth = np.stack([frame_image(pos, t) for t in range(n)])
        if name == "png":
            np.testing.assert_array_equal(ref["image"], truth)  # lossless: the frames written
        else:  # lossy codecs: still the right frame (channel 0 steps 9 levels per frame)
            np.testing.assert_allclose(ref["image"][..., 0].mean(axis=(1, 2)), 20 + 9 * np.arange(n), atol=4.0)


@pytest.mark.parametrize("name", list(SETS))
def test_stats_equal_numpy_over_lerobots_frames(written, name):
    root, episodes = written[name]
    stats = mixture_stats({"sources": [{"name": "lr", "format": "lerobot", "path": root}]})["lr"]
    assert stats["num_frames"] == sum(LENGTHS)
    for group in ("state", "action"):
        x = np.concatenate([ep[group] for ep in episodes]).astype(np.float64)
        q01, q99 = np.quantile(x, [0.01, 0.99], axis=0)
        want = {"min": x.min(0), "max": x.max(0), "q01": q01, "q99": q99, "mean": x.mean(0), "std": x.std(0)}
        assert stats[group].keys() == want.keys()
        for k, v in want.items():
            np.testing.assert_array_equal(stats[group][k], v, err_msg=f"{group} {k}")
    with open(os.path.join(root, "meta", "stats.json")) as fh:
        theirs = json.load(fh)  # lerobot's own (its quantiles are histogram estimates: not compared)
    for group, col in (("state", "observation.state"), ("action", "action")):
        for k in ("min", "max"):
            np.testing.assert_array_equal(stats[group][k], theirs[col][k], err_msg=f"{group} {k}")
        for k in ("mean", "std"):
            np.testing.assert_allclose(stats[group][k], theirs[col][k], rtol=1e-6, err_msg=f"{group} {k}")


@pytest.mark.slow
def test_lerobot_written_sets_train_load_and_evaluate(written, tmp_path):
    from agra_jax import eval as eval_cli
    from agra_jax.policy import load_policy
    from agra_jax.training.loop import train
    from agra_jax.training.task import build_task

    sources = [{"name": name, "format": "lerobot", "path": written[name][0], "embodiment_id": i}
               for i, name in enumerate(SETS)]  # fmt: skip
    cfg = demo_config(num_steps=2, log_every=1, checkpoint_every=2)
    cfg.toyworld.enabled = False
    cfg.model.variant = "wam"  # no AGRA target: the segmentation target reads toy-world masks only
    cfg.model.num_embodiments = len(SETS)
    cfg.data.sources = sources
    cfg.data.stats_path = str(tmp_path / "stats.json")
    save_stats(cfg.data.stats_path, mixture_stats({"sources": sources}))
    work = str(tmp_path / "run")
    task = build_task(cfg, work)
    seen = next(task.data_iterator(8, 0, 1))["embodiment_id"]
    assert set(seen.tolist()) == set(range(len(SETS))), seen  # the first batch reads every set

    last = train(cfg, work, task)
    assert last["final_step"] == 2 and np.isfinite(last["loss"]) and np.isfinite(last["loss_action"])

    policy = load_policy(work)
    for source in sources:
        out = str(tmp_path / f"eval_{source['name']}")
        args = ["--checkpoint", work, "--data", source["path"], "--episodes", "2", "--batch", "4", "--out", out]
        report = eval_cli.evaluate(eval_cli.parser().parse_args(args), policy=policy)["offline"]
        assert report["windows"] > 0 and np.isfinite(report["raw"]["mse"]), report
        assert os.path.exists(os.path.join(out, "eval_offline.json"))
