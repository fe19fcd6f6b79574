"""Image-stored LeRobot datasets (``use_videos=False``) in v2.1 and v3.0: embedded PNG / JPEG bytes and path-only
files read back pixel for pixel, windows and stats as for video sets, corrupt or missing images named."""

import glob
import io
import logging
import os

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from PIL import Image

from agra_jax.data.config import DataError, SourceConfig
from agra_jax.data.normalize import Normalizer, compute_stats
from agra_jax.data.pipeline import make_train_iterator
from agra_jax.data.resize import resize
from agra_jax.data.sources.lerobot import LeRobotSource
from agra_jax.data.stats import mixture_stats
from agra_jax.data.synthetic import IMAGE_FORMS, TASKS, action_of, frame_image, state_of, write_lerobot
from agra_jax.data.windows import WindowSpec, make_window

LENGTHS = [7, 5, 9]
KEY = "observation.images.front"
CASES = [(v, f) for v in ("v2.1", "v3.0") for f in IMAGE_FORMS]


@pytest.fixture(scope="module", params=CASES, ids=[f"{v}-{f}" for v, f in CASES])
def dataset(request, tmp_path_factory):
    version, form = request.param
    root = write_lerobot(str(tmp_path_factory.mktemp("img") / "ds"), LENGTHS, version=version, images=form)
    return version, form, root


def open_source(root: str, **kw) -> LeRobotSource:
    return LeRobotSource(SourceConfig(name="toy", format="lerobot", path=root, **kw))


def decoded_reference(root: str, version: str, pos: int) -> np.ndarray:
    """Episode ``pos``'s frames decoded straight from the parquet cells with Pillow, in frame_index order."""
    files = sorted(glob.glob(f"{root}/data/chunk-000/*.parquet"))
    table = pa.concat_tables([pq.read_table(f) for f in files]).to_pylist()
    rows = sorted((r for r in table if r["episode_index"] == pos), key=lambda r: r["frame_index"])
    out = []
    for r in rows:
        cell = r[KEY]
        data = cell["bytes"] if cell["bytes"] is not None else open(os.path.join(root, cell["path"]), "rb").read()
        out.append(np.asarray(Image.open(io.BytesIO(data)).convert("RGB")))
    return np.stack(out)


def test_layout_is_lerobots_image_form(dataset):
    version, form, root = dataset
    assert not os.path.exists(f"{root}/videos") and os.path.isdir(f"{root}/images") == (form == "path")
    src = open_source(root)
    assert src.image_stored and src.video_key == KEY and src.version == version
    cell = pq.read_table(glob.glob(f"{root}/data/chunk-000/*.parquet")[0], columns=[KEY]).column(0)[0].as_py()
    assert set(cell) == {"bytes", "path"} and (cell["bytes"] is None) == (form == "path")


def test_frames_equal_the_decoded_images(dataset):
    version, form, root = dataset
    src = open_source(root)
    for pos, n in enumerate(LENGTHS):
        ref = decoded_reference(root, version, pos)
        idx = np.array([n - 1, 0, 3, 3, n // 2, n - 2])
        frames = src.frames(pos, idx)
        assert frames.dtype == np.uint8
        np.testing.assert_array_equal(frames, ref[idx])  # pixel for pixel
        truth = np.stack([frame_image(pos, t) for t in idx])
        if form == "jpeg":
            assert np.abs(frames.astype(int) - truth).max() <= 8
        else:
            np.testing.assert_array_equal(frames, truth)  # lossless PNG: the written frames


def test_windows_resize_and_frame_rule_as_video(dataset):
    version, _, root = dataset
    src = open_source(root)
    ident = Normalizer(None, {}, {"state": 5, "action": 4}, src.key_slices)
    pos, n = 2, LENGTHS[2]
    ref = decoded_reference(root, version, pos)
    for mode in ("stretch", "crop"):
        spec = WindowSpec(num_frames=4, frame_stride=2, action_horizon=5, image_size=(20, 24), resize_mode=mode,
                          max_state_dim=5, max_action_dim=4)  # fmt: skip
        for t in (0, n - 3, n - 1):
            w = make_window(src, ident, spec, pos, t, 0, {s: i for i, s in enumerate(TASKS)})
            clip = np.minimum(t + 2 * np.arange(4), n - 1)
            np.testing.assert_array_equal(w["video"], resize(ref[clip], (20, 24), mode))
            np.testing.assert_array_equal(w["state"], state_of(pos, n)[t])


def test_stats_exact(dataset):
    _, _, root = dataset
    stats = mixture_stats({"sources": [{"name": "toy", "format": "lerobot", "path": root}]})["toy"]
    state = np.concatenate([state_of(p, n) for p, n in enumerate(LENGTHS)])
    action = np.concatenate([action_of(p, n) for p, n in enumerate(LENGTHS)])
    assert stats["num_frames"] == sum(LENGTHS)
    for got, want in ((stats["state"], compute_stats(state)), (stats["action"], compute_stats(action))):
        assert got.keys() == want.keys()
        for k in want:
            np.testing.assert_array_equal(got[k], want[k], err_msg=k)


@pytest.mark.parametrize("version", ["v2.1", "v3.0"])
def test_corrupt_and_missing_images_are_named(tmp_path, version):
    root = write_lerobot(str(tmp_path / "emb"), LENGTHS, version=version, images="png")
    path = glob.glob(f"{root}/data/chunk-000/*1.parquet" if version == "v2.1" else f"{root}/data/chunk-000/*.parquet")
    table = pq.read_table(path[0])
    cells = table.column(KEY).to_pylist()
    rows = [i for i, e in enumerate(table.column("episode_index").to_pylist()) if e == 1]
    cells[rows[3]] = {"bytes": cells[rows[3]]["bytes"][:40], "path": cells[rows[3]]["path"]}  # truncated PNG
    table = table.set_column(table.column_names.index(KEY), KEY, pa.array(cells, table.schema.field(KEY).type))
    pq.write_table(table, path[0])
    src = open_source(root)
    with pytest.raises(DataError, match=rf"toy episode 1 \(.*{os.path.basename(path[0])}\): {KEY} frame 3: corrupt "
                                        r"image 'frame.000003.png' \(embedded bytes\)"):  # fmt: skip
        src.frames(1, np.array([0, 3]))
    np.testing.assert_array_equal(src.frames(1, np.array([2])), frame_image(1, 2)[None])

    root = write_lerobot(str(tmp_path / "paths"), LENGTHS, version=version, images="path")
    sep = "_" if version == "v2.1" else "-"
    missing = f"{root}/images/{KEY}/episode{sep}000002/frame{sep}000008.png"
    os.remove(missing)
    with pytest.raises(DataError, match=rf"toy episode 2 \(.*parquet\): {KEY} frame 8: missing image file {missing}"):
        open_source(root).frames(2, np.array([8]))


def test_skip_bad_episodes_skips_an_unreadable_image_episode(tmp_path, caplog):
    root = write_lerobot(str(tmp_path / "ds"), [6, 7, 5, 6], images="path")
    os.remove(f"{root}/images/{KEY}/episode_000001/frame_000006.png")  # its last frame
    cfg = {
        "sources": [{"name": "toy", "format": "lerobot", "path": root}],
        "image_size": (32, 48),
        "norm": {"state": "identity", "action": "identity"},
        "skip_bad_episodes": True,
    }
    with caplog.at_level(logging.WARNING, logger="agra_jax.data.pipeline"):
        it = make_train_iterator(cfg, batch_size_per_process=4, process_index=0, process_count=1, seed=0)
    msgs = [r.getMessage() for r in caplog.records]
    assert any("episode 1" in m and "frame_000006.png" in m for m in msgs), msgs
    assert any("skipped 1 of 4 episodes" in m for m in msgs)
    assert set(np.concatenate([next(it)["episode_index"] for _ in range(4)])) <= {0, 2, 3}
