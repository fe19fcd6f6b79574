"""Flax modules of the world action model: video DiT, bridge, action DiT, AGRA projector, target encoders, VAE,
the flow-matching and loss functions (bottom layer: imports no other agra_jax package)."""
