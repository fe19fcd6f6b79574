"""PyTorch reference of the world action model (what exported checkpoints load into).

``WorldActionModel(cfg)`` composes diffusers' ``CosmosTransformer3DModel`` with the bridge, action DiT
and AGRA projector below; ``compute_loss(batch, noise)`` and ``sample_actions(...)`` mirror
``agra_jax.models.wam``; the exported policy: :mod:`agra_jax.torch_ref.policy`.
State-dict <-> JAX params: ``agra_jax.convert.policy_keymap``.
"""

from agra_jax.torch_ref.action_dit import ActionDiT
from agra_jax.torch_ref.bridge import Bridge
from agra_jax.torch_ref.projector import AGRAProjector
from agra_jax.torch_ref.wam import WorldActionModel

__all__ = ["AGRAProjector", "ActionDiT", "Bridge", "WorldActionModel"]
