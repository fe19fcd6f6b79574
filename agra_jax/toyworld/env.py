"""Closed-loop simulator of the toy world, batch rollouts and a PNG grid of rollouts.

``env = ToyWorldEnv(split, seed)``; ``obs = env.reset(episode_seed)``; ``obs, reward, done, info =
env.step(action)``. Observations are dicts:

- ``image`` uint8 ``[H, W, 3]``; ``state`` float32 ``[4]`` (hand_x, hand_y, grip, held); ``instruction`` str;
- ``mask`` bool ``[H, W]`` hand-object interaction mask; ``class_map`` / ``instance_map`` uint8 ``[H, W]``;
- ``privileged`` dict (target/box positions, every object and box position, held index) for the scripted
  expert and the oracle baselines only.

``reward`` is 1.0 on the step that reaches success; ``done`` is success or ``t >= horizon``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

from agra_jax.toyworld.render import Frame, Renderer
from agra_jax.toyworld.splits import sample_scene
from agra_jax.toyworld.world import (
    GRASP_RADIUS,
    Scene,
    WorldError,
    WorldState,
    initial_state,
    is_success,
    step_state,
)

DEFAULT_HORIZON = 60


class ToyWorldEnv:
    def __init__(self, split: str = "id", seed: int = 0, height: int = 64, width: int = 96, horizon: int = 60):
        if horizon < 1:
            raise WorldError(f"horizon: need >= 1, got {horizon}")
        self.split, self.seed, self.horizon = split, int(seed), int(horizon)
        self.renderer = Renderer(height, width)
        self.scene: Scene | None = None
        self.state: WorldState | None = None
        self.done = True
        self._next_episode = 0

    def reset(self, episode_seed: int | None = None, scene: Scene | None = None) -> dict:
        """Start an episode: sample ``episode_seed``'s scene (default: the next one), or replay ``scene``."""
        if scene is None:
            if episode_seed is None:
                episode_seed = self._next_episode
            scene = sample_scene(self.split, self.seed, episode_seed)
        self._next_episode = scene.episode_seed + 1
        self.scene, self.state, self.done = scene.validate(), initial_state(scene), False
        return self._obs()

    def render(self) -> Frame:
        return self.renderer.render(self.scene, self.state)

    def _obs(self) -> dict:
        f = self.render()
        s, sc = self.state, self.scene
        return {
            "image": f.image,
            "state": s.vector(),
            "instruction": sc.instruction,
            "mask": f.interaction,
            "class_map": f.class_map,
            "instance_map": f.instance_map,
            "privileged": {
                "target_object": sc.target_object,
                "target_pos": s.obj_pos[sc.target_object].copy(),
                "container_pos": np.asarray(sc.containers[sc.target_container].pos),
                "target_container": sc.target_container,
                "object_positions": s.obj_pos.copy(),
                "container_positions": np.asarray([c.pos for c in sc.containers], np.float64),
                "held": s.held,
            },
        }

    def step(self, action) -> tuple[dict, float, bool, dict]:
        if self.state is None or self.done:
            raise WorldError("step: call reset() first (episode not started or already done)")
        step_state(self.state, action)
        success = is_success(self.scene, self.state)
        self.done = success or self.state.t >= self.horizon
        info = {"success": success, "t": self.state.t, "held": self.state.held, "episode_seed": self.scene.episode_seed}
        return self._obs(), float(success), self.done, info


@dataclasses.dataclass
class RolloutResult:
    success: np.ndarray  # bool [E]
    lengths: np.ndarray  # int [E], actions executed
    grasped: np.ndarray  # bool [E]: the instructed object was held at some step (partial progress)
    # Failure decomposition (any object, instructed or not): localisation and motor skill apart from grounding.
    reached_any: np.ndarray  # bool [E]: the hand centre came within GRASP_RADIUS of some object at some step
    grasped_any: np.ndarray  # bool [E]: some object was held at some step
    drops: np.ndarray  # int [E]: releases of the instructed object that did not end in success (outside its box)
    frames: list[np.ndarray]  # per episode uint8 [lengths[e] + 1, H, W, 3]
    instructions: list[str]
    scenes: list[Scene]

    @property
    def success_rate(self) -> float:
        return _rate(self.success)

    @property
    def grasp_rate(self) -> float:
        return _rate(self.grasped)

    @property
    def reach_any_rate(self) -> float:
        return _rate(self.reached_any)

    @property
    def grasp_any_rate(self) -> float:
        return _rate(self.grasped_any)

    @property
    def drops_per_episode(self) -> float:
        return _rate(self.drops)


def _rate(per_episode: np.ndarray) -> float:
    """The mean over episodes (0.0 for none): the fraction flagged for a bool array, the mean count for ints."""
    return float(np.mean(per_episode)) if len(per_episode) else 0.0


def rollout(
    policy_fn: Callable[[dict], np.ndarray],
    split: str = "id",
    episodes: int | Sequence[int] = 8,
    seed: int = 0,
    horizon: int = DEFAULT_HORIZON,
    height: int = 64,
    width: int = 96,
    keep_frames: bool = True,
) -> RolloutResult:
    """Run ``policy_fn`` closed loop on episode seeds ``range(episodes)`` (or the given list) of ``split``.

    ``policy_fn(obs)`` returns one action ``[3]`` or an action chunk ``[K, 3]``, executed step by step
    until it is used up or the episode ends. If it has a ``reset(obs)`` method, that is called first.
    """
    env = ToyWorldEnv(split, seed, height, width, horizon)
    seeds = range(episodes) if isinstance(episodes, int) else list(episodes)
    n = len(seeds)
    res = RolloutResult(*(np.zeros(n, d) for d in (bool, np.int64, bool, bool, bool, np.int64)), [], [], [])
    for e, ep in enumerate(seeds):
        obs = env.reset(int(ep))
        if hasattr(policy_fn, "reset"):
            policy_fn.reset(obs)
        frames, done, info = [obs["image"]], False, {"success": False}
        while not done:
            chunk = np.asarray(policy_fn(obs), np.float32)
            for a in chunk.reshape(-1, chunk.shape[-1]):
                held_target = env.state.held == env.scene.target_object
                obs, _, done, info = env.step(a)
                res.drops[e] += held_target and info["held"] < 0 and not info["success"]
                res.grasped[e] |= info["held"] == env.scene.target_object
                res.grasped_any[e] |= info["held"] >= 0
                gap = np.linalg.norm(env.state.obj_pos - env.state.hand, axis=-1).min()
                res.reached_any[e] |= gap <= GRASP_RADIUS
                if keep_frames:
                    frames.append(obs["image"])
                if done:
                    break
        res.success[e], res.lengths[e] = info["success"], env.state.t
        res.frames.append(np.stack(frames) if keep_frames else np.zeros((0,), np.uint8))
        res.instructions.append(env.scene.instruction)
        res.scenes.append(env.scene)
    return res


def save_rollout_grid(
    path: str | Path, result: RolloutResult, max_episodes: int = 8, columns: int = 8, scale: int = 2
) -> Path:
    """PNG: one row per episode (``columns`` frames evenly spaced over the episode, last frame included),
    a green (success) or red (failure) border and the instruction above each row."""
    n = min(max_episodes, len(result.frames))
    if n == 0 or result.frames[0].ndim != 4:
        raise WorldError("save_rollout_grid: the result holds no frames (rollout with keep_frames=True)")
    h, w = result.frames[0].shape[1:3]
    pad, caption = 2, 12
    cell_h, cell_w = h * scale + 2 * pad, w * scale + 2 * pad
    canvas = Image.new("RGB", (columns * cell_w, n * (cell_h + caption)), (255, 255, 255))
    draw = ImageDraw.Draw(canvas)
    for r in range(n):
        frames = result.frames[r]
        idx = np.unique(np.linspace(0, len(frames) - 1, columns).round().astype(int))
        top = r * (cell_h + caption)
        ok = bool(result.success[r])
        draw.text(
            (2, top), f"{'OK ' if ok else 'FAIL'} t={result.lengths[r]}: {result.instructions[r]}", fill=(0, 0, 0)
        )
        for c, t in enumerate(idx):
            x0, y0 = c * cell_w, top + caption
            draw.rectangle([x0, y0, x0 + cell_w - 1, y0 + cell_h - 1], fill=(30, 160, 60) if ok else (200, 40, 40))
            tile = Image.fromarray(frames[t]).resize((w * scale, h * scale), Image.NEAREST)
            canvas.paste(tile, (x0 + pad, y0 + pad))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    canvas.save(path)
    return path
