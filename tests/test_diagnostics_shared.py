"""Shared by the diagnostics, eval and serve tests (no tests here): one loaded demo policy per session,
since ``load_policy`` compiles the frozen VAE's initialiser."""

import functools

from agra_jax.policy import load_policy as _load_policy
from agra_jax.policy import resolve_checkpoint


@functools.lru_cache(maxsize=2)
def _cached(step_dir: str):
    return _load_policy(step_dir)


def demo_policy(checkpoint: str):
    """``load_policy`` with a per-session cache keyed by the resolved step directory."""
    return _cached(resolve_checkpoint(checkpoint))
