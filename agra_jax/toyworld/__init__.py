"""Procedural 2-D tabletop toy world with ground truth, the paper's ID/OOD splits and a LeRobot v2.1 writer.

Modules: ``world`` (vocabulary, scene, kinematics), ``render`` (RGB + class/instance/interaction maps),
``splits`` (id / semantic / instance / attribute), ``expert`` (scripted and random policies), ``env``
(closed-loop simulator, rollouts, PNG grids), ``lerobot_writer`` (LeRobot v2.1 + GR00T modality export).
"""

from agra_jax.toyworld.env import RolloutResult, ToyWorldEnv, rollout, save_rollout_grid
from agra_jax.toyworld.expert import ExpertPolicy, RandomPolicy
from agra_jax.toyworld.lerobot_writer import read_ground_truth, read_scene, write_dataset
from agra_jax.toyworld.render import Frame, Renderer
from agra_jax.toyworld.splits import SPLITS, sample_scene
from agra_jax.toyworld.world import CLASSES, Scene, WorldError

__all__ = [
    "CLASSES",
    "SPLITS",
    "ExpertPolicy",
    "Frame",
    "RandomPolicy",
    "Renderer",
    "RolloutResult",
    "Scene",
    "ToyWorldEnv",
    "WorldError",
    "read_ground_truth",
    "read_scene",
    "rollout",
    "sample_scene",
    "save_rollout_grid",
    "write_dataset",
]
