"""Goal-oracle baseline: the demo's action DiT trained on the expert data with the goal handed to it as
state, no pixels. It bounds what the head, flow matching, chunking and the closed loop can do at a given
budget, separating them from perception (reading the goal out of the video features).

    python -m agra_jax.demo.goal_oracle --steps=600 --state=goal    # state + goal position + offset
    python -m agra_jax.demo.goal_oracle --steps=600 --state=plain   # the state alone (lower bound)
    python -m agra_jax.demo.goal_oracle --steps=600 --state=entities  # the scene as guidance tokens
    python -m agra_jax.demo.goal_oracle --state=entities --grid_cell=0.25  # positions known per video token

``goal`` state (float32 ``[8]``): the world state ``[4]``, the goal (instructed object while nothing is held,
else the instructed box) and goal minus hand. Guidance: one zero token (the cross-attention reads nothing).
``entities``: the plain state, and the scene through the cross-attention as perfect perception would
hand it over: one guidance token per entity (hand, instructed object, instructed box, other objects, other
box; ``ENTITY_TOKENS`` rows, zero-padded), each a type one-hot and the centred world position, so the
head must select the instructed entity and read its position as it must from video features.
``--grid_cell=C`` snaps every entity position to the centre of its ``C x C`` world-unit cell: what a head can
read from features that only say which video token holds an entity (the demo's token grid: 0.25, see
:func:`agra_jax.toyworld.world.video_token_cell`). Training follows the demo's head recipe (``configs/demo.py``:
batch, steps, action lr, ``action_noise_repeats`` (tau, eps) draws per sample) at a constant learning rate.
Actions and states are standardised with the training set's mean/std (real steps only); steps past an
episode's end repeat its last action and are masked out of the loss, as in the data pipeline
(``agra_jax.data.windows``); Euler sampling as in the policy.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax

from agra_jax import cli
from agra_jax.models import flow, losses
from agra_jax.models.action_dit import ActionDiT
from agra_jax.models.wam import repeat_rows
from agra_jax.models.wam_config import wam_config
from agra_jax.toyworld.env import RolloutResult, ToyWorldEnv, rollout
from agra_jax.toyworld.expert import expert_episode
from agra_jax.toyworld.world import TABLE

STATES = ("goal", "plain", "entities")
ENTITY_TOKENS = 7  # hand + instructed object + instructed box + up to 3 other objects + 1 other box
ENTITY_TYPES = ("hand", "target_object", "target_box", "object", "box")
TABLE_CENTRE = ((TABLE[0] + TABLE[2]) / 2, (TABLE[1] + TABLE[3]) / 2)  # entity positions are centred on it


def state_features(obs: dict, state: str) -> np.ndarray:
    """The head's state vector for ``obs`` (see the module docstring)."""
    s = np.asarray(obs["state"], np.float32)
    if state not in STATES:
        raise ValueError(f"--state must be one of {STATES}, got {state!r}")
    if state in ("plain", "entities"):
        return s
    p = obs["privileged"]
    goal = np.asarray(p["container_pos"] if p["held"] >= 0 else p["target_pos"], np.float32)
    return np.concatenate([s, goal, goal - s[:2]])


def snap_to_cell(pos: np.ndarray, cell: float) -> np.ndarray:
    """The centre of the ``cell``-sized grid square (world units, origin at 0) that holds ``pos``."""
    return (np.floor(np.asarray(pos, np.float64) / cell) + 0.5) * cell


def entity_tokens(obs: dict, state: str, width: int, grid_cell: float = 0.0) -> np.ndarray:
    """Guidance tokens ``[n, width]`` for ``obs``: one zero token unless ``state == "entities"`` (see the
    module docstring); columns ``[type one-hot (5), position - TABLE_CENTRE (2), 0...]``, positions snapped to
    :func:`snap_to_cell` when ``grid_cell > 0``."""
    tokens = np.zeros((ENTITY_TOKENS if state == "entities" else 1, width), np.float32)
    if state != "entities":
        return tokens
    p = obs["privileged"]
    target, box = int(p["target_object"]), int(p["target_container"])
    entities = [("hand", obs["state"][:2]), ("target_object", p["object_positions"][target])]
    entities.append(("target_box", p["container_positions"][box]))
    entities += [("object", q) for i, q in enumerate(p["object_positions"]) if i != target]
    entities += [("box", q) for i, q in enumerate(p["container_positions"]) if i != box]
    for row, (kind, pos) in enumerate(entities):
        tokens[row, ENTITY_TYPES.index(kind)] = 1.0
        pos = snap_to_cell(pos, grid_cell) if grid_cell > 0 else np.asarray(pos)
        tokens[row, len(ENTITY_TYPES) : len(ENTITY_TYPES) + 2] = pos - TABLE_CENTRE
    return tokens


def expert_windows(
    split: str, episodes: int, seed: int, horizon: int, state: str, noise: float = 0.1, grid_cell: float = 0.0
):
    """``(states [N, Ds], guidance tokens [N, n, D], action chunks [N, horizon, 3], step mask [N, horizon])``
    from the expert's closed-loop episodes; past an episode's end the last action repeats with mask 0."""
    env, states, tokens, chunks, masks = ToyWorldEnv(split, seed), [], [], [], []
    width = wam_config("toy").action.cross_attention_dim
    for ep in range(episodes):
        observations, acts, _ = expert_episode(env, ep, noise, seed)
        feats = [state_features(obs, state) for obs in observations[:-1]]
        toks = [entity_tokens(obs, state, width, grid_cell) for obs in observations[:-1]]
        for t in range(len(acts)):
            steps = np.arange(t, t + horizon)
            states.append(feats[t])
            tokens.append(toks[t])
            chunks.append(acts[np.minimum(steps, len(acts) - 1)])
            masks.append(steps < len(acts))
    states, tokens, chunks = (np.stack(x).astype(np.float32) for x in (states, tokens, chunks))
    return states, tokens, chunks, np.stack(masks)


@dataclasses.dataclass
class OracleHead:
    """A trained head and the standardisation it was trained with."""

    dit: ActionDiT
    params: dict
    state_stats: tuple[np.ndarray, np.ndarray]
    action_stats: tuple[np.ndarray, np.ndarray]
    num_inference_steps: int
    grid_cell: float = 0.0  # entity positions snapped to this cell (``entity_tokens``), in training and closed loop

    def _guidance(self, tokens: jax.Array) -> jax.Array:
        """``tokens [B, n, D]`` -> the head's guidance ``[num_blocks, B, n, D]`` (the same for every block)."""
        return jnp.broadcast_to(tokens, (self.dit.cfg.num_blocks, *tokens.shape))

    def policy(self, state: str, execute: int, seed: int = 0):
        """A closed-loop policy ``obs -> first execute actions of a sampled chunk``."""
        rng, c = np.random.default_rng(seed), self.dit.cfg

        @jax.jit
        def sample(params, s, tokens, noise):
            kv = self.dit.apply({"params": params}, self._guidance(tokens), method="guidance_kv")
            eid = jnp.zeros((1,), jnp.int32)

            def velocity(x, tau):
                return self.dit.apply({"params": params}, kv, s, x, tau, eid, method="velocity")

            return flow.euler_sample(velocity, noise, self.num_inference_steps)

        (smu, ssd), (amu, asd) = self.state_stats, self.action_stats

        def act(obs: dict) -> np.ndarray:
            s = (state_features(obs, state) - smu) / ssd
            tokens = entity_tokens(obs, state, c.cross_attention_dim, self.grid_cell)[None]
            noise = rng.standard_normal((1, c.action_horizon, 3)).astype(np.float32)
            chunk = np.asarray(sample(self.params, jnp.asarray(s[None]), jnp.asarray(tokens), jnp.asarray(noise)))[0]
            return (chunk * asd + amu)[:execute]

        return act


def train_head(
    states: np.ndarray,
    tokens: np.ndarray,
    chunks: np.ndarray,
    mask: np.ndarray,
    *,
    steps: int,
    batch: int,
    lr: float,
    repeats: int = 1,
    grid_cell: float = 0.0,
    seed: int = 0,
):
    """The demo (``toy`` preset) action DiT trained with the flow-matching loss of ``compute_loss``
    (``losses.masked_mse`` over the real steps ``mask [N, K]``) on guidance ``tokens [N, n, D]``;
    ``repeats`` (tau, eps) draws per sample (``WAMConfig.action_noise_repeats``: repeat r of sample i at row
    ``r * batch + i``). ``grid_cell``: the snapping ``tokens`` were made with (kept for the closed loop)."""
    wam = wam_config("toy")
    cfg = wam.action.replace(max_state_dim=states.shape[1], max_action_dim=3, action_horizon=chunks.shape[1])
    dit = ActionDiT(cfg)
    smu, ssd = states.mean(0), states.std(0) + 1e-6
    real = chunks[mask]  # [n_real_steps, 3]
    amu, asd = real.mean(0), real.std(0) + 1e-6
    s_all, a_all = (states - smu) / ssd, (chunks - amu) / asd
    head = OracleHead(dit, {}, (smu, ssd), (amu, asd), wam.num_inference_steps, grid_cell)
    n = batch * repeats
    eid = jnp.zeros((n,), jnp.int32)
    params = dit.init(
        jax.random.PRNGKey(seed),
        head._guidance(jnp.asarray(tokens[:1].repeat(n, 0))),
        jnp.asarray(s_all[:1].repeat(n, 0)),
        jnp.asarray(a_all[:1].repeat(n, 0)),
        jnp.ones((n,)),
        eid,
    )["params"]
    tx = optax.adamw(lr, weight_decay=0.0)
    opt = tx.init(params)

    @jax.jit
    def step(params, opt, s, g, a, m, key):
        s, g, a, m = map(repeat_rows(repeats), (s, g, a, m))
        k_tau, k_eps = jax.random.split(key)
        tau = flow.sample_action_tau(k_tau, n, *wam.action_beta, wam.action_noise_s)
        eps = jax.random.normal(k_eps, a.shape)

        def loss(p):
            pred = dit.apply({"params": p}, head._guidance(g), s, flow.interpolate(a, eps, tau), tau, eid)
            return losses.masked_mse(pred, flow.velocity_target(a, eps), m[..., None])

        value, grads = jax.value_and_grad(loss)(params)
        updates, opt = tx.update(grads, opt, params)
        return optax.apply_updates(params, updates), opt, value

    rng, history = np.random.default_rng(seed), []
    for k in range(steps):
        i = rng.integers(0, len(s_all), batch)
        batch_arrays = (s_all[i], tokens[i], a_all[i], mask[i].astype(np.float32))
        batch_arrays = tuple(jnp.asarray(x) for x in batch_arrays)
        params, opt, value = step(params, opt, *batch_arrays, jax.random.PRNGKey(k))
        history.append(float(value))
    head.params = params
    return head, history


def run(args: argparse.Namespace) -> tuple[RolloutResult, list[float]]:
    windows = expert_windows(
        args.split, args.episodes, args.data_seed, args.horizon, args.state, grid_cell=args.grid_cell
    )
    head, history = train_head(
        *windows,
        steps=args.steps,
        batch=args.batch,
        lr=args.lr,
        repeats=args.repeats,
        grid_cell=args.grid_cell,
        seed=args.seed,
    )
    policy = head.policy(args.state, args.execute, seed=args.seed)
    result = rollout(policy, args.split, args.eval_episodes, seed=args.eval_seed, keep_frames=False)
    return result, history


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--state", choices=STATES, default="goal")
    p.add_argument("--split", default="id")
    p.add_argument("--episodes", type=int, default=200, help="expert training episodes (the demo's 200)")
    p.add_argument("--data_seed", type=int, default=0)
    p.add_argument("--steps", type=int, default=600, help="(the demo's train.num_steps)")
    p.add_argument("--batch", type=int, default=8, help="(the demo's train.batch_size)")
    p.add_argument("--lr", type=float, default=3e-3, help="constant (the demo's optim.action_lr peak)")
    p.add_argument("--repeats", type=int, default=4, help="(tau, eps) draws per sample (model.action_noise_repeats)")
    p.add_argument("--grid_cell", type=float, default=0.0, help="entities: snap positions to cells this wide")
    p.add_argument("--horizon", type=int, default=16)
    p.add_argument("--execute", type=int, default=8)
    p.add_argument("--eval_episodes", type=int, default=20)
    p.add_argument("--eval_seed", type=int, default=1000)
    p.add_argument("--seed", type=int, default=0)
    return p


def main() -> None:
    args = parser().parse_args()
    t0 = time.time()
    result, history = run(args)
    print(
        f"{args.state} state (grid cell {args.grid_cell}), {args.steps} x {args.batch} x {args.repeats} draws, "
        f"lr {args.lr}: loss {np.mean(history[:20]):.3f} -> {np.mean(history[-20:]):.3f}; "
        f"{args.split} success {result.success_rate:.3f}, grasped {result.grasp_rate:.3f} over "
        f"{len(result.success)} episodes ({time.time() - t0:.0f} s)"
    )


if __name__ == "__main__":
    cli.main(main)
