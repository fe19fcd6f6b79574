"""The goal-oracle baseline (head trained on the goal as state, no pixels): features, windows, training."""

from __future__ import annotations

import argparse

import numpy as np
import pytest

from agra_jax.demo.goal_oracle import (
    ENTITY_TOKENS,
    TABLE_CENTRE,
    entity_tokens,
    expert_windows,
    parser,
    run,
    snap_to_cell,
    state_features,
)
from agra_jax.toyworld.env import ToyWorldEnv
from agra_jax.toyworld.world import video_token_cell
from tests.helpers import config_file, demo_token_grid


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


@pytest.mark.slow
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
    np.testing.assert_allclose(tokens[0, 5:7], obs["state"][:2] - TABLE_CENTRE, rtol=1e-5)  # the hand first
    np.testing.assert_allclose(tokens[1, 5:7], p["target_pos"] - TABLE_CENTRE, rtol=1e-5)  # then the target
    np.testing.assert_allclose(tokens[2, 5:7], np.asarray(p["container_pos"]) - TABLE_CENTRE, rtol=1e-5)
    assert tokens[1, 1] == tokens[2, 2] == 1.0 and tokens[3:n_entities, 1:3].sum() == 0.0
    assert state_features(obs, "entities").shape == (4,)
    assert not entity_tokens(obs, "goal", 64).any()


def test_entities_mode_with_noise_repeats_trains_and_rolls_out():
    """``--state=entities`` and ``--repeats=3`` (several noise draws per sample), in one run."""
    args = parser().parse_args(
        ["--state=entities", "--episodes=2", "--steps=30", "--eval_episodes=1", "--execute=16", "--repeats=3"]
    )
    assert args.repeats == 3
    result, losses = run(args)
    assert np.isfinite(losses).all() and np.mean(losses[-10:]) < np.mean(losses[:10])
    assert len(result.success) == 1


def test_grid_cell_snaps_entities_to_the_video_token_they_fall_in():
    """``--grid_cell``: positions become the centre of their cell; the demo's token grid is 0.25 world units."""
    assert video_token_cell(demo_token_grid()) == (0.25, 0.25)
    np.testing.assert_allclose(snap_to_cell(np.array([0.01, 0.26]), 0.25), [0.125, 0.375])
    np.testing.assert_allclose(snap_to_cell(np.array([0.7499, 0.5]), 0.25), [0.625, 0.625])

    obs = ToyWorldEnv("id", 0).reset(3)
    exact, snapped = entity_tokens(obs, "entities", 64), entity_tokens(obs, "entities", 64, grid_cell=0.25)
    real = exact[:, :5].sum(1) > 0
    np.testing.assert_array_equal(snapped[:, :5], exact[:, :5])  # types unchanged
    pos = snapped[real, 5:7] + TABLE_CENTRE
    np.testing.assert_allclose(np.mod(pos, 0.25), 0.125, atol=1e-6)  # every entity at a cell centre
    assert np.abs(snapped[real, 5:7] - exact[real, 5:7]).max() <= 0.125 + 1e-6
    assert not snapped[~real].any()


def test_oracle_defaults_follow_the_demo_recipe():
    """The oracle bounds the demo's head: its defaults are ``configs/demo.py``'s budget and head recipe."""
    config, args = config_file("demo"), parser().parse_args([])
    assert (args.steps, args.batch, args.episodes) == (
        config.train.num_steps,
        config.train.batch_size,
        config.toyworld.episodes,
    )
    assert args.lr == config.optim.action_lr and args.repeats == config.model.action_noise_repeats
    assert args.execute == config.toyworld.execute_steps and args.eval_seed == config.toyworld.eval_seed
