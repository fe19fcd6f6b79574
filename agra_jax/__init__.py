"""agra_jax."""
