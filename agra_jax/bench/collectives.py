"""Every collective of a compiled (SPMD-partitioned) program, counted per step and per chip, by mesh axis.

``collectives(hlo_text, mesh)`` reads the optimised HLO (``compiled.as_text()``) and returns one row per
collective instruction: its kind (all-gather, reduce-scatter, all-reduce, all-to-all, collective-permute; the
``-start`` halves of async pairs count once, and an all-reduce inside an ``all-reduce-scatter`` fusion is the
reduce-scatter it implements), the mesh axes its replica groups span, its executions per step (the trip counts
of the ``while`` loops around it multiplied, e.g. the 28 scanned layers), the bytes of its array (the result;
a reduce-scatter's input) and the bytes each chip moves per execution on a ring (``(n-1)/n`` of the array for
all-gather / reduce-scatter / all-to-all, ``2(n-1)/n`` for all-reduce, the array for a permute; ``n`` the group
size). Replica groups come in three spellings: explicit ``{{0,1},{2,3}}``, iota ``[G,S]<=[dims]T(perm)`` and
the mesh form ``mesh['axis_0'=2,...], device_ids=([dims]T(perm)) {'axis_0'}``; device ids are positions in the
flattened mesh (``use_global_device_ids``: partition ids of an SPMD program). ``summarize(rows)`` totals them
by kind and axis; ``time_bounds`` turns the totals and the analytic FLOPs into lower bounds on communication
and compute time per step and the MFU ceiling they imply.
"""

from __future__ import annotations

import re
from collections import defaultdict
from typing import Any

import numpy as np

KINDS = ("all-gather", "reduce-scatter", "all-reduce", "all-to-all", "collective-permute")
_DTYPE_BYTES = {"pred": 1, "s8": 1, "u8": 1, "s16": 2, "u16": 2, "bf16": 2, "f16": 2, "s32": 4, "u32": 4,
                "f32": 4, "s64": 8, "u64": 8, "f64": 8, "c64": 8, "c128": 16}  # fmt: skip
_COMPUTATION = re.compile(r"^(?:ENTRY )?%(\S+) .*\{\s*$")
_INSTR = re.compile(r"^\s*(?:ROOT )?%(\S+) = (.*?) ([a-z\-]+)\((.*)$")
_ARRAY = re.compile(r"\b([a-z]+\d*)\[([\d,]*)\]")
_TRIP = re.compile(r'"known_trip_count":\{"n":"(\d+)"')
_COND = re.compile(r"condition=%([^,\s]+)")
_S32_CONSTANT = re.compile(r"= s32\[\]\S* constant\((\d+)\)")
_CALLEES = re.compile(r"(?:body|calls|branch_computations|to_apply|condition)=\{?%([^,\s)}]+)")
_EXPLICIT = re.compile(r"replica_groups=\{(\{[\d,]*\}(?:,\{[\d,]*\})*)\}")
_IOTA = re.compile(r"replica_groups=\[(\d+),(\d+)\]<=\[([\d,]+)\](?:T\(([\d,]+)\))?")
_MESH = re.compile(r"replica_groups=mesh\[([^\]]*)\], device_ids=\(\[([\d,]+)\](?:T\(([\d,]+)\))?\) \{([^}]*)\}")
_PAIRS = re.compile(r"source_target_pairs=\{(\{\d+,\d+\}(?:,\{\d+,\d+\})*)\}")


def _array_bytes(shape_text: str) -> int:
    """The largest non-scalar array in a (possibly tuple) HLO shape, in bytes."""
    best = 0
    for dtype, dims in _ARRAY.findall(shape_text):
        if dtype in _DTYPE_BYTES and dims:
            best = max(best, int(np.prod([int(d) for d in dims.split(",")])) * _DTYPE_BYTES[dtype])
    return best


def _iota(dims: str, perm: str | None) -> np.ndarray:
    shape = [int(d) for d in dims.split(",")]
    ids = np.arange(int(np.prod(shape))).reshape(shape)
    return ids.transpose([int(p) for p in perm.split(",")]) if perm else ids


def replica_groups(line: str, n_devices: int) -> list[list[int]]:
    """The groups of device positions of one collective instruction (all devices in one group if none given)."""
    if m := _EXPLICIT.search(line):
        return [[int(x) for x in g.split(",") if x] for g in re.findall(r"\{([\d,]*)\}", m.group(1))]
    if m := _IOTA.search(line):
        g, s = int(m.group(1)), int(m.group(2))
        return _iota(m.group(3), m.group(4)).reshape(g, s).tolist()
    if m := _MESH.search(line):
        axes = [(a.split("=")[0].strip("'"), int(a.split("=")[1])) for a in m.group(1).split(",")]
        ids = _iota(m.group(2), m.group(3)).reshape([size for _, size in axes])
        group_axes = [i for i, (name, _) in enumerate(axes) if f"'{name}'" in m.group(4)]
        rest = [i for i in range(len(axes)) if i not in group_axes]
        moved = ids.transpose(rest + group_axes)
        return moved.reshape(-1, int(np.prod([axes[i][1] for i in group_axes]))).tolist()
    if m := _PAIRS.search(line):
        return [[int(a), int(b)] for a, b in re.findall(r"\{(\d+),(\d+)\}", m.group(1))]
    return [list(range(n_devices))]


def mesh_axes_of(groups: list[list[int]], mesh_shape: dict[str, int]) -> tuple[str, ...]:
    """The mesh axes along which the devices of the first group differ (positions in the flattened mesh)."""
    names, sizes = list(mesh_shape), list(mesh_shape.values())
    coords = np.array(np.unravel_index(np.asarray(groups[0]), sizes)).T
    return tuple(n for i, n in enumerate(names) if len(set(coords[:, i])) > 1)


def _computations(text: str) -> tuple[dict[str, list[str]], str]:
    comps: dict[str, list[str]] = {}
    entry, current = "", None
    for line in text.splitlines():
        if m := _COMPUTATION.match(line):
            current = m.group(1)
            comps[current] = []
            if line.startswith("ENTRY"):
                entry = current
        elif current is not None and line.startswith("}"):
            current = None
        elif current is not None:
            comps[current].append(line)
    return comps, entry


def _trip_count(line: str, comps: dict[str, list[str]]) -> int:
    """A ``while``'s trip count: XLA's ``known_trip_count``, else the bound its condition compares the counter
    against (``counter < N`` from 0, the form ``lax.scan`` / ``fori_loop`` lower to)."""
    if m := _TRIP.search(line):
        return int(m.group(1))
    cond = _COND.search(line)
    lines = comps.get(cond.group(1), []) if cond else []
    bounds = [int(m.group(1)) for c in lines if (m := _S32_CONSTANT.search(c))]
    return bounds[0] if len(bounds) == 1 and any("direction=LT" in c for c in lines) else 1


def _executions(comps: dict[str, list[str]], entry: str) -> dict[str, int]:
    """Executions per step of every computation: callers are printed after their callees, so walking the text
    backwards visits every caller first."""
    count: dict[str, int] = defaultdict(int)
    count[entry] = 1
    for name in reversed(list(comps)):
        if not count[name]:
            continue
        for line in comps[name]:
            trip = _trip_count(line, comps) if " while(" in line else 1
            for callee in _CALLEES.findall(line):
                body = f"body=%{callee}" in line or f"condition=%{callee}" in line
                count[callee] += count[name] * (trip if body else 1)
    return count


def collectives(hlo_text: str, mesh_shape: dict[str, int]) -> list[dict[str, Any]]:
    """One row per collective instruction (see the module doc)."""
    n_devices = int(np.prod(list(mesh_shape.values())))
    comps, entry = _computations(hlo_text)
    runs = _executions(comps, entry)
    rows = []
    for comp, lines in comps.items():
        for line in lines:
            m = _INSTR.match(line)
            if not m or not runs.get(comp):
                continue
            op = m.group(3).removesuffix("-start")
            if op not in KINDS or m.group(3).endswith("-done"):
                continue
            kind = "reduce-scatter" if op == "all-reduce" and comp.startswith("all-reduce-scatter") else op
            groups = replica_groups(line, n_devices)
            n = len(groups[0]) if kind != "collective-permute" else 2
            nbytes = _array_bytes(m.group(2))
            if kind == "reduce-scatter" and op == "reduce-scatter":
                nbytes *= n  # its result is one shard of the input
            factor = {"all-reduce": 2 * (n - 1) / n, "collective-permute": 1.0}.get(kind, (n - 1) / n)
            op_name = re.search(r'op_name="([^"]*)"', line)
            rows.append(
                {
                    "kind": kind,
                    "instruction": m.group(1),
                    "axes": mesh_axes_of(groups, mesh_shape) if kind != "collective-permute" else ("permute",),
                    "group_size": n,
                    "executions": runs[comp],
                    "array_bytes": nbytes,
                    "moved_bytes": nbytes * factor,
                    "op_name": op_name.group(1) if op_name else "",
                }
            )
    return rows


def summarize(rows: list[dict]) -> dict[str, Any]:
    """``{"by_kind_axis": {"all-reduce over data": {"ops", "executions", "moved_gb"}}, "moved_gb"}`` per step per
    chip, and the largest ten rows by bytes moved per step."""
    table: dict[str, dict[str, float]] = defaultdict(lambda: {"ops": 0, "executions": 0, "moved_gb": 0.0})
    for r in rows:
        key = f"{r['kind']} over {'x'.join(r['axes']) or 'none'}"
        table[key]["ops"] += 1
        table[key]["executions"] += r["executions"]
        table[key]["moved_gb"] += r["moved_bytes"] * r["executions"] / 1e9
    top = sorted(rows, key=lambda r: -r["moved_bytes"] * r["executions"])[:10]
    return {
        "by_kind_axis": dict(sorted(table.items(), key=lambda kv: -kv[1]["moved_gb"])),
        "moved_gb": sum(v["moved_gb"] for v in table.values()),
        "top": top,
    }


def time_bounds(summary: dict, flops_per_chip: float, peak_tflops: float, ici_gb_s: float) -> dict[str, float]:
    """Lower bounds per step: communication = bytes moved per chip / the chip's whole ICI bandwidth (every link
    busy, nothing else in the way); compute = analytic FLOPs per chip / the bf16 peak. The MFU ceiling with
    perfect overlap is ``compute / max(compute, communication)``, without overlap ``compute / (sum)``."""
    comm = summary["moved_gb"] / ici_gb_s
    compute = flops_per_chip / (peak_tflops * 1e12)
    return {
        "comm_s": comm,
        "compute_s": compute,
        "mfu_ceiling_overlapped": compute / max(compute, comm),
        "mfu_ceiling_serial": compute / (compute + comm),
    }


def format_collectives(summary: dict, bounds: dict | None = None) -> str:
    out = ["| collective | ops | executions / step | GB moved per chip per step |", "|---|---|---|---|"]
    for key, v in summary["by_kind_axis"].items():
        out.append(f"| {key} | {v['ops']} | {v['executions']} | {v['moved_gb']:.2f} |")
    out.append(f"| total | | | {summary['moved_gb']:.2f} |")
    out += ["", "largest (GB per step = moved per execution x executions):"]
    for r in summary["top"]:
        gb = r["moved_bytes"] * r["executions"] / 1e9
        out.append(f"  {gb:7.2f} GB  {r['kind']} over {'x'.join(r['axes'])} x{r['executions']}  {r['op_name'][:110]}")
    if bounds:
        out.append(
            f"lower bounds per step: communication {bounds['comm_s'] * 1e3:.0f} ms, "
            f"compute {bounds['compute_s'] * 1e3:.0f} ms; "
            f"MFU ceiling {100 * bounds['mfu_ceiling_overlapped']:.0f} % overlapped, "
            f"{100 * bounds['mfu_ceiling_serial']:.0f} % serial"
        )
    return "\n".join(out)
