"""The largest buffers of a compiled XLA program, from its buffer assignment.

``compile_explained(lowered, options, n=12)`` compiles with XLA's dump of the optimised HLO and its buffer
assignment in a temporary directory (:func:`dump_options`) and returns ``(compiled, top_buffers(...))``. A dump
is written only by a real compile: an executable from the persistent compilation cache has none, so a real
compile also writes its buffers beside the cache (``<cache dir>/agra_buffers/<sha256>.json``, keyed by the
lowered program's text, the options, the compile target (topology or devices) and ``n``) and a cache hit reads
them back (``"cached": True``); without that file, or with ``fresh=True`` (the cache off for this one compile), a
hit says ``{"unavailable": why}``.
``top_buffers(dir, module="train_step", n=12)`` reads ``*after_optimizations-buffer-assignment.txt``
and returns the ``n`` largest distinct values of the temporary allocation, each with its HLO instruction,
shape, bytes and the JAX op that made it (``metadata.op_name`` of the optimised HLO, e.g.
``jit(train_step)/jvp(Bridge)/proj/blocks/.../dot_general``), plus the allocation totals by kind
(parameter / output / temp / constant). CPU and GPU dumps share the format.
"""

from __future__ import annotations

import contextlib
import glob
import hashlib
import json
import os
import re
import tempfile
from typing import Any

import jax

_ALLOC = re.compile(r"^allocation (\d+): size (\d+), (.*)$")
_VALUE = re.compile(r"^ value: <\d+ (\S+) @\d+> \(size=(\d+),offset=(\d+)\): (.*)$")
_INSTR = re.compile(r"^\s*(ROOT )?%(\S+) = ")
_OP_NAME = re.compile(r'metadata=\{[^}]*?op_name="([^"]*)"')
_CALLS = re.compile(r"calls=%([^,\s)]+)")
_COMPUTATION = re.compile(r"^(?:ENTRY )?%(\S+) .*\{\s*$")


def dump_options(directory: str) -> dict[str, Any]:
    """Compiler options that write the optimised HLO and buffer assignment of each module into ``directory``."""
    return {"xla_dump_to": directory, "xla_dump_hlo_as_text": True}


@contextlib.contextmanager
def _persistent_cache(enabled: bool):
    old = getattr(jax.config, "jax_enable_compilation_cache", None)  # a jax without the switch: leave it
    if old is not None:
        jax.config.update("jax_enable_compilation_cache", enabled and old)
    try:
        yield
    finally:
        if old is not None:
            jax.config.update("jax_enable_compilation_cache", old)


def _sidecar(lowered, options: dict | None, n: int, module: str, target: str) -> str | None:
    """Where the buffers of this program's compile are kept beside the persistent cache (None: cache off)."""
    cache_dir = getattr(jax.config, "jax_compilation_cache_dir", None)
    if not cache_dir or not getattr(jax.config, "jax_enable_compilation_cache", True):
        return None
    digest = hashlib.sha256()
    for part in (lowered.as_text(), repr(sorted((options or {}).items())), jax.__version__, module, str(n), target):
        digest.update(part.encode())
    return os.path.join(cache_dir, "agra_buffers", digest.hexdigest() + ".json")


def compile_explained(
    lowered, options: dict | None = None, *, n: int = 12, module: str = "train_step", fresh=False, target: str = ""
):
    """``(compiled, buffers)``: ``lowered.compile(options)`` and :func:`top_buffers` of its dump (module doc).

    ``target``: what the program is compiled for beyond its text (a TPU topology's name; default: the visible
    devices' kind and count), part of the buffers' key: two topologies with the same device count lower to the
    same program text."""
    target = target or f"{jax.devices()[0].device_kind} x{jax.device_count()}"
    with tempfile.TemporaryDirectory() as dump, _persistent_cache(not fresh):
        sidecar = None if fresh else _sidecar(lowered, options, n, module, target)
        compiled = lowered.compile(dict(options or {}, **dump_options(dump)))
        if glob.glob(os.path.join(dump, "*after_optimizations-buffer-assignment.txt")):
            info = top_buffers(dump, module, n)
            if sidecar:
                os.makedirs(os.path.dirname(sidecar), exist_ok=True)
                with open(sidecar + ".tmp", "w") as fh:
                    json.dump(info, fh)
                os.replace(sidecar + ".tmp", sidecar)
            return compiled, info
        if sidecar and os.path.exists(sidecar):
            with open(sidecar) as fh:
                return compiled, dict(json.load(fh), cached=True)
        why = "the executable came from the persistent compilation cache (AGRA_JAX_CACHE_DIR=off lists them)"
        return compiled, {"unavailable": why}


def _kind(rest: str) -> str:
    if "preallocated-temp" in rest or rest.startswith("thread-local"):
        return "temp"
    if rest.startswith("parameter"):
        return "parameter"
    if rest.startswith("output"):
        return "output"
    if rest.startswith("constant"):
        return "constant"
    return "other"


def _find(directory: str, module: str, suffix: str) -> str:
    hits = sorted(glob.glob(os.path.join(directory, f"*{module}*after_optimizations{suffix}")))
    hits = [h for h in hits if h.endswith(f"after_optimizations{suffix}")]
    if not hits:
        raise FileNotFoundError(f"no XLA dump *{module}*after_optimizations{suffix} in {directory}")
    return max(hits, key=os.path.getsize)  # the module of interest is the biggest one matching


def op_names(hlo_path: str) -> dict[str, str]:
    """Instruction name -> ``op_name`` metadata of an optimised HLO text dump; a fusion (which carries no
    metadata on XLA:CPU) takes the op name of its fused computation's root, else of its first named op."""
    names: dict[str, str] = {}
    calls: dict[str, str] = {}
    computation_op: dict[str, str] = {}
    current = None
    with open(hlo_path) as fh:
        for line in fh:
            c = _COMPUTATION.match(line)
            if c and " = " not in line:
                current = c.group(1)
                continue
            m = _INSTR.match(line)
            if not m:
                continue
            root, name = m.group(1), m.group(2)
            op = _OP_NAME.search(line)
            if op:
                names[name] = op.group(1)
                if current and (root or current not in computation_op):
                    computation_op[current] = op.group(1)
            target = _CALLS.search(line)
            if target:
                calls[name] = target.group(1)
    for name, target in calls.items():
        if name not in names and target in computation_op:
            names[name] = computation_op[target]
    return names


def top_buffers(directory: str, module: str = "train_step", n: int = 12) -> dict[str, Any]:
    """``{"totals_gb": {kind: GB}, "temp_gb", "top": [{"instruction", "shape", "gb", "op_name"}], "files"}``."""
    assignment = _find(directory, module, "-buffer-assignment.txt")
    hlo = _find(directory, module, ".txt")
    totals: dict[str, float] = {}
    temp_values: dict[str, tuple[int, str]] = {}
    kind = None
    with open(assignment) as fh:
        for line in fh:
            m = _ALLOC.match(line)
            if m:
                kind = _kind(m.group(3))
                totals[kind] = totals.get(kind, 0.0) + int(m.group(2)) / 1e9
                continue
            if not line.startswith(" value:"):
                if line.strip() and not line.startswith(("BufferAssignment", " ")):
                    kind = None  # past the allocation list (stats, used-buffer sections)
                continue
            v = _VALUE.match(line)
            if kind != "temp" or v is None:
                continue
            name, size, shape = v.group(1), int(v.group(2)), v.group(4)
            if "(phi)" in line or shape.startswith("("):  # loop-carried aliases and tuples repeat a buffer
                continue
            if size > temp_values.get(name, (0, ""))[0]:
                temp_values[name] = (size, shape)
    ops = op_names(hlo)
    ranked = sorted(temp_values.items(), key=lambda kv: -kv[1][0])[:n]
    top = [
        {"instruction": name, "shape": shape.split("{")[0], "gb": size / 1e9, "op_name": ops.get(name, "")}
        for name, (size, shape) in ranked
    ]
    return {
        "totals_gb": totals,
        "temp_gb": totals.get("temp", 0.0),
        "top": top,
        "files": [os.path.basename(assignment), os.path.basename(hlo)],
    }


def short_op(op_name: str, width: int = 90) -> str:
    """``jit(train_step)/jvp(...)/a/b/c`` -> the last path components that fit ``width`` characters."""
    parts = op_name.split("/")[1:] or [op_name]
    out = parts[-1]
    for part in reversed(parts[:-1]):
        if len(out) + len(part) + 1 > width:
            return "…/" + out
        out = f"{part}/{out}"
    return out


def format_buffers(info: dict[str, Any]) -> str:
    if "unavailable" in info:
        return f"largest buffers: unavailable ({info['unavailable']})"
    totals = ", ".join(f"{k} {v:.2f}" for k, v in sorted(info["totals_gb"].items()))
    lines = [f"buffer assignment (GB per device): {totals}", "| GB | shape | made by |", "|---|---|---|"]
    for b in info["top"]:
        lines.append(f"| {b['gb']:.2f} | `{b['shape']}` | {short_op(b['op_name']) or b['instruction']} |")
    return "\n".join(lines)
