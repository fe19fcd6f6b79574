"""The grounding probe: its pick accuracy is 1 when the features mark the instructed object, chance when they
carry nothing, and it runs on a trained demo checkpoint (one accuracy per video-DiT layer)."""

from __future__ import annotations

import numpy as np
import pytest

from agra_jax.demo import grounding
from tests.helpers import demo_policy


def _synthetic(marked: bool, observations: int, seed: int):
    """3 candidates per observation, 8 features; feature 0 = is-target (+ noise) when ``marked``."""
    rng = np.random.default_rng(seed)
    y = np.tile([1.0, 0.0, 0.0], observations)
    x = rng.standard_normal((3 * observations, 8))
    if marked:
        x[:, 0] += 3.0 * y
    return x, y, np.repeat(np.arange(observations), 3)


def test_pick_accuracy_separates_marked_from_blind_features():
    acc, chance = grounding.pick_accuracy(_synthetic(True, 200, 0), _synthetic(True, 200, 1), ridge=1.0)
    assert acc > 0.95 and abs(chance - 1 / 3) < 1e-9
    acc, _ = grounding.pick_accuracy(_synthetic(False, 200, 0), _synthetic(False, 400, 1), ridge=1.0)
    assert abs(acc - 1 / 3) < 0.08, acc


def test_token_index_row_major():
    assert grounding.token_index((0.0, 0.0), (4, 6)) == 0
    assert grounding.token_index((1.5, 1.0), (4, 6)) == 23  # the far corner clamps to the last token
    assert grounding.token_index((0.3, 0.3), (4, 6)) == 1 * 6 + 1


@pytest.mark.slow
def test_probe_runs_on_the_demo_checkpoint(demo_checkpoint):
    policy = demo_policy(demo_checkpoint)
    report = grounding.probe(policy, train_scenes=12, test_scenes=6)
    assert sorted(report["accuracy"]) == list(range(policy.cfg.video.num_layers))
    assert all(0.0 <= a <= 1.0 for a in report["accuracy"].values())
    assert 0.2 < report["chance"] < 0.6 and report["test_observations"] > 0
