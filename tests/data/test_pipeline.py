"""The grain pipeline: batch contract, mixtures, resume (grain state and orbax), disjoint process shards."""

import collections

import numpy as np
import pytest

from agra_jax.config.errors import ConfigError
from agra_jax.data.config import DataConfig
from agra_jax.data.normalize import compute_stats, save_stats
from agra_jax.data.pipeline import (
    iterator_state_json,
    load_iterator_state,
    make_train_iterator,
    restore_iterator_state,
    save_iterator_state,
)
from agra_jax.data.synthetic import action_of, state_of, write_lerobot

A_LENGTHS, B_LENGTHS = [7, 5, 9], [6, 4]


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("pipe")
    a = write_lerobot(str(tmp / "a"), A_LENGTHS)
    b = write_lerobot(str(tmp / "b"), B_LENGTHS, version="v3.0", state_dim=3, action_dim=2, modality=None)
    stats = {}
    for name, lengths, ds, da in (("a", A_LENGTHS, 5, 4), ("b", B_LENGTHS, 3, 2)):
        st = np.concatenate([state_of(e, n, ds) for e, n in enumerate(lengths)])
        ac = np.concatenate([action_of(e, n, da) for e, n in enumerate(lengths)])
        stats[name] = {"state": compute_stats(st), "action": compute_stats(ac)}
    save_stats(str(tmp / "stats.json"), stats)
    return {
        "sources": [
            {"name": "a", "format": "lerobot", "path": a, "weight": 3.0, "embodiment_id": 5},
            {"name": "b", "format": "lerobot", "path": b, "weight": 1.0, "embodiment_id": 9},
        ],
        "num_frames": 5,
        "frame_stride": 2,
        "action_horizon": 4,
        "image_size": (24, 40),
        "stats_path": str(tmp / "stats.json"),
        "norm": {"state": "minmax", "action": "mean_std"},
        "read_threads": 2,
    }


def take(it, n):
    return [next(it) for _ in range(n)]


def same(b1, b2) -> bool:
    return b1.keys() == b2.keys() and all(np.array_equal(b1[k], b2[k]) for k in b1)


def test_batch_contract_and_mixture(data):
    it = make_train_iterator(data, batch_size_per_process=4, process_index=0, process_count=1, seed=0)
    batches = take(it, 10)
    b = batches[0]
    expect = {
        "video": ((4, 5, 24, 40, 3), np.uint8),
        "state": ((4, 5), np.float32),
        "state_mask": ((4, 5), np.float32),
        "actions": ((4, 4, 4), np.float32),
        "action_mask": ((4, 4, 4), np.float32),
        "embodiment_id": ((4,), np.int32),
        "instruction_id": ((4,), np.int32),
        "episode_index": ((4,), np.int32),
        "frame_index": ((4,), np.int32),
    }
    assert {k: (v.shape, v.dtype) for k, v in b.items()} == expect
    emb = np.concatenate([x["embodiment_id"] for x in batches])
    assert set(emb) == {5, 9} and 0.55 < np.mean(emb == 5) < 0.95  # weights 3:1
    for x in batches:
        is_b = x["embodiment_id"] == 9
        np.testing.assert_array_equal(x["state_mask"][is_b], np.tile([1, 1, 1, 0, 0], (is_b.sum(), 1)))
        assert np.all(x["action_mask"][is_b][..., 2:] == 0) and np.all(x["actions"][is_b][..., 2:] == 0)
        assert np.all(np.abs(x["state"][~is_b]) <= 1 + 1e-6)  # minmax -> [-1, 1]


def test_normalised_values_match_stats(data):
    it = make_train_iterator(data, batch_size_per_process=8, process_index=0, process_count=1, seed=3)
    x = next(it)
    a = np.concatenate([state_of(e, n) for e, n in enumerate(A_LENGTHS)])
    lo, hi = a.min(0), a.max(0)
    for i in np.nonzero(x["embodiment_id"] == 5)[0]:
        raw = state_of(int(x["episode_index"][i]), A_LENGTHS[x["episode_index"][i]])[x["frame_index"][i]]
        np.testing.assert_allclose(x["state"][i], 2 * (raw - lo) / (hi - lo) - 1, rtol=1e-5, atol=1e-6)


def test_resume_equals_uninterrupted(data, tmp_path):
    kw = dict(batch_size_per_process=3, process_index=0, process_count=1, seed=7)
    ref = take(make_train_iterator(data, **kw), 6)
    it = make_train_iterator(data, **kw)
    take(it, 3)
    state = iterator_state_json(it)
    save_iterator_state(str(tmp_path / "ckpt"), 3, it)
    fresh = make_train_iterator(data, **kw)
    restore_iterator_state(fresh, state)
    assert all(same(x, y) for x, y in zip(take(fresh, 3), ref[3:], strict=True))
    fresh = make_train_iterator(data, **kw)
    load_iterator_state(str(tmp_path / "ckpt"), 3, fresh)  # orbax, grain's checkpoint handler
    assert all(same(x, y) for x, y in zip(take(fresh, 3), ref[3:], strict=True))


def test_two_processes_disjoint_and_cover_epoch(data):
    cfg = dict(data, sources=data["sources"][:1])
    total = sum(A_LENGTHS)  # one window per frame
    seen = []
    for p in range(2):
        it = make_train_iterator(cfg, batch_size_per_process=1, process_index=p, process_count=2, seed=11)
        n = len(range(p, total, 2))
        seen.append([(int(x["episode_index"][0]), int(x["frame_index"][0])) for x in take(it, n)])
    s0, s1 = set(seen[0]), set(seen[1])
    assert len(s0) == len(seen[0]) and len(s1) == len(seen[1])  # one epoch of each shard, no repeats
    assert not s0 & s1
    assert s0 | s1 == {(e, t) for e, n in enumerate(A_LENGTHS) for t in range(n)}
    it = make_train_iterator(cfg, batch_size_per_process=1, process_index=0, process_count=2, seed=11)
    assert [(int(x["episode_index"][0]), int(x["frame_index"][0])) for x in take(it, len(seen[0]))] == seen[0]


def test_augmentation_off_by_default_and_deterministic(data):
    kw = dict(batch_size_per_process=2, process_index=0, process_count=1, seed=1)
    plain = next(make_train_iterator(data, **kw))
    aug_cfg = dict(data, augment=True, crop_scale=0.7, color_jitter=0.3)
    a1, a2 = next(make_train_iterator(aug_cfg, **kw)), next(make_train_iterator(aug_cfg, **kw))
    assert same(a1, a2) and not np.array_equal(a1["video"], plain["video"])
    np.testing.assert_array_equal(a1["actions"], plain["actions"])


def test_config_errors_name_the_field(data):
    with pytest.raises(ConfigError, match="unknown field"):
        DataConfig.from_any(dict(data, frames=3))
    with pytest.raises(ConfigError, match=r"sources\[0\].format"):
        DataConfig.from_any(dict(data, sources=[dict(data["sources"][0], format="hdf5")]))
    with pytest.raises(ConfigError, match="max_state_dim"):
        make_train_iterator(
            dict(data, max_state_dim=2), batch_size_per_process=1, process_index=0, process_count=1, seed=0
        )


def test_instruction_ids_cover_vocab(data):
    it = make_train_iterator(data, batch_size_per_process=8, process_index=0, process_count=1, seed=2)
    ids = collections.Counter(np.concatenate([x["instruction_id"] for x in take(it, 4)]).tolist())
    assert set(ids) == {0, 1}
