"""Toy tabletop world as a data source: a thin re-export of ``agra_jax.toyworld`` (see that package)."""

from agra_jax.toyworld import *  # noqa: F403
from agra_jax.toyworld import __all__  # noqa: F401
