"""``agra_jax/configs/demo.py``, the one copy (shipped in the package; ``--config=demo`` names it anywhere)."""

from agra_jax.configs.demo import get_config  # noqa: F401
