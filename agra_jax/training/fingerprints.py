"""Content fingerprints of the files a run reads besides its data and its trained weights.

A checkpoint records, in its policy assets (``stats`` item, key ``fingerprints``), the size and a hash of
every file behind ``init.vae``, ``init.target``, ``text.path`` (``text.kind="cache"``) and
``data.stats_path`` as the run found them. ``load_policy`` (hence eval, serve and diagnostics) and the export
check the files they read again (the VAE and the text cache) with :func:`verify`; a resumed run checks all of
them (:mod:`agra_jax.training.resume`). The normalisation statistics themselves travel in the checkpoint.

The hash is cheap on purpose, so a 2B-parameter directory is fingerprinted in milliseconds: files up to
``2 * CHUNK`` bytes are hashed whole; larger ones by sha256 over their size, their safetensors header (the
names, dtypes, shapes and offsets of every tensor) and their first and last ``CHUNK`` bytes. An edit that
keeps the size and the header and touches only the middle of a large file goes unseen.
"""

from __future__ import annotations

import hashlib
import logging
import os
import struct
from collections.abc import Mapping

from agra_jax.config.errors import InputChangedError
from agra_jax.config.typed import substitute_workdir
from agra_jax.data.text import CACHE_FILES

log = logging.getLogger("agra_jax.train")

CHUNK = 1 << 20
_MAX_HEADER = 100 << 20


def file_fingerprint(path: str) -> dict:
    """``{"size": bytes, "sha256": hex}`` of one file (whole when small; see the module docstring)."""
    size = os.path.getsize(path)
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        if size <= 2 * CHUNK:
            h.update(fh.read())
        else:
            h.update(struct.pack("<Q", size))
            if path.endswith(".safetensors"):
                (n,) = struct.unpack("<Q", fh.read(8))
                h.update(fh.read(min(n, _MAX_HEADER)))
            fh.seek(0)
            h.update(fh.read(CHUNK))
            fh.seek(size - CHUNK)
            h.update(fh.read(CHUNK))
    return {"size": size, "sha256": h.hexdigest()}


def path_fingerprint(path: str, names: tuple[str, ...] | None = None) -> dict:
    """``{"path": abs path, "files": {relative name: file_fingerprint}}`` of a directory's files (``names`` only,
    when given; else every regular file below it, hidden ones skipped), or of one file (name ``""``)."""
    path = os.path.abspath(path)
    if not os.path.exists(path):
        raise FileNotFoundError(f"{path} not found")
    if os.path.isfile(path):
        return {"path": path, "files": {"": file_fingerprint(path)}}  # "": the path itself
    if names is None:
        rels = []
        for root, dirs, files in os.walk(path):
            dirs[:] = sorted(d for d in dirs if not d.startswith("."))
            rels += [os.path.relpath(os.path.join(root, f), path) for f in files if not f.startswith(".")]
    else:
        rels = list(names)
    return {"path": path, "files": {rel: file_fingerprint(os.path.join(path, rel)) for rel in sorted(rels)}}


def run_inputs(config, workdir: str, *, target: bool) -> dict[str, tuple[str, tuple[str, ...] | None]]:
    """``{config field: (path, file names or None)}`` of the inputs this run reads (``target``: it runs an AGRA
    target encoder)."""
    out: dict[str, tuple[str, tuple[str, ...] | None]] = {}
    if config.init.vae:
        out["init.vae"] = (config.init.vae, None)
    if target and config.init.target:
        out["init.target"] = (config.init.target, None)
    if config.text.kind == "cache" and config.text.path:
        out["text.path"] = (config.text.path, CACHE_FILES)
    stats = substitute_workdir(config.data.stats_path, workdir)
    if stats:
        out["data.stats_path"] = (stats, None)
    return out


def run_fingerprints(config, workdir: str, *, target: bool) -> dict[str, dict]:
    """``{config field: path_fingerprint}`` of :func:`run_inputs` (what a checkpoint records)."""
    inputs = run_inputs(config, workdir, target=target)
    return {field: path_fingerprint(path, names) for field, (path, names) in inputs.items()}


def _file_change(a: dict | None, b: dict | None) -> str:
    if a is None:
        return "added"
    if b is None:
        return "removed"
    return f"size {a['size']} -> {b['size']}, sha256 {a['sha256'][:12]} -> {b['sha256'][:12]}"


def changes(recorded: Mapping[str, dict], current: Mapping[str, dict]) -> list[str]:
    """One line per file whose fingerprint differs between two :func:`run_fingerprints`, and per input only one
    side has. Contents are compared, not paths (a moved workdir is the same run; a changed field shows in the
    config diff)."""
    lines = []
    for field in sorted(set(recorded) | set(current)):
        old, new = recorded.get(field), current.get(field)
        if old is None or new is None:
            lines.append(f"{field}: {old and old['path']!r} -> {new and new['path']!r}")
            continue
        for name in sorted(set(old["files"]) | set(new["files"])):
            a, b = old["files"].get(name), new["files"].get(name)
            if a != b:
                where = os.path.join(new["path"], name) if name else new["path"]
                lines.append(f"{field}: {where} changed ({_file_change(a, b)})")
    return lines


def verify(recorded: Mapping[str, dict] | None, inputs: Mapping[str, tuple[str, tuple[str, ...] | None]], where: str):
    """Fail naming every file of ``inputs`` (``{field: (path, names)}``, the files about to be read) that differs
    from what checkpoint ``where`` recorded. A checkpoint from before fingerprints existed gets a warning."""
    if recorded is None:
        log.warning("%s records no input fingerprints (older checkpoint): %s not verified", where, ", ".join(inputs))
        return
    lines, current = [], {}
    for field, (path, names) in inputs.items():
        if not os.path.exists(path):
            lines.append(f"{field}: {path} not found")
        else:
            current[field] = path_fingerprint(path, names)
    lines += changes({f: recorded[f] for f in current if f in recorded}, current)
    if lines:
        raise InputChangedError(
            f"{where} was trained with other input files than these:\n  "
            + "\n  ".join(lines)
            + "\nrestore the files the run used, or retrain with these"
        )
