"""``agra_jax/configs/sim.py``, the one copy (shipped in the package; ``--config=sim`` names it anywhere)."""

from agra_jax.configs.sim import get_config  # noqa: F401
