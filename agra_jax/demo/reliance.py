"""Does a policy read the image? The action change when each observation's image is replaced by another
scene's (state and instruction kept), measured against the change from redrawing the sampler's noise.

For the reset observations of ``episodes`` scenes of a split, with the same noise::

    swap   = mean_i ||A(image_{i+1}, state_i, text_i) - A(image_i, state_i, text_i)||
    noise  = mean_i ||A(image_i, ...; noise') - A(image_i, ...; noise)||
    image_reliance = swap / noise

Norms over the whole chunk ``[K, Da]`` of normalised actions. ``image_reliance`` near 0: the policy acts
on state and instruction alone (the scene does not matter to it); an expert-like policy, whose chunk is
decided by where the objects are, moves by at least as much as its noise spread (>= 1).
"""

from __future__ import annotations

import numpy as np

from agra_jax.toyworld.env import ToyWorldEnv


def image_reliance(policy, split: str = "id", episodes: int = 32, seed: int = 1000) -> dict[str, float]:
    """``{"image_swap_change", "noise_change", "image_reliance"}`` of ``policy`` (an
    :class:`agra_jax.policy.Policy`: ``sample_normalized``, ``action_noise_shape``, ``video_noise_shape``)."""
    if episodes < 2:
        raise ValueError(f"image_reliance needs at least 2 episodes to swap images, got {episodes}")
    h, w = policy.image_size
    env = ToyWorldEnv(split, seed, h, w)
    obs = [env.reset(i) for i in range(episodes)]
    g = np.random.default_rng(seed)
    noise = [
        (
            g.standard_normal(policy.action_noise_shape(episodes)).astype(np.float32),
            g.standard_normal(policy.video_noise_shape(episodes)).astype(np.float32),
        )
        for _ in range(2)
    ]

    def act(images, draw: int) -> np.ndarray:
        batch = {
            "image": np.stack(images),
            "state": np.stack([np.asarray(o["state"], np.float32) for o in obs]),
            "instruction": [o["instruction"] for o in obs],
            "embodiment_id": np.zeros(episodes, np.int32),
        }
        a, v = noise[draw]
        return np.asarray(policy.sample_normalized(batch, action_noise=a, video_noise=v))

    images = [o["image"] for o in obs]
    base = act(images, 0)
    swapped = act(images[1:] + images[:1], 0)
    redrawn = act(images, 1)
    change = lambda a: float(np.mean(np.linalg.norm((a - base).reshape(episodes, -1), axis=1)))  # noqa: E731
    swap, spread = change(swapped), change(redrawn)
    return {"image_swap_change": swap, "noise_change": spread, "image_reliance": swap / max(spread, 1e-12)}
