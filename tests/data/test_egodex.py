"""EgoDex: the documented 48-D hand representation, instructions, frames, and its own embodiment id."""

import h5py
import numpy as np
import pytest

from agra_jax.data.config import DataError, SourceConfig
from agra_jax.data.pipeline import make_train_iterator
from agra_jax.data.sources.egodex import EgoDexSource, instruction_of
from agra_jax.data.synthetic import frame_image
from tests.data.fixtures import egodex_pose, write_egodex

N = 8
TIPS = ("ThumbTip", "IndexFingerTip", "MiddleFingerTip", "RingFingerTip", "LittleFingerTip")


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    r = str(tmp_path_factory.mktemp("egodex"))
    write_egodex(r, "pour", 0, N, description="pour water into the cup")
    write_egodex(r, "stack", 1, N - 2, codec="libsvtav1", description="stack the blocks")
    return r


def reference_vector(T: dict, t: int) -> np.ndarray:
    cam = np.linalg.inv(T["camera"][t].astype(np.float64))
    out = []
    for side in ("left", "right"):
        wrist = cam @ T[f"{side}Hand"][t]
        out += list(wrist[:3, 3]) + list(wrist[:3, 0]) + list(wrist[:3, 1])
        for tip in TIPS:
            out += list((cam @ T[f"{side}{tip}"][t])[:3, 3])
    return np.array(out)


def test_hand_vector_layout_exact(root):
    src = EgoDexSource(SourceConfig(name="egodex", format="egodex", path=root))
    assert src.num_episodes == 2 and (src.state_dim, src.action_dim) == (48, 48)
    T = egodex_pose(N, seed=0)
    low = src.low_dim(0)
    ref = np.stack([reference_vector(T, t) for t in range(N)])
    np.testing.assert_allclose(low.state, ref, rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(low.action[:-1], low.state[1:])  # action[t] = pose at t+1
    np.testing.assert_array_equal(low.action[-1], low.state[-1])
    rot = low.state[:, 3:9].reshape(N, 2, 3)
    np.testing.assert_allclose(np.linalg.norm(rot, axis=-1), 1, atol=1e-5)  # two unit columns of R
    assert src.key_slices["action.right_fingertips"] == (33, 48)
    assert list(low.instruction) == ["pour water into the cup"] * N


def test_frames_h264_and_av1(root):
    src = EgoDexSource(SourceConfig(name="egodex", format="egodex", path=root))
    for pos, n in ((0, N), (1, N - 2)):
        idx = np.array([0, n - 1, 2])
        frames = src.frames(pos, idx)
        ref = np.stack([frame_image(pos, t) for t in idx])
        assert np.abs(frames.astype(int) - ref).mean() <= 3.0
        np.testing.assert_allclose(frames[..., 0].mean(axis=(1, 2)), 20 + 9 * idx, atol=3.0)


def test_instruction_rule():
    attrs = {"llm_description": "a", "llm_description2": "b", "llm_type": "reversible", "which_llm_description": "2"}
    assert instruction_of(attrs) == "b"
    assert instruction_of({**attrs, "which_llm_description": "1"}) == "a"
    assert instruction_of({"task": "fold"}) == "fold"


def test_in_mixture_with_own_embodiment(root, tmp_path):
    cfg = {
        "sources": [{"name": "egodex", "format": "egodex", "path": root, "embodiment_id": 31}],
        "num_frames": 3,
        "frame_stride": 2,
        "action_horizon": 4,
        "image_size": (16, 24),
        "norm": {"state": "identity", "action": "identity"},
    }
    b = next(make_train_iterator(cfg, batch_size_per_process=3, process_index=0, process_count=1, seed=0))
    assert b["video"].shape == (3, 3, 16, 24, 3) and b["actions"].shape == (3, 4, 48)
    assert np.all(b["embodiment_id"] == 31)


def test_missing_transform_names_episode(root, tmp_path):
    write_egodex(str(tmp_path), "t", 0, 4)
    with h5py.File(tmp_path / "t" / "0.hdf5", "a") as f:
        del f["transforms/leftThumbTip"]
    src = EgoDexSource(SourceConfig(name="egodex", format="egodex", path=str(tmp_path)))
    with pytest.raises(DataError, match=r"egodex episode 0 \(.*0.hdf5\): missing transforms \['leftThumbTip'\]"):
        src.low_dim(0)
