"""Device mesh construction and logical-axis sharding rules.

Mesh axes are ``("data", "fsdp", "tensor", "context")``. Modules name their parameter and
activation axes logically (``embed``, ``heads``, ``activation_batch``...); the rules below map
them to mesh axes (``DEFAULT_RULES``, the base config's ``mesh.rules``). ``None`` means replicated.
"""

from __future__ import annotations

from collections.abc import Sequence

import flax.linen as nn
import jax
import numpy as np
from jax.sharding import AxisType, Mesh, NamedSharding, PartitionSpec

from agra_jax.config.base import DEFAULT_RULES

MESH_AXES = ("data", "fsdp", "tensor", "context")


def mesh_shape(sizes: Sequence[int], n_devices: int) -> tuple[int, ...]:
    """Resolve one ``-1`` in ``sizes`` (data, fsdp, tensor, context) so the product is ``n_devices``."""
    sizes = list(sizes)
    if len(sizes) != len(MESH_AXES):
        raise ValueError(f"mesh sizes must give {MESH_AXES}, got {sizes}")
    if sizes.count(-1) > 1:
        raise ValueError(f"mesh sizes {sizes}: at most one -1")
    known = int(np.prod([s for s in sizes if s != -1]))
    if -1 in sizes:
        if n_devices % known:
            raise ValueError(f"mesh sizes {sizes} do not divide {n_devices} devices")
        sizes[sizes.index(-1)] = n_devices // known
    if int(np.prod(sizes)) != n_devices:
        raise ValueError(f"mesh sizes {sizes} multiply to {int(np.prod(sizes))}, but there are {n_devices} devices")
    return tuple(sizes)


def make_mesh(sizes: Sequence[int] = (-1, 1, 1, 1), devices: Sequence[jax.Device] | None = None) -> Mesh:
    """A mesh over ``devices`` (default: all). With no ``-1`` and fewer devices named than exist, the first
    ``prod(sizes)`` devices are used (e.g. an unsharded single-device run on a multi-device host)."""
    devices = list(jax.devices() if devices is None else devices)
    if -1 not in sizes and int(np.prod(sizes)) < len(devices) and jax.process_count() == 1:
        devices = devices[: int(np.prod(sizes))]
    shape = mesh_shape(sizes, len(devices))
    return jax.make_mesh(shape, MESH_AXES, axis_types=(AxisType.Auto,) * len(MESH_AXES), devices=devices)


def fit_to_shapes(abstract_tree, shardings):
    """Replicate any array dimension its sharding would split unevenly (e.g. a 26-wide tiny layer on
    fsdp=4); every other dimension keeps its mesh axes. Leaves are matched by tree position."""

    def fit(leaf, sharding):
        if not isinstance(sharding, NamedSharding):
            return sharding
        spec = list(sharding.spec) + [None] * (len(leaf.shape) - len(sharding.spec))
        for dim, axes in enumerate(spec[: len(leaf.shape)]):
            names = axes if isinstance(axes, tuple) else (axes,) if axes else ()
            size = int(np.prod([sharding.mesh.shape[a] for a in names])) if names else 1
            if leaf.shape[dim] % size:
                spec[dim] = None
        return NamedSharding(sharding.mesh, PartitionSpec(*spec[: len(leaf.shape)]))

    return jax.tree_util.tree_map(fit, abstract_tree, shardings)


def logical_shardings(abstract_tree, mesh: Mesh, rules=DEFAULT_RULES):
    """NamedShardings for a (boxed, from ``eval_shape(init)``) tree of ``nn.Partitioned`` leaves."""
    specs = nn.get_partition_spec(abstract_tree)
    return nn.logical_to_mesh_sharding(specs, mesh, rules)


def unbox(tree):
    """Strip ``nn.Partitioned`` boxes, keeping the raw arrays (no sharding constraint is applied, so this
    also works eagerly under ``jax.set_mesh``)."""
    is_box = lambda x: isinstance(x, nn.meta.AxisMetadata)  # noqa: E731
    return jax.tree_util.tree_map(lambda x: x.value if is_box(x) else x, tree, is_leaf=is_box)


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, PartitionSpec())
