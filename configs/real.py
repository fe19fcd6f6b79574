"""``agra_jax/configs/real.py``, the one copy (shipped in the package; ``--config=real`` names it anywhere)."""

from agra_jax.configs.real import get_config  # noqa: F401
