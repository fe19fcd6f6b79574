"""LeRobot v2.1 / v3.0 (h264 and AV1) read back exactly; GR00T modality.json; windows at episode ends."""

import av
import numpy as np
import pytest

from agra_jax.data.config import SourceConfig
from agra_jax.data.normalize import Normalizer
from agra_jax.data.resize import resize
from agra_jax.data.sources.lerobot import LeRobotSource
from agra_jax.data.synthetic import TASKS, action_of, frame_image, state_of, write_lerobot
from agra_jax.data.windows import WindowSpec, make_window

LENGTHS = [7, 5, 9]
CASES = [("v2.1", "libx264"), ("v2.1", "libsvtav1"), ("v3.0", "libx264"), ("v3.0", "libsvtav1")]


def test_av1_encoder_available():
    assert "libsvtav1" in av.codecs_available and "libdav1d" in av.codecs_available


@pytest.fixture(scope="module", params=CASES, ids=[f"{v}-{c}" for v, c in CASES])
def dataset(request, tmp_path_factory):
    version, codec = request.param
    root = write_lerobot(str(tmp_path_factory.mktemp("lr") / "ds"), LENGTHS, version=version, codec=codec)
    return version, root


def open_source(root: str, **kw) -> LeRobotSource:
    return LeRobotSource(SourceConfig(name="toy", format="lerobot", path=root, **kw))


def test_metadata_and_low_dim_exact(dataset):
    version, root = dataset
    src = open_source(root, language_key="annotation.human.task_description")
    assert src.version == version and src.num_episodes == 3 and src.video_key == "observation.images.front"
    assert (src.state_dim, src.action_dim) == (5, 4)
    assert src.key_slices == {"state.arm": (0, 3), "state.hand": (3, 5), "action.arm": (0, 3), "action.hand": (3, 4)}
    assert src.instructions() == sorted(TASKS)
    for pos, n in enumerate(LENGTHS):
        low = src.low_dim(pos)
        np.testing.assert_array_equal(low.state, state_of(pos, n))
        np.testing.assert_array_equal(low.action, action_of(pos, n))
        assert list(low.instruction) == [TASKS[pos % 2]] * n


def test_frames_within_codec_tolerance(dataset):
    _, root = dataset
    src = open_source(root)
    for pos, n in enumerate(LENGTHS):
        idx = np.array([n - 1, 0, 3, 3, n // 2])
        frames = src.frames(pos, idx)
        ref = np.stack([frame_image(pos, t) for t in idx])
        err = np.abs(frames.astype(np.int32) - ref)
        assert frames.shape == ref.shape and frames.dtype == np.uint8
        assert err.max() <= 12 and err.mean() <= 3.0, (err.max(), err.mean())
        # neighbouring frames differ by 9 levels in channel 0: the right frame was decoded
        np.testing.assert_allclose(frames[..., 0].mean(axis=(1, 2)), 20 + 9 * idx, atol=3.0)


def test_modality_key_selection_and_order(dataset):
    _, root = dataset
    src = open_source(root, state_keys=("hand", "arm"), action_keys=("hand",), video_key="video.front")
    low = src.low_dim(1)
    ref = state_of(1, LENGTHS[1])
    np.testing.assert_array_equal(low.state, np.concatenate([ref[:, 3:5], ref[:, 0:3]], 1))
    np.testing.assert_array_equal(low.action, action_of(1, LENGTHS[1])[:, 3:4])
    assert src.key_slices["state.arm"] == (2, 5)


def test_windows_at_episode_end(dataset):
    _, root = dataset
    src = open_source(root)
    spec = WindowSpec(num_frames=4, frame_stride=2, action_horizon=5, image_size=(32, 48), resize_mode="stretch",
                      max_state_dim=7, max_action_dim=6)  # fmt: skip
    ident = Normalizer(None, {}, {"state": 5, "action": 4}, src.key_slices)
    pos, n = 2, LENGTHS[2]
    for t in (0, n - 3, n - 1):
        w = make_window(src, ident, spec, pos, t, embodiment_id=3, instruction_ids={s: i for i, s in enumerate(TASKS)})
        clip = np.minimum(t + 2 * np.arange(4), n - 1)
        np.testing.assert_allclose(w["video"][..., 0].mean(axis=(1, 2)), 20 + 9 * clip, atol=3.0)
        steps = t + np.arange(5)
        np.testing.assert_array_equal(w["actions"][:, :4], action_of(pos, n)[np.minimum(steps, n - 1)])
        np.testing.assert_array_equal(w["actions"][:, 4:], 0)
        np.testing.assert_array_equal(w["action_mask"][:, :4], np.repeat((steps < n)[:, None], 4, 1))
        np.testing.assert_array_equal(w["action_mask"][:, 4:], 0)
        np.testing.assert_array_equal(w["state"], np.r_[state_of(pos, n)[t], 0, 0])
        np.testing.assert_array_equal(w["state_mask"], [1, 1, 1, 1, 1, 0, 0])
        assert (w["embodiment_id"], w["episode_index"], w["frame_index"]) == (3, pos, t)
        assert w["instruction_id"] == TASKS.index(TASKS[pos % 2])


def test_resize_modes():
    frames = np.stack([frame_image(0, t, 20, 40) for t in range(2)])
    for mode in ("stretch", "crop", "pad"):
        out = resize(frames, (24, 30), mode)
        assert out.shape == (2, 24, 30, 3) and out.dtype == np.uint8
    padded = resize(frames, (40, 40), "pad")
    assert padded[:, :10].max() == 0 and padded[:, 30:].max() == 0 and padded[:, 10:30].min() > 0
