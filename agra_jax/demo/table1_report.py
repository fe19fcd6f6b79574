"""The Table-1 protocol's summary (:mod:`agra_jax.demo.table1`): per arm, mean +- standard error over training seeds
of each measure, the paper's numbers beside them, and the verdict rule fixed with the protocol.

Verdict (AGRA vs WAM, per measure): ``d`` = mean(AGRA) - mean(WAM) signed so that the paper's direction is
positive (higher Attention-in-Mask, sensitivity ratio, CKA and success; lower Centroid Error), ``se`` =
sqrt(se_AGRA^2 + se_WAM^2); ``d >= 2 se``: "paper's direction"; ``0 < d < 2 se``: "paper's direction, within
noise"; ``-2 se < d <= 0``: "opposite, within noise"; ``d <= -2 se``: "opposite direction".
"""

from __future__ import annotations

import dataclasses
import json
import math
import os

import numpy as np

ARMS = ("agra_l8", "wam", "freeze_backbone")
SPLITS = ("id", "semantic", "instance", "attribute")
# Table 1 of the paper: Matched Sensitivity Ratio, AGRA vs WAM (real robot)
PAPER_MSR = {"mean": (10.31, 8.41), "zero": (2.82, 1.95), "shuffle": (1.01, 0.99), "swap": (10.19, 8.36)}


def measures(p) -> list[tuple[str, str, int, str]]:
    """``(key, label, paper direction (+1 higher / -1 lower is better), paper's AGRA vs WAM)`` in table order."""
    rows = [
        ("aim", "Attention-in-Mask ratio (action head, mean over blocks)", +1, "AGRA higher (figure)"),
        ("aim_chance", "  chance (interaction tokens / all)", 0, ""),
        ("ce", "Centroid Error (grid units)", -1, "AGRA lower (figure)"),
    ]
    for kind, (agra, wam) in PAPER_MSR.items():
        rows.append((f"msr_{kind}", f"Matched Sensitivity Ratio, {kind.capitalize()}", +1, f"{agra:.2f} vs {wam:.2f}"))
    rows += [(f"cka_{s}", f"layer-8 CKA to stage 1, step {s}", +1, "AGRA holds layer 8") for s in p.cka_points]
    rows += [(f"success_{s}", f"closed-loop success, {s}", +1, "AGRA higher") for s in SPLITS]
    rows += [("text_object", "text attention of the object's words in its mask (layer 8)", 0, "")]
    return rows


def _load(root: str, name: str) -> dict:
    path = os.path.join(root, f"{name}.json")
    if not os.path.exists(path):
        raise FileNotFoundError(f"{path}: piece missing (rerun python -m agra_jax.demo.table1 on this DIR)")
    with open(path) as fh:
        return json.load(fh)


def run_values(root: str, run: str, p) -> dict[str, float]:
    """The measures of one joint run from its pieces."""
    att = _load(root, f"{run}/attention")["summary"]
    out = {
        "aim": att["in_mask_ratio"]["mean_over_blocks"],
        "aim_chance": att["chance_ratio"]["mean_over_blocks"],
        "ce": att["centroid_error"]["mean_over_blocks"],
    }
    msr = _load(root, f"{run}/intervene")["matched_sensitivity_ratio"]
    out.update({f"msr_{k}": msr[k]["R"] for k in PAPER_MSR})
    layer = None
    for s in p.cka_points:
        cka = _load(root, f"{run}/cka_{s}")
        out[f"cka_{s}"], layer = cka["cka_all_tokens"], cka["layer"]
    loop = _load(root, f"{run}/closed_loop")["splits"]
    out.update({f"success_{s}": loop[s]["success"] for s in loop})
    text = _load(root, f"{run}/text_attention")["summary"]["in_instructed_object_mask"]
    out["text_object"] = text["instructed_object_words"][layer]
    return out


def stats(values: list[float]) -> dict:
    """``{"values", "mean", "se", "n"}``; ``se`` = sample std / sqrt(n)."""
    v = np.asarray(values, np.float64)
    se = float(v.std(ddof=1) / math.sqrt(len(v))) if len(v) > 1 else float("nan")
    return {"values": [float(x) for x in v], "mean": float(v.mean()), "se": se, "n": len(v)}


def verdict(agra: dict, wam: dict, direction: int) -> str:
    if direction == 0:
        return ""
    d = direction * (agra["mean"] - wam["mean"])
    se = math.hypot(agra["se"], wam["se"])
    if not math.isfinite(se):
        return "one seed: no standard error"
    if se == 0:
        return "no difference" if d == 0 else ("paper's direction" if d > 0 else "opposite direction")
    z = d / se
    if z >= 2:
        return "paper's direction"
    if z > 0:
        return "paper's direction, within noise"
    return "opposite, within noise" if z > -2 else "opposite direction"


def finished_seeds(root: str, p) -> list[int]:
    """The training seeds whose runs are finished (closed loop measured, their last piece) in every arm."""

    def finished(arm: str, seed: int) -> bool:
        return os.path.exists(os.path.join(root, f"{arm}_s{seed}", "closed_loop.json"))

    return [seed for seed in p.seeds if all(finished(arm, seed) for arm in ARMS)]


def summarize(root: str, p, seeds: list[int] | None = None) -> dict:
    """The summary over ``seeds`` (default: all of the protocol's; fewer for an interrupted protocol's table)."""
    seeds = list(p.seeds) if seeds is None else list(seeds)
    if not seeds:
        raise ValueError(f"{root}: no training seed is finished in every arm yet")
    arms = {arm: [run_values(root, f"{arm}_s{seed}", p) for seed in seeds] for arm in ARMS}
    table = {arm: {k: stats([r[k] for r in runs]) for k in runs[0]} for arm, runs in arms.items()}
    s1 = _load(root, "stage1/text_attention")["summary"]["in_instructed_object_mask"]
    layer = _load(root, f"agra_l8_s{p.seeds[0]}/cka_{p.cka_points[0]}")["layer"]
    return {
        "protocol": dataclasses.asdict(p),
        "seeds": seeds,
        "arms": table,
        "verdicts": {k: verdict(table["agra_l8"][k], table["wam"][k], d) for k, _, d, _ in measures(p) if d},
        "stage1_text_object": s1["instructed_object_words"][layer],
        "text_object_chance": s1["chance"],
        "aligned_layer": layer,
    }


def _cell(s: dict) -> str:
    return f"{s['mean']:.3f} ± {s['se']:.3f}" if math.isfinite(s["se"]) else f"{s['mean']:.3f} (one seed)"


def markdown(summary: dict, p) -> str:
    """The ``docs/toyworld_table1.md``-ready table."""
    arms = summary["arms"]
    seeds = summary.get("seeds", list(p.seeds))
    partial = (
        []
        if seeds == list(p.seeds)
        else [
            f"**Partial**: seeds {', '.join(map(str, seeds))} of {', '.join(map(str, p.seeds))} are finished in every "
            "arm; the protocol is still running (rerun the command to continue), and the table is over those seeds.",
            "",
        ]
    )
    lines = partial + [
        f"Toy world, protocol `{p.name}` (`python -m agra_jax.demo.table1`): {len(p.seeds)} training seeds per arm "
        f"({', '.join(map(str, p.seeds))}), {p.steps} joint steps x batch {p.batch} from one {p.stage1_steps}-step "
        f"stage-1 checkpoint; diagnostics on {p.diag_samples} windows of {p.diag_episodes} held-out scenes (data seed "
        f"{p.diag_seed}), closed loop {p.eval_episodes} episodes per split (eval seed {p.eval_seed}). "
        f"Mean ± s.e. over seeds; the paper's video DiT layer 8 is layer {summary['aligned_layer']} here.",
        "",
        "| measure | AGRA (`agra_l8`) | WAM | freeze backbone | paper (AGRA vs WAM) | AGRA vs WAM here |",
        "|---|---|---|---|---|---|",
    ]
    for key, label, _, paper in measures(p):
        cells = [_cell(arms[a][key]) for a in ("agra_l8", "wam", "freeze_backbone")]
        lines.append(f"| {label} | {' | '.join(cells)} | {paper} | {summary['verdicts'].get(key, '')} |")
    lines += [
        "",
        f"Stage 1's text attention of the object's words in the object's mask at layer {summary['aligned_layer']}: "
        f"{summary['stage1_text_object']:.3f} (chance {summary['text_object_chance']:.3f}).",
        "",
    ]
    counts = {}
    for key, v in summary["verdicts"].items():
        counts.setdefault(v, []).append(key)
    listed = "; ".join(f"{v}: {', '.join(keys)}" for v, keys in sorted(counts.items()))
    lines.append(f"Verdicts (rule in `agra_jax/demo/table1_report.py`): {listed}.")
    return "\n".join(lines) + "\n"
