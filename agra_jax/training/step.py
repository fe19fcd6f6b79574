"""The train state and the single jitted train step.

``state = TrainState(step, params, opt_state, ema_params, rng, nonfinite_streak, nonfinite_total)``.
Per-step randomness is ``fold_in(state.rng, state.step)``: a resumed run draws exactly the noise an
uninterrupted run would. A step whose loss or gradients are not finite leaves params, optimizer
state and EMA untouched, increments ``nonfinite_streak`` (reset by the next good step) and
``nonfinite_total``; the loop aborts after ``train.max_nonfinite`` in a row.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import optax

from agra_jax.training.optim import group_grad_norms

LossFn = Callable[[Any, Any, Mapping[str, jax.Array], jax.Array], tuple[jax.Array, dict[str, jax.Array]]]


@flax.struct.dataclass
class TrainState:
    step: jax.Array
    params: Any
    opt_state: Any
    ema_params: Any
    rng: jax.Array
    nonfinite_streak: jax.Array
    nonfinite_total: jax.Array


def init_train_state(params: Any, tx: optax.GradientTransformation, rng: jax.Array, ema: bool) -> TrainState:
    return TrainState(
        step=jnp.zeros((), jnp.int32),
        params=params,
        opt_state=tx.init(params),
        ema_params=jax.tree_util.tree_map(jnp.copy, params) if ema else None,
        rng=rng,
        nonfinite_streak=jnp.zeros((), jnp.int32),
        nonfinite_total=jnp.zeros((), jnp.int32),
    )


def _all_finite(tree: Any) -> jax.Array:
    leaves = [jnp.all(jnp.isfinite(x)) for x in jax.tree_util.tree_leaves(tree)]
    return jnp.all(jnp.stack(leaves)) if leaves else jnp.array(True)


def make_train_step(
    loss_fn: LossFn,
    tx: optax.GradientTransformation,
    labels: Mapping[str, Any],
    schedules: Mapping[str, Callable[[jax.Array], jax.Array]],
    ema_decay: float = 0.0,
) -> Callable[[TrainState, Any, Mapping[str, jax.Array]], tuple[TrainState, dict[str, jax.Array]]]:
    """``train_step(state, frozen, batch) -> (state, metrics)``; jit it with shardings in the caller.

    ``loss_fn(params, frozen, batch, rng) -> (loss, aux)``; ``frozen`` holds the encoders that are not
    trained (VAE, target encoder, text table) and is never differentiated. Parameter groups the stage
    freezes (every leaf of ``labels[key]`` is ``"frozen"``) are not differentiated either: their
    gradients are zeros, so ``head_finetune`` runs no video-DiT backward pass.
    """
    frozen_keys = frozenset(k for k, sub in labels.items() if set(jax.tree_util.tree_leaves(sub)) == {"frozen"})

    def train_step(state: TrainState, frozen: Any, batch: Mapping[str, jax.Array]):
        rng = jax.random.fold_in(state.rng, state.step)
        fixed = {k: v for k, v in state.params.items() if k in frozen_keys}
        trained = {k: v for k, v in state.params.items() if k not in frozen_keys}

        def loss_of_trained(p):
            return loss_fn({**p, **fixed}, frozen, batch, rng)

        (loss, aux), grads = jax.value_and_grad(loss_of_trained, has_aux=True)(trained)
        zeros = jax.tree_util.tree_map(jnp.zeros_like, fixed)
        grads = {k: grads[k] if k in grads else zeros[k] for k in state.params}
        updates, opt_state = tx.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        finite = jnp.isfinite(loss) & _all_finite(grads)

        def pick(new, old):
            return jax.tree_util.tree_map(lambda n, o: jnp.where(finite, n, o), new, old)

        params = pick(params, state.params)
        opt_state = pick(opt_state, state.opt_state)
        ema = state.ema_params
        if ema is not None:
            blended = jax.tree_util.tree_map(lambda e, p: ema_decay * e + (1.0 - ema_decay) * p, ema, params)
            ema = pick(blended, ema)
        streak = jnp.where(finite, 0, state.nonfinite_streak + 1)
        new_state = state.replace(
            step=state.step + 1,
            params=params,
            opt_state=opt_state,
            ema_params=ema,
            nonfinite_streak=streak,
            nonfinite_total=state.nonfinite_total + (1 - finite.astype(jnp.int32)),
        )
        metrics = {"loss": loss, **aux, **group_grad_norms({k: grads[k] for k in trained}, labels)}
        for group, schedule in schedules.items():
            metrics[f"lr_{group}"] = schedule(state.step)
        metrics["update_skipped"] = 1 - finite.astype(jnp.int32)
        metrics["nonfinite_streak"] = streak
        return new_state, metrics

    return train_step
