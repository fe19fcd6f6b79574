"""Benchmarks behind ``python -m agra_jax.bench <what>`` (train, memory, infer, data, vae).

Each module exposes one function returning a dict of numbers (so tests and scripts can call it at
small sizes) plus a ``format_*`` helper for the CLI's text output.
"""
