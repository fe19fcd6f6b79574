"""Declarative key maps between PyTorch state dicts and Flax parameter trees.

A :class:`Rule` pairs a torch key pattern with a Flax path. Placeholders ``{name}`` that appear
in both are substituted (``down_blocks.{i}`` -> ``down_blocks_{i}``); a placeholder that appears
only in the torch pattern is a *stacked* axis: the tensors for 0..n-1 are stacked along a new
leading axis (this is how ``nn.scan`` stores layers). Transforms carry their exact inverse so the
same table serves import (torch -> JAX) and export (JAX -> torch).

Application is strict: every torch key must match a rule or an ``ignore`` pattern, every target
leaf must be filled exactly once, and shapes must equal the target's. Errors list what is wrong.
"""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import Any

import numpy as np

Array = np.ndarray


@dataclasses.dataclass(frozen=True)
class Transform:
    """A tensor layout change with its inverse (torch layout <-> Flax layout)."""

    name: str
    to_jax: Callable[[Array], Array]
    to_torch: Callable[[Array], Array]


IDENTITY = Transform("identity", lambda x: x, lambda x: x)
LINEAR = Transform("linear", lambda x: x.T, lambda x: x.T)  # (out, in) <-> (in, out)
CONV2D = Transform("conv2d", lambda x: x.transpose(2, 3, 1, 0), lambda x: x.transpose(3, 2, 0, 1))
CONV3D = Transform(
    "conv3d", lambda x: x.transpose(2, 3, 4, 1, 0), lambda x: x.transpose(4, 3, 0, 1, 2)
)  # (O, I, kT, kH, kW) <-> (kT, kH, kW, I, O)


def squeeze_trailing(n: int) -> Transform:
    """Drop ``n`` trailing singleton dims (e.g. a (C,1,1,1) gamma -> (C,)) and restore them on export."""
    return Transform(
        f"squeeze_trailing_{n}",
        lambda x: x.reshape(x.shape[: x.ndim - n]),
        lambda x: x.reshape(x.shape + (1,) * n),
    )


@dataclasses.dataclass(frozen=True)
class Rule:
    torch: str
    jax: str
    transform: Transform = IDENTITY

    def _placeholders(self, text: str) -> list[str]:
        return re.findall(r"\{(\w+)\}", text)

    @property
    def stacked(self) -> list[str]:
        jax_names = set(self._placeholders(self.jax))
        return [p for p in self._placeholders(self.torch) if p not in jax_names]

    @property
    def torch_regex(self) -> re.Pattern:
        return _pattern_to_regex(self.torch, sep=r"\.")

    @property
    def jax_regex(self) -> re.Pattern:
        return _pattern_to_regex(self.jax, sep="/")


def _pattern_to_regex(pattern: str, sep: str) -> re.Pattern:
    parts = re.split(r"(\{\w+\})", pattern)
    out = []
    for part in parts:
        m = re.fullmatch(r"\{(\w+)\}", part)
        out.append(f"(?P<{m.group(1)}>\\d+)" if m else re.escape(part))
    return re.compile("".join(out) + "$")


class KeyMapError(ValueError):
    """A state dict and a parameter tree do not correspond exactly."""


def _flatten(tree: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    out = {}
    for key, value in tree.items():
        path = f"{prefix}{key}"
        if isinstance(value, Mapping):
            out.update(_flatten(value, path + "/"))
        else:
            out[path] = value
    return out


def _unflatten(flat: Mapping[str, Any]) -> dict[str, Any]:
    tree: dict[str, Any] = {}
    for path, value in flat.items():
        node = tree
        *parents, leaf = path.split("/")
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = value
    return tree


def _shape_of(leaf: Any) -> tuple[int, ...]:
    return tuple(getattr(leaf, "shape", np.shape(leaf)))


def _first_match(compiled: Sequence[tuple[Rule, re.Pattern]], key: str) -> tuple[Rule, re.Match] | None:
    for rule, regex in compiled:
        m = regex.match(key)
        if m:
            return rule, m
    return None


def torch_to_flax(
    state_dict: Mapping[str, Array],
    rules: Sequence[Rule],
    target: Mapping[str, Any],
    *,
    ignore: Iterable[str] = (),
    source: str = "state dict",
) -> dict[str, Any]:
    """Map ``state_dict`` onto the nested ``target`` tree (arrays or ShapeDtypeStructs).

    Returns a nested dict of numpy arrays with the target's shapes and dtypes.
    Raises :class:`KeyMapError` naming unexpected keys, missing leaves and shape mismatches.
    """
    ignore_res = [re.compile(p) for p in ignore]
    compiled = [(rule, rule.torch_regex) for rule in rules]
    groups: dict[str, tuple[Rule, dict[tuple[int, ...], Array], dict[tuple[int, ...], str]]] = {}
    unexpected: list[str] = []
    for key, value in state_dict.items():
        if any(r.search(key) for r in ignore_res):
            continue
        found = _first_match(compiled, key)
        if found is None:
            unexpected.append(key)
            continue
        rule, m = found
        jax_path = rule.jax.format(**{k: v for k, v in m.groupdict().items() if k not in rule.stacked})
        index = tuple(int(m.group(p)) for p in rule.stacked)
        entry = groups.setdefault(jax_path, (rule, {}, {}))
        if index in entry[1]:
            raise KeyMapError(f"{source}: keys {entry[2][index]!r} and {key!r} both map to {jax_path}")
        entry[1][index] = np.asarray(value)
        entry[2][index] = key

    flat_target = _flatten(target)
    out: dict[str, Array] = {}
    problems: list[str] = []
    for jax_path, (rule, tensors, keys) in groups.items():
        if jax_path not in flat_target:
            unexpected.extend(keys.values())
            continue
        if rule.stacked:
            n_dims = len(rule.stacked)
            sizes = [max(i[d] for i in tensors) + 1 for d in range(n_dims)]
            expected = {tuple(ix) for ix in np.ndindex(*sizes)}
            if set(tensors) != expected:
                gaps = sorted(expected - set(tensors))[:5]
                problems.append(f"{jax_path}: stacked keys incomplete, missing indices {gaps} ({rule.torch})")
                continue
            parts = [rule.transform.to_jax(tensors[i]) for i in sorted(tensors)]
            odd = [keys[i] for i, p in zip(sorted(tensors), parts, strict=True) if p.shape != parts[0].shape]
            if odd:
                problems.append(f"{jax_path}: shape of {odd[:3]} differs from {keys[sorted(tensors)[0]]!r}")
                continue
            arr = np.stack(parts)
            arr = arr.reshape(tuple(sizes) + arr.shape[1:])
        else:
            arr = rule.transform.to_jax(tensors[()])
        want = flat_target[jax_path]
        if _shape_of(arr) != _shape_of(want):
            problems.append(
                f"{jax_path}: shape {_shape_of(arr)} from {rule.torch} does not match model {_shape_of(want)}"
            )
            continue
        dtype = getattr(want, "dtype", arr.dtype)
        out[jax_path] = np.asarray(arr).astype(dtype)
    missing = sorted(set(flat_target) - set(out) - {p for p in groups if any(p in s for s in problems)})
    if unexpected or missing or problems:
        lines = [f"{source} does not match the model exactly:"]
        if missing:
            lines.append(f"  {len(missing)} model parameters not filled: {missing[:10]}")
        if unexpected:
            lines.append(f"  {len(unexpected)} unexpected keys: {sorted(unexpected)[:10]}")
        lines.extend(f"  {p}" for p in problems[:10])
        raise KeyMapError("\n".join(lines))
    return _unflatten(out)


def flax_to_torch(params: Mapping[str, Any], rules: Sequence[Rule], *, source: str = "params") -> dict[str, Array]:
    """Inverse of :func:`torch_to_flax`: every leaf must match exactly one rule."""
    flat = {k: np.asarray(v) for k, v in _flatten(params).items()}
    compiled = [(rule, rule.jax_regex) for rule in rules]
    out: dict[str, Array] = {}
    unmatched = []
    for path, arr in flat.items():
        found = _first_match(compiled, path)
        if found is None:
            unmatched.append(path)
            continue
        rule, m = found
        subs = m.groupdict()
        stacked = rule.stacked
        if not stacked:
            out[rule.torch.format(**subs)] = rule.transform.to_torch(arr)
            continue
        lead = arr.shape[: len(stacked)]
        for ix in np.ndindex(*lead):
            key = rule.torch.format(**subs, **dict(zip(stacked, ix, strict=True)))
            out[key] = np.ascontiguousarray(rule.transform.to_torch(arr[ix]))
    if unmatched:
        raise KeyMapError(f"{source}: {len(unmatched)} parameters have no rule: {unmatched[:10]}")
    return out
