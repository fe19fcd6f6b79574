"""Persistent XLA compilation cache (on by default for the bench and training entry points).

``enable_compilation_cache()`` points ``jax_compilation_cache_dir`` at ``$AGRA_JAX_CACHE_DIR`` or
``~/.cache/agra_jax/xla`` so a second run of the same step skips compilation (the real-config train
step takes minutes to compile). ``AGRA_JAX_CACHE_DIR=off`` (or ``none`` / ``0``) disables it.
"""

from __future__ import annotations

import os

import jax

# XLA options for programs whose run time does not matter (one-shot random inits, CPU tests):
# backend optimisation off. The micro VAE's random init compiles in 5.8 s instead of 32.7 s.
FAST_COMPILE = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}
# The same options as ``XLA_FLAGS`` words, for every program of a process (the test suite and its subprocesses).
FAST_COMPILE_FLAGS = " ".join(f"--{k}={str(v).lower()}" for k, v in FAST_COMPILE.items())
DEFAULT_DIR = os.path.join(os.path.expanduser("~"), ".cache", "agra_jax", "xla")
_OFF = ("", "0", "off", "none", "false")


def enable_compilation_cache(cache_dir: str | None = None, *, min_compile_time_s: float = 1.0) -> str | None:
    """Enable the persistent cache in ``cache_dir`` (default: env ``AGRA_JAX_CACHE_DIR`` or :data:`DEFAULT_DIR`).

    Only programs that took at least ``min_compile_time_s`` to compile are written. Returns the
    directory in use, or None when disabled via ``AGRA_JAX_CACHE_DIR=off``.
    """
    if cache_dir is None:
        cache_dir = os.environ.get("AGRA_JAX_CACHE_DIR", DEFAULT_DIR)
    if cache_dir.strip().lower() in _OFF:
        return None
    cache_dir = os.path.abspath(os.path.expanduser(cache_dir))
    os.makedirs(cache_dir, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", cache_dir)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", float(min_compile_time_s))
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return cache_dir
