"""Grounding probe: does a policy's video DiT mark the instructed object among the objects of the scene?

    python -m agra_jax.demo.grounding --checkpoint=WORKDIR [--train_scenes=400 --test_scenes=150]

On the first observation of ``id``-split scenes (the hand in its home strip, away from every object, so its
position says nothing about the target; training and held-out scenes from two seeds the demo never uses), the
head's video pass (sigma = 1 on the future frames, as in ``sample_actions``) is tapped at
every layer. Per observation the candidates are the condition-frame tokens that hold an object centre (scenes
where two objects share a token are skipped). A linear score shared over tokens (ridge regression of "holds the
instructed object", features standardised) is fitted on the training observations; the accuracy is how often
its top candidate in a held-out observation is the instructed object. Chance = mean ``1 / candidates`` (~0.4);
a model that ignores the instruction cannot beat it by much (appearance alone does not say which object is
meant: every shape x colour is a target as often as a distractor).
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from agra_jax import cli
from agra_jax.diagnostics.forward import Passes
from agra_jax.policy import load_policy
from agra_jax.toyworld.env import ToyWorldEnv
from agra_jax.toyworld.world import video_token_cell

TRAIN_SEED, TEST_SEED = 11, 12  # scenes of the id split, disjoint from the demo's 0 and 1000+
RIDGE = (1.0, 10.0, 100.0)


def first_observations(scenes: int, seed: int) -> list[dict]:
    """The reset observation of ``scenes`` scenes of the id split under data seed ``seed``."""
    env = ToyWorldEnv("id", seed)
    return [env.reset(ep) for ep in range(scenes)]


def token_index(pos, grid_hw: tuple[int, int]) -> int:
    """Row-major index of the token (of a ``grid_hw`` frame grid) that holds world position ``pos``."""
    gh, gw = grid_hw
    dx, dy = video_token_cell(grid_hw)
    return min(int(pos[1] / dy), gh - 1) * gw + min(int(pos[0] / dx), gw - 1)


def video_hidden(passes: Passes, observations: list[dict], batch: int = 32, seed: int = 0) -> dict[int, np.ndarray]:
    """``{layer: [N, gh gw, D]}``: the condition frame's tokens, row-major, of the head's video pass
    (:meth:`Passes.tokens`) on ``observations``, every layer tapped."""
    layers = tuple(range(passes.cfg.video.num_layers))
    rng, out = np.random.default_rng(seed), {}
    for i in range(0, len(observations), batch):
        chunk = observations[i : i + batch]
        text = passes.policy.text_rows({"instruction": [o["instruction"] for o in chunk]})
        noise = rng.standard_normal(passes.policy.video_noise_shape(len(chunk))).astype(np.float32)
        latents = passes.encode(np.stack([o["image"] for o in chunk]))
        _, hidden = passes.tokens(latents, noise, text, extra_taps=layers)
        for layer, v in hidden.items():  # [B, T', gh, gw, D]
            out.setdefault(layer, []).append(np.asarray(v[:, 0]).reshape(len(chunk), -1, v.shape[-1]))
    return {k: np.concatenate(v) for k, v in out.items()}


def candidates(hidden: np.ndarray, observations: list[dict], grid_hw: tuple[int, int]):
    """``(features [M, D], is_target [M], observation id [M])`` over the object tokens of each observation."""
    x, y, group = [], [], []
    for n, obs in enumerate(observations):
        p = obs["privileged"]
        tokens = [token_index(q, grid_hw) for q in p["object_positions"]]
        if len(set(tokens)) != len(tokens):
            continue
        for j, k in enumerate(tokens):
            x.append(hidden[n, k])
            y.append(float(j == p["target_object"]))
            group.append(n)
    return np.asarray(x, np.float64), np.asarray(y), np.asarray(group)


def pick_accuracy(train: tuple, test: tuple, ridge: float) -> tuple[float, float]:
    """``(accuracy, chance)`` of the ridge score's top candidate per held-out observation (see the docstring)."""
    (xtr, ytr, _), (xte, yte, gte) = train, test
    mu, sd = xtr.mean(0), xtr.std(0) + 1e-6
    a, b = (xtr - mu) / sd, (xte - mu) / sd
    w = np.linalg.solve(a.T @ a + ridge * np.eye(a.shape[1]), a.T @ (ytr - ytr.mean()))
    score, hits, chance = b @ w, [], []
    for g in np.unique(gte):
        m = gte == g
        hits.append(yte[m][np.argmax(score[m])] == 1.0)
        chance.append(1.0 / m.sum())
    return float(np.mean(hits)), float(np.mean(chance))


def probe(policy, train_scenes: int = 400, test_scenes: int = 150) -> dict:
    """``{"accuracy": {layer: best over RIDGE}, "chance": float, "test_observations": int}``."""
    passes = Passes(policy)
    grid = passes.token_grid[1:]
    tr, te = first_observations(train_scenes, TRAIN_SEED), first_observations(test_scenes, TEST_SEED)
    htr, hte = video_hidden(passes, tr), video_hidden(passes, te)
    accuracy, chance, n = {}, 0.0, 0
    for layer in sorted(htr):
        train, test = candidates(htr[layer], tr, grid), candidates(hte[layer], te, grid)
        accuracy[layer], chance = max(pick_accuracy(train, test, r) for r in RIDGE)
        n = len(np.unique(test[2]))
    return {"accuracy": accuracy, "chance": chance, "test_observations": n}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", required=True, help="a toy-world training checkpoint (step dir or workdir)")
    p.add_argument("--train_scenes", type=int, default=400)
    p.add_argument("--test_scenes", type=int, default=150)
    args = p.parse_args()

    report = probe(load_policy(args.checkpoint), args.train_scenes, args.test_scenes)
    print(json.dumps(report))


if __name__ == "__main__":
    cli.main(main)
