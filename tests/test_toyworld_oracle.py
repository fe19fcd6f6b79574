"""The goal-oracle baseline (head trained on the goal as state, no pixels): features, windows, training."""

from __future__ import annotations

import argparse

import numpy as np
import pytest

from agra_jax.toyworld.env import ToyWorldEnv
from agra_jax.toyworld.goal_oracle import ENTITY_TOKENS, entity_tokens, expert_windows, parser, run, state_features


def test_goal_features_switch_from_object_to_box():
    env = ToyWorldEnv("id", 0)
    obs = env.reset(0)
    f = state_features(obs, "goal")
    target = obs["privileged"]["target_pos"]
    np.testing.assert_allclose(f[4:6], target, rtol=1e-6)
    np.testing.assert_allclose(f[6:8], target - obs["state"][:2], rtol=1e-5)
    obs["privileged"] = dict(obs["privileged"], held=obs["privileged"]["target_object"])
    np.testing.assert_allclose(state_features(obs, "goal")[4:6], obs["privileged"]["container_pos"], rtol=1e-6)
    assert state_features(obs, "plain").shape == (4,)
    with pytest.raises(ValueError, match="--state"):
        state_features(obs, "pixels")


def test_windows_pad_with_the_last_action_and_mask_it():
    states, tokens, chunks, mask = expert_windows("id", 2, 0, 16, "goal")
    assert tokens.shape == (len(states), 1, 64) and not tokens.any()  # one zero guidance token
    assert states.shape[1] == 8 and chunks.shape == (len(states), 16, 3) and mask.shape == (len(states), 16)
    np.testing.assert_array_equal(chunks[-1], np.repeat(chunks[-1][:1], 16, 0))  # last window: all padding
    assert mask[-1].tolist() == [True] + [False] * 15 and mask[0].all()


def test_training_lowers_the_loss_and_rolls_out():
    args = parser().parse_args(["--episodes=2", "--steps=40", "--eval_episodes=1", "--execute=16"])
    assert isinstance(args, argparse.Namespace)
    result, losses = run(args)
    assert np.isfinite(losses).all() and np.mean(losses[-10:]) < np.mean(losses[:10])
    assert len(result.success) == 1 and result.lengths.min() >= 1


def test_entity_tokens_type_and_place_every_entity():
    env = ToyWorldEnv("id", 0)
    obs = env.reset(3)
    p, tokens = obs["privileged"], entity_tokens(obs, "entities", 64)
    n_entities = 1 + len(p["object_positions"]) + len(p["container_positions"])
    assert tokens.shape == (ENTITY_TOKENS, 64) and not tokens[n_entities:].any()
    assert tokens[:n_entities, :5].sum(1).tolist() == [1.0] * n_entities  # one type each
    np.testing.assert_allclose(tokens[0, 5:7], obs["state"][:2] - (0.75, 0.6), rtol=1e-5)  # the hand first
    np.testing.assert_allclose(tokens[1, 5:7], p["target_pos"] - (0.75, 0.6), rtol=1e-5)  # then the target
    np.testing.assert_allclose(tokens[2, 5:7], np.asarray(p["container_pos"]) - (0.75, 0.6), rtol=1e-5)
    assert tokens[1, 1] == tokens[2, 2] == 1.0 and tokens[3:n_entities, 1:3].sum() == 0.0
    assert state_features(obs, "entities").shape == (4,)
    assert not entity_tokens(obs, "goal", 64).any()


def test_entities_mode_trains_and_rolls_out():
    args = parser().parse_args(["--state=entities", "--episodes=2", "--steps=30", "--eval_episodes=1", "--execute=16"])
    result, losses = run(args)
    assert np.isfinite(losses).all() and np.mean(losses[-10:]) < np.mean(losses[:10])
    assert len(result.success) == 1
