"""Analytic per-device memory budget of a config's train step, term by term.

``memory_budget(task, config, abstract_state, frozen, per_device_batch=, n_devices=, attention=)`` counts what the
step must hold: the state (fp32 master parameters, Adam moments) and the frozen variables exactly, from
their per-device shard shapes; the gradients (fp32, sharded like the parameters); the residuals the
backward pass reads, per ``model.video_remat`` / ``model.head_remat`` policy, from the layer shapes; and the
largest transients (one layer's attention working set, the VAE's full-resolution activations, the target
encoder's attention, the gathered text rows), which are live one at a time. ``attention="cudnn"`` (GPU) and
``"splash"`` (TPU) count flash attention (no ``N x N`` matrix), ``"xla"`` the materialised ``[B, H, N, N]``
logits and probabilities.

Counts are per sample unless they say otherwise; ``B`` = per-device batch, ``P`` = video passes per sample
(2 in ``joint``: the flow-matching pass and the sigma = 1 pass), ``N`` = video tokens, ``D`` the DiT width,
``L`` the video layers. The residual counts are lower bounds of what XLA keeps: XLA:CPU also stores fp32
copies of bf16 values it computes in fp32 (there is no bf16 arithmetic on CPU), which a GPU does not.
"""

from __future__ import annotations

from typing import Any

import jax
import numpy as np

from agra_jax.training.aot import abstract_batch
from agra_jax.training.optim import group_of

GB = 1e9


def tree_bytes(tree) -> float:
    """Per-device bytes of a tree of sharded ``ShapeDtypeStruct`` / arrays (shard shape x itemsize)."""
    total = 0.0
    for leaf in jax.tree_util.tree_leaves(tree):
        sharding = getattr(leaf, "sharding", None)
        shape = sharding.shard_shape(leaf.shape) if sharding is not None else leaf.shape
        total += float(np.prod(shape)) * np.dtype(leaf.dtype).itemsize
    return total


def replicated_leaves(tree, n_devices: int, top: int = 5) -> tuple[float, list[tuple[str, tuple, float]]]:
    """Bytes per device of leaves that no mesh axis splits (``n_devices > 1``), and the largest of them."""
    if n_devices <= 1:
        return 0.0, []
    rows = []
    for path, leaf in jax.tree_util.tree_leaves_with_path(tree):
        sharding = getattr(leaf, "sharding", None)
        if sharding is None or tuple(sharding.shard_shape(leaf.shape)) == tuple(leaf.shape):
            nbytes = float(np.prod(leaf.shape)) * np.dtype(leaf.dtype).itemsize
            rows.append((jax.tree_util.keystr(path), tuple(leaf.shape), nbytes))
    rows.sort(key=lambda r: -r[2])
    return sum(r[2] for r in rows), rows[:top]


def _itemsize(dtype: str) -> int:
    return np.dtype(dtype).itemsize


def video_residuals_per_layer(policy: str, n: int, d: int, mlp: int, text_len: int, heads: int, a: int, attention: str):
    """Bytes one video-DiT layer keeps for the backward pass, per sample and pass, under ``policy``."""
    carry = n * d * a  # the scan keeps every layer's input (the carry) whatever the policy
    if policy == "full":
        return carry
    if policy == "save_attn":
        return carry + 2 * n * d * a  # self- and cross-attention outputs (``attn_out``)
    dense_outputs = (4 * n * d + 2 * n * d + 2 * text_len * d + n * mlp + n * d) * a  # q k v o, cross q o k v, ff
    probs = heads * n * n * (4 + a) if attention == "xla" else heads * n * 4  # fp32 softmax + cast, or LSE
    if policy == "dots_no_batch":
        return carry + dense_outputs
    if policy == "dots":  # + the batched attention dots (logits fp32, P.V) in XLA attention
        return carry + dense_outputs + (heads * n * n * 4 + n * d * a if attention == "xla" else 0)
    if policy == "none":  # + fp32 norm / modulation / GELU intermediates and the attention probabilities
        return carry + dense_outputs + probs + 6 * n * d * 4 + n * mlp * a
    raise ValueError(f"remat policy {policy!r} unknown")


def bridge_residuals_per_layer(policy: str, n: int, w: int, heads: int, ff: int, a: int, attention: str):
    """Bytes one bridge layer keeps per tapped sequence under the head's remat ``policy``."""
    carry = n * w * a
    if policy == "full":
        return carry
    if policy == "save_attn":
        return carry + n * w * a
    dense_outputs = (4 * n * w + n * ff + n * w) * a
    if policy in ("dots_no_batch", "dots"):
        return carry + dense_outputs + (heads * n * n * 4 if policy == "dots" and attention == "xla" else 0)
    if policy == "none":
        probs = heads * n * n * (4 + a) if attention == "xla" else heads * n * 4
        return carry + dense_outputs + probs + 2 * n * w * 4 + n * ff * a
    raise ValueError(f"remat policy {policy!r} unknown")


def memory_budget(
    task,
    config,
    abstract_state,
    frozen,
    *,
    per_device_batch: int,
    n_devices: int,
    attention: str,
    video_remat: str | None = None,
    head_remat: str | None = None,
) -> dict[str, Any]:
    """``{"rows": [{"term", "gb", "how", "kind"}], "persistent_gb", "transient_gb", "total_gb", ...}``.

    ``abstract_state`` / ``frozen``: sharded abstract trees (``ShapeDtypeStruct`` with a sharding); the remat
    policies default to ``config.model``'s.
    """
    if attention not in ("xla", "cudnn", "splash"):
        raise ValueError(f"attention={attention!r}: 'xla', 'cudnn' or 'splash'")
    cfg, v, br, act = task.cfg, task.cfg.video, task.cfg.bridge, task.cfg.action
    b = int(per_device_batch)
    t, h, w = task.latent_grid
    pt, ph, pw = v.patch_size
    n = (t // pt) * (h // ph) * (w // pw)
    d, layers, heads = v.hidden_size, v.num_layers, v.num_heads
    mlp = int(d * v.mlp_ratio)
    text_len, text_w = int(config.text.max_tokens), int(config.text.dim)
    a = _itemsize(config.model.video_dtype)
    ah = _itemsize(config.model.head_dtype)
    taps = task.loss_cfg.pass_taps()
    passes = len(taps)
    rows: list[dict[str, Any]] = []

    def add(term: str, nbytes: float, how: str, kind: str = "persistent") -> None:
        rows.append({"term": term, "gb": nbytes / GB, "how": how, "kind": kind})

    params = tree_bytes(abstract_state.params)
    add("parameters (fp32 master)", params, "per-device shards of state.params")
    add("optimizer state", tree_bytes(abstract_state.opt_state), "per-device shards of state.opt_state (Adam mu, nu)")
    trained = {k: val for k, val in abstract_state.params.items() if task.groups[group_of(k)]}
    add("gradients (fp32)", tree_bytes(trained), "sharded like the trained parameters")
    for key in sorted(frozen):
        add(f"frozen {key}", tree_bytes(frozen[key]), f"per-device shards of frozen[{key!r}]")
    batch = sum(float(np.prod(x.shape)) * np.dtype(x.dtype).itemsize for x in abstract_batch(task, b).values())
    add("batch", batch, f"uint8 video etc., {b} samples per device")

    video_policy = video_remat or config.model.video_remat
    head_policy = head_remat or config.model.head_remat
    # a frozen video DiT (head_finetune, freeze_backbone) runs forward only: no residuals, no cotangents
    video_trained = bool(task.groups["video"])
    per_layer = video_residuals_per_layer(video_policy, n, d, mlp, text_len, heads, a, attention)
    add(
        f"video DiT residuals ({video_policy})",
        b * passes * layers * per_layer if video_trained else 0.0,
        f"{b} x {passes} passes x {layers} layers x {per_layer / 1e6:.1f} MB (N={n}, D={d})"
        if video_trained
        else "none: the video DiT is not trained in this stage",
    )
    n_taps = len(set().union(*taps.values())) if taps else 0
    sides = 2 if video_trained else 1
    add(
        "tap buffer + cotangent" if video_trained else "tap buffer",
        sides * (n_taps + 1) * b * passes * n * d * a,
        f"({n_taps} taps + 1) x {b} x {passes} passes x N x D" + (", forward and backward" if video_trained else ""),
    )
    text_rows = b * passes * text_len * text_w
    add(
        "text rows (saved for the projection's gradient)",
        text_rows * a if video_trained else 0.0,
        f"{b} x {passes} x {text_len} x {text_w}",
    )
    if task.loss_cfg.lambda_action > 0:
        sources = len(cfg.bridge_sources)
        per = bridge_residuals_per_layer(head_policy, n, br.width, br.num_heads, br.width * br.ff_mult, ah, attention)
        add(
            f"bridge residuals ({head_policy})",
            b * sources * br.num_layers * per,
            f"{b} x {sources} taps x {br.num_layers} layers x {per / 1e6:.1f} MB",
        )
        repeats = cfg.action_noise_repeats
        kv = act.num_blocks * n * act.hidden_size * 2 * ah
        add("action-DiT guidance K/V", b * repeats * kv, f"{b} x {repeats} repeats x {act.num_blocks} blocks x N x 2")

    # transients: live one at a time, the largest one counts
    rows_attn = b * passes
    if attention == "xla":
        add(
            "video attention working set (one layer)",
            rows_attn * heads * n * n * (4 + a + 4),
            f"{rows_attn} x {heads} heads x N^2 x (fp32 logits + probs + fp32 gradient)",
            "transient",
        )
        if task.loss_cfg.lambda_action > 0:
            seqs = b * len(cfg.bridge_sources)
            add(
                "bridge attention working set (one layer)",
                seqs * br.num_heads * n * n * (4 + ah + 4),
                f"{seqs} sequences x {br.num_heads} heads x N^2",
                "transient",
            )
    vae = task.vae_cfg
    frames = int(config.data.num_frames)
    if "video" not in taps:  # only the condition frames are encoded (``WAMTask.model_inputs``)
        c = task.loss_cfg.num_condition_frames
        frames = vae.video_shape((1, c, 1, 1, vae.z_dim))[1]
    px_h, px_w = config.data.image_size
    # the norms' fp32 copies of the first stage's activations: four live in libtpu's buffer assignment
    vae_bytes = 4 * b * frames * px_h * px_w * vae.base_dim * 4
    add(
        "VAE encoder activations",
        vae_bytes,
        f"~4 fp32 norm copies x {b} x {frames} x {px_h}x{px_w} x {vae.base_dim} ch",
        "transient",
    )
    enc = task.target.encoder if task.target is not None else None
    if enc is not None:
        images = b * t
        tokens = (enc.image_size[0] // enc.patch_size) * (enc.image_size[1] // enc.patch_size) + 1 + enc.num_registers
        ea = _itemsize(enc.dtype)
        enc_attn = attention if attention != "xla" and enc.attention_impl in (attention, "auto") else "xla"
        attn = images * enc.num_heads * tokens * tokens * (4 + ea) if enc_attn == "xla" else 0
        add(
            f"target encoder ({enc.family}, {enc_attn} attention), one layer",
            attn + images * tokens * (enc.mlp_dim + 4 * enc.hidden_size) * ea,
            f"{images} images x {tokens} tokens: {enc.num_heads} heads x tokens^2 + MLP",
            "transient",
        )
    add(
        "text rows (gather + fp32 copy)",
        text_rows * 4 + b * text_len * text_w * 2,
        "fp32 [B*P, L, D_text]",
        "transient",
    )

    persistent = sum(r["gb"] for r in rows if r["kind"] == "persistent")
    transient = max((r["gb"] for r in rows if r["kind"] == "transient"), default=0.0)
    replicated_gb, largest = replicated_leaves(abstract_state.params, n_devices)
    return {
        "rows": rows,
        "persistent_gb": persistent,
        "transient_gb": transient,
        "total_gb": persistent + transient,
        "per_device_batch": b,
        "video_remat": video_policy,
        "head_remat": head_policy,
        "attention": attention,
        "replicated_params_gb": replicated_gb / GB,
        "replicated_params_top": [{"path": p, "shape": s, "gb": x / GB} for p, s, x in largest],
    }


def format_budget(budget: dict[str, Any], compiled_gb: float | None = None) -> str:
    lines = [f"| term (per device, batch {budget['per_device_batch']}) | GB | kind | how |", "|---|---|---|---|"]
    for r in budget["rows"]:
        lines.append(f"| {r['term']} | {r['gb']:.2f} | {r['kind']} | {r['how']} |")
    lines.append(
        f"| **analytic total** (persistent + largest transient) | **{budget['total_gb']:.1f}** | | "
        f"{budget['attention']} attention |"
    )
    if compiled_gb is not None:
        lines.append(f"| **compiler's peak** | **{compiled_gb:.1f}** | | memory_analysis |")
    if budget["replicated_params_gb"] > 0.01:
        top = ", ".join(f"{r['path']} {list(r['shape'])}" for r in budget["replicated_params_top"][:3])
        lines.append(
            f"replicated (unsharded) parameters: {budget['replicated_params_gb']:.2f} GB per device, e.g. {top}"
        )
    return "\n".join(lines)
