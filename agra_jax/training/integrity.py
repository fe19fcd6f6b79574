"""Checkpoint integrity: a CRC32 per saved array shard, written and checked by the process that owns the shard.

At a save every process hashes the shards it writes (``addressable_shards`` with ``replica_id == 0``) from the
host copy of the state being saved and, once orbax has committed the step, writes ``<step>/checksums/
process_<i>.json`` (``{item: {array key: [[index, crc32], ...]}}``, ``index`` = ``[[start, stop], ...]`` per
dimension). At a restore every process hashes the regions of those records that lie inside its own restored
replica-0 shards (all of them when the mesh is the same; a region split across a new mesh's shards is not
checked), so a flipped bit that decompresses cleanly is caught. No gather: each process reads every file and
checks what it holds. Cost (zlib's CRC32, one core): docs/reliability.md.
"""

from __future__ import annotations

import json
import os
import zlib
from typing import Any

import jax
import numpy as np

CHECKSUMS_DIR = "checksums"
FORMAT = "agra_jax.checksums/1"


class ChecksumMismatch(ValueError):
    """A restored array region whose CRC32 differs from the one recorded at the save (the message names it)."""


def crc32(array: np.ndarray) -> int:
    return zlib.crc32(np.ascontiguousarray(array).reshape(-1).view(np.uint8))


def _region(index: tuple, shape: tuple) -> list[list[int]]:
    return [list(s.indices(n)[:2]) for s, n in zip(index, shape, strict=True)]


def _leaves(tree: Any):
    for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
        if isinstance(leaf, jax.Array):
            yield jax.tree_util.keystr(path), leaf


def host_shards(tree: Any) -> list[tuple[str, list, np.ndarray]]:
    """``(key, region, host array)`` of every shard this process writes; taken at the save, before the state can be
    donated (zero-copy on CPU, a device-to-host copy on accelerators)."""
    out = []
    for key, leaf in _leaves(tree):
        for shard in leaf.addressable_shards:
            if shard.replica_id == 0:
                out.append((key, _region(shard.index, leaf.shape), np.asarray(shard.data)))
    return out


def records(shards: list[tuple[str, list, np.ndarray]]) -> dict[str, list]:
    out: dict[str, list] = {}
    for key, region, data in shards:
        out.setdefault(key, []).append([region, crc32(data)])
    return out


def checksum_path(step_dir: str, process_index: int) -> str:
    return os.path.join(step_dir, CHECKSUMS_DIR, f"process_{process_index}.json")


def write(step_dir: str, process_index: int, items: dict[str, dict]) -> None:
    """Write this process's records of ``items`` (``{item: records}``) atomically."""
    path = checksum_path(step_dir, process_index)
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(f"{path}.tmp", "w") as fh:
        json.dump({"format": FORMAT, "algorithm": "crc32", "items": items}, fh)
    os.replace(f"{path}.tmp", path)


def read(step_dir: str) -> dict[str, dict[str, list]] | None:
    """Every process's records merged, ``{item: {key: [[region, crc, file], ...]}}``; None when the step has none
    (a checkpoint written before checksums, or a run killed between orbax's commit and their write)."""
    root = os.path.join(step_dir, CHECKSUMS_DIR)
    if not os.path.isdir(root):
        return None
    merged: dict[str, dict[str, list]] = {}
    for name in sorted(os.listdir(root)):
        if not name.endswith(".json"):
            continue
        path = os.path.join(root, name)
        try:
            with open(path) as fh:
                items = json.load(fh)["items"]
        except (OSError, ValueError, KeyError) as err:
            raise ChecksumMismatch(f"unreadable checksum file {path}: {err}") from err
        for item, recs in items.items():
            for key, entries in recs.items():
                merged.setdefault(item, {}).setdefault(key, []).extend([r, c, path] for r, c in entries)
    return merged


def _inside(region: list, outer: list) -> bool:
    return all(o0 <= r0 and r1 <= o1 for (r0, r1), (o0, o1) in zip(region, outer, strict=True))


def verify(tree: Any, recorded: dict[str, list], where: str) -> tuple[int, int]:
    """Check the restored ``tree`` against ``recorded`` (one item of :func:`read`); returns ``(checked, recorded)``
    region counts. Raises :class:`ChecksumMismatch` naming the array, its region and ``where``."""
    checked = total = 0
    leaves = dict(_leaves(tree))
    for key, entries in recorded.items():
        total += len(entries)
        leaf = leaves.get(key)
        if leaf is None:
            raise ChecksumMismatch(f"{where}: array {key} is recorded in {entries[0][2]} but not restored")
        for shard in leaf.addressable_shards:
            if shard.replica_id != 0:
                continue
            outer = _region(shard.index, leaf.shape)
            data = None
            for region, crc, path in entries:
                if not _inside(region, outer):
                    continue
                data = np.asarray(shard.data) if data is None else data
                local = tuple(slice(r0 - o0, r1 - o0) for (r0, r1), (o0, _) in zip(region, outer, strict=True))
                checked += 1
                if crc32(data[local]) != crc:
                    raise ChecksumMismatch(
                        f"{where}: array {key} region {region} has CRC32 {crc32(data[local]):08x}, "
                        f"{crc:08x} when saved ({path})"
                    )
    return checked, total
