"""The toy world's segmentation AGRA target: class fractions on the token grid, and the instruction-dependent
variant (``target.instructed_weight``) that marks the instructed object and box as classes of their own."""

from __future__ import annotations

import numpy as np
import pytest

from agra_jax.config.errors import ConfigError
from agra_jax.data.config import DataConfig
from agra_jax.data.segmentation import INSTRUCTED_BOX, INSTRUCTED_OBJECT, SegmentationIterator, segmentation_targets
from agra_jax.models.wam_config import wam_config
from agra_jax.toyworld import read_ground_truth, read_scene, write_dataset
from agra_jax.toyworld.world import INSTANCE_CONTAINER0, INSTANCE_OBJECT0
from agra_jax.training.targets import TargetSpec

OFFSETS = np.array([0, 4])  # pixel frames of the two latent frames at the demo's stride


@pytest.fixture(scope="module")
def toy_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("seg") / "toy"
    write_dataset(root, 3, split="id", seed=0)
    return str(root)


class _Windows:
    """Stands in for the training iterator: one batch of (episode, start frame) windows."""

    def __init__(self, windows):
        self.windows = windows

    def __next__(self):
        eps, starts = zip(*self.windows, strict=True)
        return {"episode_index": np.array(eps), "frame_index": np.array(starts)}


def _iterator(root: str, instructed: bool, windows) -> SegmentationIterator:
    source = {"name": "toy", "format": "lerobot", "path": root}
    data = DataConfig.from_any({"sources": [source], "image_size": (64, 96)})
    return SegmentationIterator(_Windows(windows), data, OFFSETS, instructed=instructed)


def test_instructed_classes_mark_exactly_the_instructed_object_and_box(toy_root):
    windows = [(0, 0), (1, 3), (2, 5)]
    plain = next(_iterator(toy_root, False, windows))["target_classes"]
    marked = next(_iterator(toy_root, True, windows))["target_classes"]
    assert plain.shape == marked.shape == (3, 2, 64, 96) and plain.dtype == marked.dtype == np.uint8
    for row, (ep, start) in enumerate(windows):
        inst = read_ground_truth(toy_root, ep)["instance_map"][start + OFFSETS]
        scene = read_scene(toy_root, ep)
        obj = inst == INSTANCE_OBJECT0 + scene.target_object
        box = (inst == INSTANCE_CONTAINER0 + scene.target_container) & ~obj
        assert obj[0].sum() > 10 and box[0].sum() > 100  # both are visible in the first frame
        np.testing.assert_array_equal(marked[row][obj], INSTRUCTED_OBJECT)
        np.testing.assert_array_equal(marked[row][box], INSTRUCTED_BOX)
        rest = ~(obj | box)
        np.testing.assert_array_equal(marked[row][rest], plain[row][rest])  # distractors keep their classes
        assert not np.isin(plain[row], (INSTRUCTED_OBJECT, INSTRUCTED_BOX)).any()


def test_instructed_weight_scales_the_two_classes_only():
    g = np.random.default_rng(0)
    classes = g.integers(0, INSTRUCTED_BOX + 1, size=(2, 2, 8, 12)).astype(np.uint8)
    dim, grid = 20, (2, 3)
    plain = np.asarray(segmentation_targets(classes, dim, grid))
    onehot = np.eye(dim)[classes].reshape(2, 2, 2, 4, 3, 4, dim).mean(axis=(3, 5))
    np.testing.assert_allclose(plain, onehot, rtol=1e-6)
    weighted = np.asarray(segmentation_targets(classes, dim, grid, instructed_weight=4.0))
    scale = np.ones(dim)
    scale[[INSTRUCTED_OBJECT, INSTRUCTED_BOX]] = 4.0
    np.testing.assert_allclose(weighted, onehot * scale, rtol=1e-6)


def test_instructed_weight_is_checked():
    cfg = wam_config("toy")

    class Target(dict):
        __getattr__ = dict.__getitem__

    spec = TargetSpec.from_config(Target(kind="segmentation", instructed_weight=4.0), cfg)
    assert spec.instructed_weight == 4.0 and spec.dim == cfg.target_dim
    with pytest.raises(ConfigError, match="instructed_weight"):
        TargetSpec.from_config(Target(kind="dinov2", size="tiny", instructed_weight=1.0), cfg)
    with pytest.raises(ConfigError, match="instructed_weight"):
        TargetSpec.from_config(Target(kind="segmentation", instructed_weight=-1.0), cfg)
    narrow = cfg.replace(target_dim=INSTRUCTED_BOX)  # room for the classes, not for the two instructed ones
    assert TargetSpec.from_config(Target(kind="segmentation", instructed_weight=0.0), narrow).dim == INSTRUCTED_BOX
    with pytest.raises(ConfigError, match="target_dim"):
        TargetSpec.from_config(Target(kind="segmentation", instructed_weight=1.0), narrow)
