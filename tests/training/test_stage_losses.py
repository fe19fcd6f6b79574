"""Which loss terms each training stage forms, per variant (traced with ``jax.eval_shape``, nothing compiled), and
the paper's stage 1: ``video_only`` trains L_vid alone for every variant (no AGRA, no projector) unless
``train.video_only_agra``, and its checkpoint seeds any variant's joint stage."""

from __future__ import annotations

import dataclasses

import jax
import numpy as np
import pytest

from agra_jax.config.errors import ConfigError
from agra_jax.training import mesh as mesh_lib
from tests.helpers import build_demo_task, demo_config, filled_like

CASES = [  # (stage, variant, train.video_only_agra) -> loss terms besides "loss"
    ("video_only", "agra_l8", False, {"loss_video"}),
    ("video_only", "agra_l4_8_12", False, {"loss_video"}),
    ("video_only", "wam", False, {"loss_video"}),
    ("video_only", "agra_l8", True, {"loss_video", "loss_agra"}),
    ("joint", "agra_l8", False, {"loss_video", "loss_action", "loss_agra"}),
    ("joint", "wam", False, {"loss_video", "loss_action"}),
    ("joint", "freeze_backbone", False, {"loss_action"}),
    ("head_finetune", "agra_l8", False, {"loss_action"}),
]


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    return str(tmp_path_factory.mktemp("stages"))


def _task(workdir, stage, name, agra=False):
    cfg = demo_config(stage=stage)
    cfg.model.variant = name
    cfg.train.video_only_agra = agra
    return build_demo_task(cfg, workdir)


def _abstract(tree):
    return jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(np.shape(x), x.dtype), mesh_lib.unbox(tree))


@pytest.mark.parametrize("stage,name,agra,terms", CASES, ids=[f"{c[0]}-{c[1]}{'-agra' * c[2]}" for c in CASES])
def test_loss_terms_per_stage_and_variant(workdir, stage, name, agra, terms):
    task = _task(workdir, stage, name, agra)
    params = jax.eval_shape(task.init_params, jax.random.PRNGKey(0))
    batch = next(task.data_iterator(3, 0, 1))  # 3: not the 2 passes (an unpacked [2, ...] array would pass)
    frozen = _abstract(task.init_frozen())
    _, metrics = jax.eval_shape(task.loss_fn, _abstract(params), frozen, batch, jax.random.PRNGKey(1))
    assert set(metrics) == terms | {"loss"}
    has_agra = "loss_agra" in terms or stage != "video_only" and task.cfg.agra
    assert ("agra_projector" in params) == has_agra  # stage 1 without the switch: no projector at all
    assert (task.target is not None) == ("loss_agra" in terms)  # no target encoder where AGRA is off
    if stage == "video_only" and not agra:
        assert task.loss_cfg.pass_taps() == {"video": ()}  # one pass, nothing tapped


def test_video_only_agra_switch_errors_name_the_field(workdir):
    with pytest.raises(ConfigError, match="train.video_only_agra"):
        _task(workdir, "joint", "agra_l8", agra=True)  # the switch belongs to stage 1
    with pytest.raises(ConfigError, match="train.video_only_agra"):
        _task(workdir, "video_only", "wam", agra=True)  # nothing to switch on


@dataclasses.dataclass
class _State:
    params: dict
    ema_params: dict | None = None

    def replace(self, **kw):
        return dataclasses.replace(self, **kw)


@pytest.mark.parametrize("name,shared", [("wam", None), ("agra_l8", False)])  # per-tap: unlike stage 1's bridge
def test_one_stage1_checkpoint_seeds_every_variant(workdir, monkeypatch, name, shared):
    """A ``video_only`` checkpoint passes on its video DiT only: the joint run's bridge and action DiT (any layout,
    per-tap included) and AGRA projector keep this run's own seeded init."""
    from agra_jax.training import frozen
    from agra_jax.training.frozen import load_initial_params

    stage1 = _task(workdir, "video_only", "wam")
    s1 = filled_like(mesh_lib.unbox(jax.eval_shape(stage1.init_params, jax.random.PRNGKey(5))), 0.25)
    assert set(s1) == {"video_dit", "bridge", "action_dit"}
    saved = stage1.config.to_dict()
    monkeypatch.setattr(frozen, "restore_params", lambda path: (s1, saved, {}))

    cfg = demo_config(stage="joint")
    cfg.model.variant = name
    cfg.model.bridge_shared = shared
    cfg.init.checkpoint = "stage1/600"
    task = build_demo_task(cfg, workdir)
    # this run's own init (any values other than the checkpoint's: only where each group comes from matters)
    shapes = mesh_lib.unbox(jax.eval_shape(task.init_params, jax.random.PRNGKey(0)))
    params = {group: filled_like(tree, 0.5 + i) for i, (group, tree) in enumerate(shapes.items())}
    loaded = load_initial_params(task, _State(params)).params
    assert all(np.all(np.asarray(x) == 0.25) for x in jax.tree_util.tree_leaves(loaded["video_dit"]))
    for group in set(params) - {"video_dit"}:
        leaves = zip(jax.tree_util.tree_leaves(loaded[group]), jax.tree_util.tree_leaves(params[group]), strict=True)
        for new, own in leaves:
            np.testing.assert_array_equal(new, own)
