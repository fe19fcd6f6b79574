"""agra_jax: a JAX/Flax training stack for AGRA world action models.

``agra_jax.load_policy(checkpoint)`` returns the deployable JAX policy (see :mod:`agra_jax.policy`);
``agra_jax.convert.load_torch(kind, path)`` imports public PyTorch weights.
"""


def load_policy(checkpoint: str):
    """The JAX policy of a training checkpoint (step directory or workdir); see :mod:`agra_jax.policy`."""
    # imported on call: the package's __init__ runs before every submodule, which must not pull in the policy stack
    from agra_jax.policy import load_policy as _load

    return _load(checkpoint)


__all__ = ["load_policy"]
