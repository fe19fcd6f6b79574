"""``bench memory --topology``: the train step compiled by libtpu for a TPU slice from this CPU host.

The tiny real recipe compiles for ``v5p:2x2x1`` through the README's command in
``tests/e2e/test_readme_commands.py::test_fit_command`` (JSON rows, fits the chip); here: a mesh that does not
fill the chips is refused in one line, libtpu's absence is one line, and the compiled step is the training
loop's own step function.
Without libtpu these skip with the reason, unless ``AGRA_REQUIRE_LIBTPU=1`` (set by ``.ci/run`` on the lane whose
JAX matches libtpu), which turns the skip into a failure.
"""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from agra_jax.bench.topology import INSTALL_HINT, have_libtpu, slice_name
from tests.helpers import REPO


def _need_libtpu():
    if have_libtpu():
        return
    if os.environ.get("AGRA_REQUIRE_LIBTPU") == "1":
        pytest.fail(f"AGRA_REQUIRE_LIBTPU=1 but {INSTALL_HINT}")
    pytest.skip(INSTALL_HINT)


def _bench(*args: str, timeout: float = 900) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "agra_jax.bench", "memory", *args]
    return subprocess.run(cmd, capture_output=True, text=True, cwd=REPO, timeout=timeout)


def test_slice_names():
    assert [slice_name(n) for n in ("v5p:2x2x1", "v5p:2x4x4", "v6e:8x8", "v4:2x4x4")] == [
        "v5p-8",
        "v5p-64",
        "v6e-64",
        "v4-64",
    ]


def test_a_mesh_that_does_not_fill_the_chips_is_refused():
    _need_libtpu()
    proc = _bench("--config=configs/real.py:scale=tiny", "--topology=v5p:2x2x1", "--config.mesh.fsdp=3", timeout=300)
    assert proc.returncode == 2, proc.stderr[-3000:]
    assert "Traceback" not in proc.stderr
    assert "(1, 3, 1, 1)" in proc.stderr and "4 chips of v5p:2x2x1" in proc.stderr
    proc = _bench("--config=configs/real.py:scale=tiny", "--topology=v5p:2x2x1", "--config.train.batch_size=6")
    assert proc.returncode == 2 and "train.batch_size=6" in proc.stderr and "= 4" in proc.stderr


def test_without_libtpu_the_command_says_how_to_get_it(monkeypatch, capsys):
    """libtpu absent: one line naming the extra, exit 2, before anything is built."""
    from agra_jax.bench import __main__ as bench_main

    monkeypatch.setattr(bench_main, "have_libtpu", lambda: False)
    assert bench_main.main(["memory", "--topology=v5p:2x2x1"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and ".[tpu-aot]" in err and "--topology=v5p:2x2x1" in err


def test_the_compiled_step_is_the_training_loops_step(monkeypatch, tmp_path):
    """``bench memory`` / ``--topology`` compile what ``agra_jax.train`` runs: StepSetup's jitted function is the
    one :func:`agra_jax.training.loop.jit_train_step` builds, around ``make_train_step(task.loss_fn, ...)``."""
    from agra_jax.bench import train as bench_train
    from agra_jax.bench.synthetic import SMOKE_OVERRIDES
    from agra_jax.config.loader import load_config
    from agra_jax.training import loop
    from agra_jax.training.task import WAMTask

    made = []
    original = loop.make_train_step

    def spy(loss_fn, *args, **kwargs):
        made.append(loss_fn)
        return original(loss_fn, *args, **kwargs)

    monkeypatch.setattr(loop, "make_train_step", spy)
    config = load_config("configs/real.py", [*SMOKE_OVERRIDES, "--config.mesh.data=1"])
    setup = bench_train.StepSetup(config, str(tmp_path), donate=True)
    assert bench_train.jit_train_step is loop.jit_train_step
    assert len(made) == 1 and made[0].__func__ is type(setup.task).loss_fn
    assert setup.jitted.__wrapped__.__qualname__ == "make_train_step.<locals>.train_step"
    assert type(setup.task).loss_fn is WAMTask.loss_fn  # the synthetic task changes the data, not the loss


def test_action_dit_activations_stay_per_chip_on_a_4_chip_slice():
    """The tiny real recipe's action DiT (loss and gradient, the real sharding rules, fsdp over the 4 chips of
    ``v5p:2x2x1``), compiled by libtpu: no activation of the head spans the global batch; each chip computes its
    own samples (before the fix every op of the head ran on the global batch, issue 32 item 4)."""
    import re

    import flax.linen as nn
    import jax
    import jax.numpy as jnp
    from jax.sharding import NamedSharding, PartitionSpec

    from agra_jax.bench.topology import topology_devices
    from agra_jax.config.loader import load_config
    from agra_jax.config.typed import wam_config_from
    from agra_jax.models.action_dit import ActionDiT
    from agra_jax.training.loop import _rules
    from agra_jax.training.mesh import fit_to_shapes, logical_shardings, make_mesh, unbox

    _need_libtpu()
    config = load_config("configs/real.py:scale=tiny", [])
    cfg = wam_config_from(config).action
    mesh, rules = make_mesh((1, -1, 1, 1), devices=topology_devices("v5p:2x2x1")), _rules(config)
    b, nv, k = 12, 40, cfg.action_horizon  # 3 samples per chip; 12 appears in no width of the tiny head
    dit = ActionDiT(cfg)
    abstract = {
        "guidance": jax.ShapeDtypeStruct((cfg.num_blocks, b, nv, cfg.cross_attention_dim), jnp.float32),
        "state": jax.ShapeDtypeStruct((b, cfg.max_state_dim), jnp.float32),
        "actions": jax.ShapeDtypeStruct((b, k, cfg.max_action_dim), jnp.float32),
        "tau": jax.ShapeDtypeStruct((b,), jnp.float32),
        "embodiment_id": jax.ShapeDtypeStruct((b,), jnp.int32),
    }
    batch_axes = ("data", "fsdp")
    specs = {
        "guidance": PartitionSpec(None, batch_axes),
        **{key: PartitionSpec(batch_axes) for key in ("state", "actions", "tau", "embodiment_id")},
    }
    with jax.set_mesh(mesh), nn.logical_axis_rules(rules):
        boxed = jax.eval_shape(lambda *x: dit.init(jax.random.PRNGKey(0), *x), *abstract.values())
        params_sh = fit_to_shapes(unbox(boxed), logical_shardings(boxed, mesh, rules))  # as the train state
        params = jax.tree_util.tree_map(
            lambda a, s: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=s), unbox(boxed), params_sh
        )
        inputs = {key: jax.ShapeDtypeStruct(v.shape, v.dtype, sharding=NamedSharding(mesh, specs[key]))
                  for key, v in abstract.items()}  # fmt: skip

        def loss(p, x):
            return jnp.mean(dit.apply(p, *(x[key] for key in abstract)) ** 2)  # jax sorts a dict's keys

        text = jax.jit(jax.grad(loss)).lower(params, inputs).compile().as_text()
    shapes = [
        [int(d) for d in s.split(",")]
        for s in re.findall(r'= \(?[a-z0-9]+\[([\d,]+)\][^\n]*op_name="[^"]*ActionDiT(?![^"]*_take)', text)
    ]
    assert shapes, "no instruction of the action DiT found in the compiled program"
    # (each sample's per-embodiment kernel, ``take``, is gathered from the FSDP shards: weights, not activations)
    tokens = (k, k + 1 + cfg.num_future_tokens)  # the action tokens; with the state and future tokens

    def token_activations(rows: int) -> list:  # [rows, T, ...] or the flattened [rows * T, ...]
        return [
            s
            for s in shapes
            if (len(s) >= 3 and s[:2] in ([rows, t] for t in tokens)) or s[0] in (rows * t for t in tokens)
        ]

    assert token_activations(b // 4) and not token_activations(b), token_activations(b)[:10]


def test_libtpu_settings_do_not_leak_into_child_processes():
    """The variables that quiet libtpu's start are gone afterwards: a training run started from this process
    must not see ``TPU_WORKER_HOSTNAMES`` and take itself for a TPU pod (``multihost.initialize``)."""
    from agra_jax.bench.topology import topology_devices

    _need_libtpu()
    before = {k: os.environ.get(k) for k in ("TPU_WORKER_HOSTNAMES", "TPU_ACCELERATOR_TYPE", "TPU_SKIP_MDS_QUERY")}
    assert len(topology_devices("v5p:2x2x1")) == 4
    assert {k: os.environ.get(k) for k in before} == before
