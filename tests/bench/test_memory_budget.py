"""The analytic memory budget (exact state terms, residuals that scale with the batch and order by remat policy),
the planner that picks the remat policy and batch of the GPU check, the largest buffers read from XLA's buffer
assignment, and the sharding fix the budget found: the bridge keeps the batch axis sharded."""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.sharding import NamedSharding, PartitionSpec

from agra_jax.bench.budget import memory_budget, tree_bytes
from agra_jax.bench.check import POLICIES, plan_train
from agra_jax.bench.hlo_buffers import compile_explained
from agra_jax.bench.synthetic import SMOKE_OVERRIDES
from agra_jax.bench.train import StepSetup
from agra_jax.compile_cache import FAST_COMPILE
from agra_jax.config.loader import load_config


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    cfg = load_config("configs/real.py", (*SMOKE_OVERRIDES, "--config.mesh.data=1"))
    return StepSetup(cfg, str(tmp_path_factory.mktemp("budget")))


def _budget(setup, b, video="save_attn", head="save_attn", attention="xla"):
    return memory_budget(
        setup.task,
        setup.config,
        setup.abstract_state,
        setup.frozen,
        per_device_batch=b,
        n_devices=1,
        attention=attention,
        video_remat=video,
        head_remat=head,
    )


def _row(budget, prefix: str) -> float:
    (gb,) = [r["gb"] for r in budget["rows"] if r["term"].startswith(prefix)]
    return gb


def test_budget_terms(setup):
    rows = {r["term"]: r for r in _budget(setup, 2)["rows"]}
    n_params = sum(int(np.prod(x.shape)) for x in jax.tree_util.tree_leaves(setup.abstract_state.params))
    assert rows["parameters (fp32 master)"]["gb"] == pytest.approx(4 * n_params / 1e9)
    assert rows["optimizer state"]["gb"] == pytest.approx(tree_bytes(setup.abstract_state.opt_state) / 1e9)
    assert rows["optimizer state"]["gb"] >= 2 * rows["parameters (fp32 master)"]["gb"]  # Adam mu and nu
    assert rows["gradients (fp32)"]["gb"] == pytest.approx(rows["parameters (fp32 master)"]["gb"])  # joint trains all

    one, two = _budget(setup, 1), _budget(setup, 2)
    per_sample = [r["gb"] for r in two["rows"] if "residuals" in r["term"]]
    assert per_sample == pytest.approx([2 * r["gb"] for r in one["rows"] if "residuals" in r["term"]])
    video = {p: _row(_budget(setup, 2, video=p), "video DiT residuals") for p, _ in POLICIES}
    assert video["full"] < video["save_attn"] < video["dots_no_batch"] < video["none"]
    xla, cudnn = _budget(setup, 2, attention="xla"), _budget(setup, 2, attention="cudnn")
    assert cudnn["total_gb"] <= xla["total_gb"]  # flash attention materialises no N x N matrix
    assert not any("attention working set" in r["term"] for r in cudnn["rows"])
    assert any("attention working set" in r["term"] for r in xla["rows"])


def test_plan_picks_the_fastest_policy_that_reaches_the_minimum_batch(setup):
    need = {p: _budget(setup, 4, video=p, head=h)["total_gb"] for p, h in POLICIES}
    roomy = plan_train(setup, setup.config, need["none"] / 0.85 * 1.01, min_batch=4, max_batch=4, attention="xla")
    assert (roomy[0]["video_remat"], roomy[0]["per_device_batch"]) == ("none", 4)
    tight = plan_train(setup, setup.config, need["full"] / 0.85 * 1.01, min_batch=4, max_batch=4, attention="xla")
    assert tight[0]["video_remat"] == "full" and tight[0]["per_device_batch"] == 4
    order = [p for p, _ in POLICIES]
    fallbacks = [r["video_remat"] for r in tight[1:]]
    assert fallbacks == sorted(fallbacks, key=order.index)  # the fallbacks keep the fastest-first order
    with pytest.raises(RuntimeError, match="no remat policy fits batch 1"):
        plan_train(setup, setup.config, 1e-6, min_batch=1, max_batch=2, attention="xla")


def test_top_buffers_name_the_largest_temporaries():
    def f(x):
        outer = jnp.sin(x[:, None] * x[None, :])  # the one big temporary: f32[1024, 1024]
        return jnp.cos(outer) @ x

    lowered = jax.jit(f).lower(jax.ShapeDtypeStruct((1024,), jnp.float32))
    compiled, info = compile_explained(lowered, FAST_COMPILE, n=3, module="jit_f")
    assert compiled.memory_analysis().temp_size_in_bytes > 0
    top = info["top"][0]
    assert top["shape"] == "f32[1024,1024]" and top["gb"] == pytest.approx(4 * 1024 * 1024 / 1e9)
    assert "jit(f)" in top["op_name"] and info["temp_gb"] >= top["gb"]


def test_a_second_compile_is_served_by_the_cache_with_its_buffers(tmp_path, request):
    """The first compile writes the executable and its buffers; the second is a cache hit (no XLA dump) whose
    buffers are read back from beside the cache; another target (topology) does not share them."""
    from agra_jax.compile_cache import enable_compilation_cache

    def f(x):
        return jnp.cos(jnp.sin(x[:, None] * x[None, :])) @ x

    from jax._src import compilation_cache

    saved = {
        k: getattr(jax.config, k) for k in ("jax_compilation_cache_dir", "jax_persistent_cache_min_compile_time_secs")
    }
    enable_compilation_cache(str(tmp_path / "xla"), min_compile_time_s=0)  # a cold cache of its own
    compilation_cache.reset_cache()
    request.addfinalizer(lambda: ([jax.config.update(k, v) for k, v in saved.items()], compilation_cache.reset_cache()))
    lowered = jax.jit(f).lower(jax.ShapeDtypeStruct((384,), jnp.float32))
    _, first = compile_explained(lowered, FAST_COMPILE, n=2, module="jit_f", target="test-a")
    assert "cached" not in first and first["top"][0]["shape"] == "f32[384,384]"
    assert list((tmp_path / "xla" / "agra_buffers").glob("*.json"))
    _, second = compile_explained(lowered, FAST_COMPILE, n=2, module="jit_f", target="test-a")
    assert second.pop("cached") is True and second == first
    _, other = compile_explained(lowered, FAST_COMPILE, n=2, module="jit_f", target="test-b")
    assert "unavailable" in other  # an executable from the cache, but no buffers recorded for this target


def test_bridge_keeps_the_batch_sharded():
    """Folding the taps into the batch source-major interleaved the batch shards, and XLA replicated the bridge on
    every device (the real config's step, fsdp 8, CPU AOT: 1,850 of its 1,857 GB were temporaries, 280 GB after
    the fix). Per device, the bridge of batch 8 on 8
    devices must cost what batch 1 costs on one."""
    from agra_jax.config.base import DEFAULT_RULES
    from agra_jax.models.bridge import Bridge
    from agra_jax.models.wam_config import wam_config
    from agra_jax.training.mesh import make_mesh

    cfg = wam_config("tiny")
    bridge = Bridge(cfg.bridge.replace(num_layers=1), cfg.action.num_blocks)
    s, n, d = cfg.action.num_blocks, 64, cfg.bridge.width
    params = jax.eval_shape(lambda: nn.meta.unbox(bridge.init(jax.random.PRNGKey(0), jnp.zeros((s, 1, n, d)))))

    def temp_bytes(devices: int, batch: int) -> int:
        mesh = make_mesh((1, devices, 1, 1))
        x = jax.ShapeDtypeStruct(
            (s, batch, n, d), jnp.float32, sharding=NamedSharding(mesh, PartitionSpec(None, "fsdp"))
        )
        with jax.set_mesh(mesh), nn.logical_axis_rules(DEFAULT_RULES):
            lowered = jax.jit(lambda p, h: bridge.apply(p, h)).lower(params, x)
        return lowered.compile(FAST_COMPILE).memory_analysis().temp_size_in_bytes

    assert temp_bytes(8, 8) <= 1.5 * temp_bytes(1, 1)
