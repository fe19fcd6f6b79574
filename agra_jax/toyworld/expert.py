"""Scripted expert (upper bound, demonstrations) and random policy (lower bound) for the toy world.

Both are callables ``policy(obs) -> action`` (float32 ``[3]``, see ``world`` for the action convention).
The expert reads the privileged ``obs["privileged"]`` (target and box positions, held index); it is
stateless, so it recovers from its own noise: reach the target with the gripper open, close, carry to the
instructed box, open. ``noise`` adds Gaussian jitter to the motion direction while far from the goal.
"""

from __future__ import annotations

import numpy as np

from agra_jax.toyworld.world import ACTION_HIGH, ACTION_LOW, MAX_STEP

GOAL_TOL = 0.01


class ExpertPolicy:
    def __init__(self, noise: float = 0.0, seed: int | tuple[int, ...] = 0):
        self.noise = float(noise)
        self.rng = np.random.default_rng(seed)

    def _move(self, hand: np.ndarray, goal: np.ndarray, grip: float) -> np.ndarray:
        delta = (goal - hand) / MAX_STEP
        dist = float(np.linalg.norm(delta))
        if dist > 1.0:
            delta = delta / dist
        if self.noise > 0 and dist > 2.0:
            delta = np.clip(delta + self.rng.normal(0.0, self.noise, 2), -1.0, 1.0)
        return np.array([delta[0], delta[1], grip], np.float32)

    def __call__(self, obs: dict) -> np.ndarray:
        priv = obs["privileged"]
        hand, grip = np.asarray(obs["state"][:2], np.float64), float(obs["state"][2])
        held, target = int(priv["held"]), int(priv["target_object"])
        if held >= 0 and held != target:
            return np.array([0.0, 0.0, 0.0], np.float32)  # wrong object: drop it
        if held == target:
            goal = np.asarray(priv["container_pos"], np.float64)
            if np.linalg.norm(goal - hand) <= GOAL_TOL:
                return np.array([0.0, 0.0, 0.0], np.float32)
            return self._move(hand, goal, 1.0)
        goal = np.asarray(priv["target_pos"], np.float64)
        if np.linalg.norm(goal - hand) <= GOAL_TOL:
            return np.array([0.0, 0.0, 1.0 if grip < 0.5 else 0.0], np.float32)
        return self._move(hand, goal, 0.0)


def expert_episode(env, episode_seed: int, noise: float, seed: int) -> tuple[list[dict], np.ndarray, list[dict]]:
    """One expert episode of ``env`` (a ``ToyWorldEnv``) from ``env.reset(episode_seed)`` until done:
    ``(observations [T + 1] with the final one, actions float32 [T, 3] clipped to the valid box, step infos [T])``.
    The expert's noise stream is seeded by ``(seed, episode_seed)``; every demonstration in the toy world (the
    LeRobot writer, the goal oracle, the VAE fit) is drawn here."""
    obs = env.reset(episode_seed)
    policy = ExpertPolicy(noise, seed=(seed, episode_seed))
    observations, actions, infos, done = [obs], [], [], False
    while not done:
        a = np.clip(policy(obs), ACTION_LOW, ACTION_HIGH).astype(np.float32)
        obs, _, done, info = env.step(a)
        observations.append(obs)
        actions.append(a)
        infos.append(info)
    return observations, np.stack(actions), infos


class RandomPolicy:
    """Uniform actions over the valid box: ``dx, dy ~ U[-1, 1]``, ``grip ~ U[0, 1]``."""

    def __init__(self, seed: int = 0):
        self.rng = np.random.default_rng(seed)

    def __call__(self, obs: dict) -> np.ndarray:
        del obs
        return np.array([*self.rng.uniform(-1.0, 1.0, 2), self.rng.uniform(0.0, 1.0)], np.float32)
