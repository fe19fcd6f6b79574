"""Synthetic inputs for the step benchmarks: a config's task without its datasets.

``synthetic_task(config, workdir)`` builds the config's :class:`~agra_jax.training.task.WAMTask` (every
shape check, the model, the frozen encoders) with the data replaced by random batches of the loader's
keys, shapes and dtypes (:func:`agra_jax.training.aot.abstract_batch`): no dataset is opened, so the train /
memory / infer benchmarks need neither data nor the loader's packages (grain, PyAV, tensorflow). Step time and
memory do not depend on the values. ``text.kind=cache`` becomes ``hashed`` (same table shape), normalisation
identity, and the instruction vocabulary :data:`INSTRUCTIONS`. :func:`zero_arrays` fills an abstract (sharded)
tree with zeros in one small program: the benchmarks' weights and state, without compiling the model's random
initialisation (tens of seconds for the real model on a GPU, most of the CPU smoke run's time).
"""

from __future__ import annotations

import copy

import jax
import jax.numpy as jnp
import numpy as np

from agra_jax.training.aot import abstract_batch
from agra_jax.training.checkpoints import ASSETS_FORMAT
from agra_jax.training.task import WAMTask

INSTRUCTIONS = ("pick up the red cube", "open the top drawer", "push the blue block left", "stack the green cup")
SOURCE = {"name": "synthetic", "format": "lerobot", "path": "synthetic (agra_jax.bench.synthetic: no files)"}

# configs/real.py shrunk to CPU size for ``gpu_check --smoke`` and the tests: the same variant (AGRA on a DINOv2
# target, bf16, two video passes), the tiny presets' widths, 5 frames of 32 x 48.
SMOKE_OVERRIDES = (
    "--config.model.preset=tiny",
    "--config.model.action_horizon=16",
    "--config.model.max_state_dim=8",
    "--config.model.max_action_dim=8",
    "--config.model.num_embodiments=2",
    "--config.data.action_horizon=16",
    "--config.data.num_frames=5",
    "--config.data.image_size=(32, 48)",
    "--config.vae.preset=micro",
    "--config.target.size=tiny",
    "--config.target.image_size=32",
    "--config.text.max_tokens=8",
    "--config.text.dim=48",
    "--config.train.batch_size=2",
    "--config.train.fast_compile=True",
    "--config.mesh.fsdp=1",
)


class SyntheticTask(WAMTask):
    """The WAM task of ``config`` on random batches (see the module docstring)."""

    def _policy_assets(self) -> dict:
        """Identity normalisation for every embodiment, the :data:`INSTRUCTIONS` vocabulary."""
        a = self.cfg.action
        embodiments = [
            {
                "name": SOURCE["name"],
                "embodiment_id": 0,
                "state_dim": a.max_state_dim,
                "action_dim": a.max_action_dim,
                "state_offset": [0.0] * a.max_state_dim,
                "state_scale": [1.0] * a.max_state_dim,
                "state_clip": [1e9] * a.max_state_dim,
                "action_offset": [0.0] * a.max_action_dim,
                "action_scale": [1.0] * a.max_action_dim,
            }
        ]
        return {
            "format": ASSETS_FORMAT,
            "instructions": list(INSTRUCTIONS),
            "image_size": list(self.data_config.image_size),
            "num_frames": self.data_config.num_frames,
            "latent_grid": list(self.latent_grid),
            "embodiments": embodiments,
            "stats": {},
        }

    def data_iterator(self, local_batch: int, process_index: int, process_count: int):
        rng = np.random.default_rng([self.config.train.seed, process_index])
        while True:
            yield random_batch(self, local_batch, rng)


def random_batch(task: WAMTask, batch_size: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """A batch with every key, shape and dtype of ``abstract_batch(task, batch_size)``, valid values."""
    out = {}
    for key, spec in abstract_batch(task, batch_size).items():
        shape, dtype = spec.shape, np.dtype(spec.dtype)
        if key == "video":
            out[key] = rng.integers(0, 256, shape, dtype=np.uint8)
        elif key == "target_classes":
            from agra_jax.data.segmentation import NUM_CLASSES  # toy-world targets only (imports PIL, PyAV)

            out[key] = rng.integers(0, NUM_CLASSES, shape, dtype=np.uint8)
        elif key == "instruction_id":
            out[key] = rng.integers(0, len(task.instructions), shape).astype(dtype)
        elif key.endswith("_mask"):
            out[key] = np.ones(shape, dtype)
        elif np.issubdtype(dtype, np.integer):  # embodiment, episode and frame indices
            out[key] = np.zeros(shape, dtype)
        else:
            out[key] = rng.standard_normal(shape).astype(dtype)
    return out


def zero_arrays(abstract_tree):
    """Zeros of every ``ShapeDtypeStruct`` in ``abstract_tree``, placed with the leaves' ``sharding`` (when all
    have one; else on the default device)."""
    leaves, treedef = jax.tree_util.tree_flatten(abstract_tree)
    shardings = [getattr(s, "sharding", None) for s in leaves]
    fill = jax.jit(
        lambda: [jnp.zeros(s.shape, s.dtype) for s in leaves],
        out_shardings=shardings if all(sh is not None for sh in shardings) else None,
    )
    return jax.tree_util.tree_unflatten(treedef, fill())


def synthetic_config(config):
    """A copy of ``config`` set up for :class:`SyntheticTask` (the caller's config is left as it is)."""
    config = copy.deepcopy(config)
    with config.unlocked():
        config.data.sources = [dict(SOURCE)]
        config.data.norm = (("state", "identity"), ("action", "identity"))
        config.data.stats_path = ""
        config.data.num_workers = 0
        config.init.allow_random = True  # zero weights: step time and memory do not depend on their values
        if config.text.kind == "cache":
            config.text.kind = "hashed"
        if "toyworld" in config:
            config.toyworld.enabled = False
    return config


def synthetic_task(config, workdir: str) -> SyntheticTask:
    return SyntheticTask(synthetic_config(config), workdir)
