"""agra_jax vs the PyTorch reference: one training step of the same model on the same inputs.

Both sides start from the same weights (JAX init -> ``agra_jax.convert.policy_keymap`` -> the torch
reference's state dict, loaded strictly) and train on one fixed batch of **precomputed model inputs**
(normalised latents, text embeddings, AGRA targets, state, actions and masks: what
``agra_jax.models.wam.compute_loss`` consumes; the frozen VAE / target encoder are not run). What is
timed, per side, is one full optimiser step:

* JAX: the project's jitted ``make_train_step`` (noise draws, both video passes as one batched
  call, bridge, action DiT, AGRA, loss, backward, global-norm clip, per-group AdamW, non-finite
  guard, grad-norm metrics), the state donated as the training loop does it (not on CPU:
  ``training.loop.donates_state``), ``jax.block_until_ready`` on the new state.
* PyTorch: noise draws (``torch.randn`` / Beta, same distributions), ``compute_loss`` of
  ``agra_jax.torch_ref.WorldActionModel`` (diffusers ``CosmosTransformer3DModel`` + torch head),
  ``backward``, ``clip_grad_norm_`` and ``torch.optim.AdamW`` with the same two parameter groups,
  learning rates, betas, eps and weight decays; eager CPU, synchronous.

Both run in fp32. The steps are interleaved (one JAX step, one torch step, ...) after warm-up so
that load from other processes hits both alike; the median of each is reported. Before timing, the
torch loss on the noise of the first JAX step is compared with that step's loss (``loss_rel_err``):
the two sides compute the same thing.
"""

from __future__ import annotations

import time
import types
from typing import Any

import jax
import numpy as np

from agra_jax.bench.common import summarize
from agra_jax.config.typed import wam_config_from
from agra_jax.convert.policy_keymap import params_to_torch
from agra_jax.models import vae as vae_lib
from agra_jax.models.wam import compute_loss, draw_noise, init_wam
from agra_jax.models.wam_config import WAMConfig
from agra_jax.training.loop import donates_state
from agra_jax.training.optim import group_of, make_optimizer, param_labels, trainable_groups
from agra_jax.training.step import init_train_state, make_train_step


def small_wam_config(config) -> tuple[WAMConfig, tuple[int, int, int], int]:
    """``(WAMConfig in fp32 with XLA attention, latent grid (T, h, w), text length)`` of a training config.

    The remat policies stay the config's: they are a speed choice of the JAX side (the demo's ``save_attn``
    is faster on CPU than keeping every residual), the torch reference keeps its activations."""
    cfg = wam_config_from(config)
    cfg = cfg.replace(
        video=cfg.video.replace(dtype="float32", attention_impl="xla"),
        action=cfg.action.replace(dtype="float32", attention_impl="xla"),
        bridge=cfg.bridge.replace(dtype="float32", attention_impl="xla"),
    )
    vae_cfg = vae_lib.vae_config(config.vae.preset)
    h, w = config.data.image_size
    grid = tuple(vae_cfg.latent_shape((1, config.data.num_frames, h, w, 3))[1:4])
    return cfg, grid, int(config.text.max_tokens)


def model_batch(cfg: WAMConfig, batch: int, grid: tuple[int, int, int], text_len: int, seed: int = 0) -> dict:
    """Random precomputed ``compute_loss`` inputs (numpy): every embodiment uses all padded dims but the last."""
    g = np.random.default_rng(seed)
    v, a = cfg.video, cfg.action
    t, h, w = grid
    text_w = v.text_in_dim if v.use_crossattn_projection else v.text_dim
    ds, da = max(a.max_state_dim - 1, 1), max(a.max_action_dim - 1, 1)
    out = {
        "latents": g.standard_normal((batch, t, h, w, v.latent_channels)).astype(np.float32),
        "text": g.standard_normal((batch, text_len, text_w)).astype(np.float32),
        "state": g.standard_normal((batch, ds)).astype(np.float32),
        "state_mask": np.ones((batch, ds), np.float32),
        "actions": g.uniform(-1, 1, (batch, a.action_horizon, da)).astype(np.float32),
        "action_mask": np.ones((batch, a.action_horizon, da), np.float32),
        "embodiment_id": (np.arange(batch) % a.num_embodiments).astype(np.int32),
    }
    if cfg.agra:
        _, ph, pw = v.patch_size
        out["agra_target"] = g.standard_normal((batch, t, h // ph, w // pw, cfg.target_dim)).astype(np.float32)
    return out


def _install_resize_shim() -> None:
    """diffusers' Cosmos resizes the padding mask with torchvision, which does not import beside the CPU
    torch here; for tensors that call is ``F.interpolate(mode="nearest")``."""
    import torch  # optional: the PyTorch reference
    from diffusers.models.transformers import transformer_cosmos  # optional: the PyTorch reference

    if getattr(transformer_cosmos, "transforms", None) is not None:
        return

    def resize(tensor, size, interpolation=None):
        return torch.nn.functional.interpolate(tensor, size=list(size), mode="nearest")

    transformer_cosmos.transforms = types.SimpleNamespace(
        functional=types.SimpleNamespace(resize=resize), InterpolationMode=types.SimpleNamespace(NEAREST="nearest")
    )


def jax_trainer(cfg: WAMConfig, params: dict, config) -> tuple[Any, Any]:
    """``(state, step)``: the project's train step on precomputed inputs (``frozen`` is empty)."""
    labels = param_labels(params, config.train.stage, cfg.freeze_backbone)
    tx, schedules = make_optimizer(config.optim, config.train.num_steps, labels)

    def loss_fn(p, frozen, batch, rng):
        return compute_loss(cfg, p, batch, rng)

    donate = (0,) if donates_state() else ()  # as the training loop
    step = jax.jit(make_train_step(loss_fn, tx, labels, schedules), donate_argnums=donate)
    state = jax.jit(lambda p, k: init_train_state(p, tx, k, False))(params, jax.random.PRNGKey(config.train.seed))
    return state, step


def _torch_noise(cfg: WAMConfig, batch: dict, gen) -> dict:
    import torch  # optional: the PyTorch reference

    x0 = batch["latents"]
    b, k = x0.shape[0], batch["actions"].shape[1]
    na = b * cfg.action_noise_repeats  # action draws per step (see wam.draw_noise)
    u = torch.sigmoid(torch.randn(b, generator=gen))
    n = cfg.num_train_timesteps
    s = 1.0 - torch.clamp(torch.floor(n * u), 0, n - 1) / n
    beta = torch.distributions.Beta(torch.tensor(cfg.action_beta[0]), torch.tensor(cfg.action_beta[1]))
    return {
        "video_sigma": cfg.video_shift * s / (1.0 + (cfg.video_shift - 1.0) * s),
        "video_eps": torch.randn(x0.shape, generator=gen),
        "cond_eps": torch.randn(x0.shape, generator=gen),
        "text_keep": torch.bernoulli(torch.full((b,), 1.0 - cfg.text_dropout), generator=gen),
        "action_tau": 1.0 - cfg.action_noise_s * (1.0 - beta.sample((na,))),
        "action_eps": torch.randn((na, k, cfg.action.max_action_dim), generator=gen),
    }


def torch_trainer(cfg: WAMConfig, params: dict, config):
    """``(model, step)``: the torch reference with ``params`` loaded strictly and its AdamW step."""
    import torch  # optional: the PyTorch reference

    from agra_jax.torch_ref import WorldActionModel  # needs torch

    _install_resize_shim()
    model = WorldActionModel(cfg)
    state = {k: torch.from_numpy(np.array(v)) for k, v in params_to_torch(jax.device_get(params), cfg).items()}
    model.load_state_dict(state, strict=True)
    active = trainable_groups(config.train.stage, cfg.freeze_backbone)
    o = config.optim
    groups: dict[str, list] = {"video": [], "action": []}
    for name, p in model.named_parameters():
        group = group_of(name.split(".")[0])
        p.requires_grad_(active[group])
        if active[group]:
            groups[group].append(p)
    lr = {"video": o.video_lr, "action": o.action_lr}
    wd = {"video": o.weight_decay_video, "action": o.weight_decay_action}
    opt = torch.optim.AdamW(
        [{"params": ps, "lr": lr[g], "weight_decay": wd[g]} for g, ps in groups.items() if ps],
        betas=(o.b1, o.b2),
        eps=o.eps,
    )
    trainable = [p for ps in groups.values() for p in ps]
    gen = torch.Generator().manual_seed(config.train.seed)

    def step(batch: dict) -> float:
        opt.zero_grad(set_to_none=True)
        loss, _ = model.compute_loss(batch, _torch_noise(cfg, batch, gen))
        loss.backward()
        torch.nn.utils.clip_grad_norm_(trainable, o.clip_norm)
        opt.step()
        return float(loss.detach())

    return model, step


def _torch_batch(batch: dict) -> dict:
    import torch  # optional: the PyTorch reference

    out = {k: torch.from_numpy(np.array(v)) for k, v in batch.items()}
    out["embodiment_id"] = out["embodiment_id"].long()
    return out


def compare_torch(
    config,
    *,
    batch_size: int | None = None,
    warmup: int = 2,
    iters: int = 10,
    seed: int = 0,
    compile_options: dict | None = None,
    torch_threads: int | None = None,
) -> dict:
    """Time one train step of agra_jax and of the PyTorch reference on ``config``'s model (fp32).

    Returns ``{"jax": timing, "torch": timing, "speedup_vs_torch", "loss_rel_err", "batch_size",
    "grid", "text_len", "num_params", "torch_threads", "compile_s"}`` (timings as
    :func:`~agra_jax.bench.common.summarize`). ``compile_options`` go to XLA (tests pass fast ones);
    ``torch_threads``: ``torch.set_num_threads``
    (default: torch's own choice). The first step of each side is untimed (``first_s``), then
    ``warmup - 1`` more.
    """
    import torch  # optional: the PyTorch reference

    cfg, grid, text_len = small_wam_config(config)
    b = batch_size or int(config.train.batch_size)
    _, params = init_wam(cfg, jax.random.PRNGKey(seed))
    batch = model_batch(cfg, b, grid, text_len, seed)
    tb = _torch_batch(batch)

    if torch_threads:
        torch.set_num_threads(torch_threads)
    model, torch_step = torch_trainer(cfg, params, config)
    num_params = sum(int(np.prod(x.shape)) for x in jax.tree_util.tree_leaves(params))
    state, jax_step = jax_trainer(cfg, params, config)
    # The first JAX step draws its noise from fold_in(rng, 0): the torch loss on the same draw and the
    # same (initial) weights must match the loss that step reports.
    noise = draw_noise(cfg, jax.random.fold_in(state.rng, 0), batch)
    noise = {k: torch.from_numpy(np.array(v)) for k, v in noise.items()}
    with torch.no_grad():
        ref = float(model.compute_loss(tb, noise)[0])
    device_batch = jax.device_put(batch)
    t0 = time.perf_counter()
    jax_step = jax_step.lower(state, {}, device_batch).compile(compile_options)
    compile_s = time.perf_counter() - t0
    holder = {"state": state, "loss": None}

    def run_jax() -> None:
        holder["state"], metrics = jax_step(holder["state"], {}, device_batch)
        jax.block_until_ready((holder["state"], metrics))
        if holder["loss"] is None:
            holder["loss"] = float(metrics["loss"])

    def timed(fn) -> float:
        t0 = time.perf_counter()
        fn()
        return time.perf_counter() - t0

    first_jax = timed(run_jax)
    first_torch = timed(lambda: torch_step(tb))
    ours = holder["loss"]
    for _ in range(max(warmup - 1, 0)):
        run_jax()
        torch_step(tb)
    jax_times, torch_times = [], []
    for _ in range(iters):
        jax_times.append(timed(run_jax))
        torch_times.append(timed(lambda: torch_step(tb)))
    j, t = summarize(jax_times, first_jax), summarize(torch_times, first_torch)
    return {
        "jax": j,
        "torch": t,
        "speedup_vs_torch": t["median_s"] / j["median_s"],
        "loss_rel_err": abs(ours - ref) / max(abs(ref), 1e-30),
        "batch_size": b,
        "grid": grid,
        "text_len": text_len,
        "num_params": num_params,
        "torch_threads": torch.get_num_threads(),
        "backend": jax.default_backend(),
        "compile_s": compile_s,
    }


def format_compare(r: dict) -> str:
    j, t = r["jax"], r["torch"]
    lines = [
        f"model: {r['num_params'] / 1e6:.3f} M params, batch {r['batch_size']}, latent grid {r['grid']}, "
        f"text {r['text_len']} tokens, fp32; jax backend {r['backend']}, torch threads {r['torch_threads']}",
        f"timed: one optimiser step on precomputed inputs (loss+backward+clip+AdamW), median of {len(j['times'])}",
        f"loss of the first step vs torch on the same noise: rel err {r['loss_rel_err']:.2e}",
        f"agra_jax step: {j['median_s'] * 1e3:.1f} ms (min {j['min_s'] * 1e3:.1f}, first "
        f"{j['first_s']:.2f} s; compile {r['compile_s']:.1f} s)",
        f"pytorch  step: {t['median_s'] * 1e3:.1f} ms (min {t['min_s'] * 1e3:.1f})",
        f"speedup_vs_torch: {r['speedup_vs_torch']:.2f}",
    ]
    return "\n".join(lines)
