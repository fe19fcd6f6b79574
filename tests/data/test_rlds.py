"""RLDS through tfds: a tiny dataset built with a tfds builder (tfrecord and array_record) reads back exactly."""

import numpy as np
import pytest

tfds = pytest.importorskip("tensorflow_datasets")
pytest.importorskip("tensorflow")  # tfds needs TF to encode images and read tfrecord (the `rlds` extra)

from agra_jax.data.config import SourceConfig  # noqa: E402
from agra_jax.data.pipeline import make_train_iterator  # noqa: E402
from agra_jax.data.sources.rlds import RLDSSource  # noqa: E402

LENGTHS = (6, 4, 5)


def image(ep: int, t: int) -> np.ndarray:
    img = np.zeros((12, 20, 3), np.uint8)
    img[..., 0], img[..., 1], img[..., 2] = 10 * t + ep, ep, np.arange(20, dtype=np.uint8)[None, :] * 3
    return img


def step(ep: int, t: int, n: int) -> dict:
    return {
        "observation": {"image": image(ep, t), "state": np.array([t, ep, t * ep], np.float32) + 0.25},
        "action": np.array([t - ep, 0.5 * t], np.float32),
        "language_instruction": f"task {ep % 2}",
        "is_first": t == 0,
        "is_last": t == n - 1,
    }


class ToyRlds(tfds.core.GeneratorBasedBuilder):
    VERSION = tfds.core.Version("1.0.0")

    def _info(self):
        steps = tfds.features.Dataset(
            {
                "observation": {
                    "image": tfds.features.Image(shape=(12, 20, 3), encoding_format="png"),
                    "state": tfds.features.Tensor(shape=(3,), dtype=np.float32),
                },
                "action": tfds.features.Tensor(shape=(2,), dtype=np.float32),
                "language_instruction": tfds.features.Text(),
                "is_first": np.bool_,
                "is_last": np.bool_,
            }
        )
        return tfds.core.DatasetInfo(builder=self, features=tfds.features.FeaturesDict({"steps": steps}))

    def _split_generators(self, dl_manager):
        return {"train": self._generate_examples()}

    def _generate_examples(self):
        for ep, n in enumerate(LENGTHS):
            yield ep, {"steps": [step(ep, t, n) for t in range(n)]}


@pytest.fixture(scope="module", params=["tfrecord", "array_record"])
def built(request, tmp_path_factory):
    builder = ToyRlds(data_dir=str(tmp_path_factory.mktemp("rlds")), file_format=request.param)
    builder.download_and_prepare()
    return request.param, str(builder.data_dir)


def test_read_back_exact(built):
    fmt, path = built
    src = RLDSSource(SourceConfig(name="toy_rlds", format="rlds", path=path))
    assert src.file_format == fmt and src.num_episodes == 3 and [src.length(p) for p in range(3)] == list(LENGTHS)
    assert (src.state_dim, src.action_dim) == (3, 2) and src.instructions() == ["task 0", "task 1"]
    for pos in range(3):
        ep, n = src.episode_index(pos), LENGTHS[pos]
        low = src.low_dim(pos)
        np.testing.assert_array_equal(low.state, np.stack([step(ep, t, n)["observation"]["state"] for t in range(n)]))
        np.testing.assert_array_equal(low.action, np.stack([step(ep, t, n)["action"] for t in range(n)]))
        idx = np.array([n - 1, 0, 2])
        np.testing.assert_array_equal(src.frames(pos, idx), np.stack([image(ep, t) for t in idx]))  # png: lossless


def test_registered_name_and_pipeline(built):
    fmt, path = built
    data_dir = path.split("/toy_rlds/")[0]
    src = RLDSSource(SourceConfig(name="r", format="rlds", path="toy_rlds", data_dir=data_dir, episodes=(1, 2)))
    assert [src.episode_index(p) for p in range(src.num_episodes)] == [1, 2]
    if fmt == "tfrecord":
        return
    cfg = {
        "sources": [{"name": "r", "format": "rlds", "path": path}],
        "num_frames": 3,
        "action_horizon": 3,
        "image_size": (12, 20),
        "norm": {"state": "identity", "action": "identity"},
    }
    b = next(make_train_iterator(cfg, batch_size_per_process=4, process_index=0, process_count=1, seed=0))
    for i in range(4):
        ep, t = int(b["episode_index"][i]), int(b["frame_index"][i])
        n = LENGTHS[ep]
        np.testing.assert_array_equal(b["video"][i, 0], image(ep, t))
        np.testing.assert_array_equal(b["actions"][i, 0], step(ep, t, n)["action"])
        assert b["action_mask"][i, :, 0].tolist() == [float(t + k < n) for k in range(3)]
