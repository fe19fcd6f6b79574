"""Toy tabletop world: vocabulary, scene description and kinematics (no rendering).

Coordinates are world units: ``x`` to the right in ``[0, WORLD_W]``, ``y`` downwards in ``[0, WORLD_H]``;
a camera looks straight down and image rows follow ``y``. The table is the rectangle ``TABLE``; the strip
above it and the margins show the background (wall) texture. A robot arm reaches in from the top edge
and ends in a two-finger gripper whose centre is the hand position.

State (float32 ``[4]``): ``hand_x, hand_y`` (world units, inside ``TABLE``), ``grip`` in ``[0, 1]``
(0 open, 1 closed) and ``held`` (1.0 while an object is held, else 0.0).

Action (float32 ``[3]``): ``dx, dy`` in ``[-1, 1]`` (fraction of ``MAX_STEP`` world units per step; values
outside are clipped) and ``grip`` in ``[0, 1]``, the commanded closure; the gripper moves towards it by at
most ``GRIP_RATE`` per step. An object is grasped when the grip crosses 0.5 upwards with the hand centre
within ``GRASP_RADIUS`` of it (its centre between the open fingers), and released when the grip falls below
0.5. An object is inside a box when its centre lies in the box's inner square. Success: the instructed
object rests (not held) inside the instructed box.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

WORLD_W, WORLD_H = 1.5, 1.0
TABLE = (0.04, 0.2, 1.46, 0.97)  # x0, y0, x1, y1
HAND_START_REGION = (0.3, 0.24, 1.2, 0.34)  # the hand starts in this "home" strip
OBJECT_RADIUS = 0.06
# Tolerances sized to the demo's video token (0.25 x 0.25 world units: 64x96 pixels / 8x VAE / 2x2 patch, see
# video_token_cell): a hand at the centre of the token that holds an object's centre can grasp it for ~95 % of the
# positions in that token, and an object released over the centre of a box's token lands inside the box. (At 0.095 /
# 0.13 the task needed sub-token precision: the goal oracle told only each entity's token solved 5-17.5 %.)
CONTAINER_HALF = 0.17
CONTAINER_RIM = 0.03
MAX_STEP = 0.055
GRIP_RATE = 0.5
GRASP_RADIUS = 0.15  # the open fingers span ±GRASP_RADIUS (render.OPEN_GAP = 2x): a centre within it is between them
MAX_OBJECTS, MAX_CONTAINERS = 4, 2

SHAPES = ("ball", "cube", "triangle", "diamond", "cross", "star")
COLORS: dict[str, tuple[int, int, int]] = {
    "red": (220, 40, 40),
    "green": (40, 170, 60),
    "blue": (40, 90, 230),
    "yellow": (235, 205, 40),
    "purple": (150, 60, 200),
    "orange": (245, 130, 30),
}
CONTAINER_COLORS: dict[str, tuple[int, int, int]] = {
    "blue": (50, 80, 150),
    "green": (60, 125, 75),
    "red": (160, 60, 60),
    "yellow": (185, 150, 50),
}
HAND_COLORS: dict[str, tuple[int, int, int]] = {"arm": (96, 98, 110), "palm": (58, 60, 72), "finger": (28, 28, 36)}

# Semantic classes of the class map (one-hot segmentation target); object classes follow SHAPES.
CLASSES = ("background", "table", "robot", "container") + SHAPES
# Instance map: 0 background/table, 1 robot (arm + gripper), 2 + i container i, 4 + j object j.
INSTANCE_ROBOT, INSTANCE_CONTAINER0, INSTANCE_OBJECT0 = 1, 2, 2 + MAX_CONTAINERS

STATE_NAMES = ("hand_x", "hand_y", "grip", "held")
ACTION_NAMES = ("hand_dx", "hand_dy", "grip")
ACTION_LOW = np.array([-1.0, -1.0, 0.0], np.float32)
ACTION_HIGH = np.array([1.0, 1.0, 1.0], np.float32)


class WorldError(ValueError):
    """A scene or an action is invalid; the message names the field."""


@dataclasses.dataclass(frozen=True)
class ObjectSpec:
    shape: str
    color: str
    pos: tuple[float, float]


@dataclasses.dataclass(frozen=True)
class ContainerSpec:
    color: str
    pos: tuple[float, float]


@dataclasses.dataclass(frozen=True)
class TextureSpec:
    """A named procedural texture (see ``render.TEXTURES``) with per-episode colour jitter and phase."""

    name: str
    jitter: tuple[int, int, int] = (0, 0, 0)
    phase: float = 0.0
    seed: int = 0


@dataclasses.dataclass(frozen=True)
class Scene:
    """Everything needed to re-create an episode: layout, textures, instruction target, hand start."""

    split: str
    seed: int
    episode_seed: int
    objects: tuple[ObjectSpec, ...]
    containers: tuple[ContainerSpec, ...]
    target_object: int
    target_container: int
    table: TextureSpec
    background: TextureSpec
    hand_start: tuple[float, float]
    meta: dict[str, Any] = dataclasses.field(default_factory=dict, hash=False, compare=True)

    @property
    def instruction(self) -> str:
        obj, box = self.objects[self.target_object], self.containers[self.target_container]
        return f"put the {obj.color} {obj.shape} in the {box.color} box"

    def validate(self) -> Scene:
        where = f"scene(split={self.split}, episode_seed={self.episode_seed})"
        if not 1 <= len(self.objects) <= MAX_OBJECTS:
            raise WorldError(f"{where}.objects: need 1..{MAX_OBJECTS}, got {len(self.objects)}")
        if not 1 <= len(self.containers) <= MAX_CONTAINERS:
            raise WorldError(f"{where}.containers: need 1..{MAX_CONTAINERS}, got {len(self.containers)}")
        for i, o in enumerate(self.objects):
            if o.shape not in SHAPES or o.color not in COLORS:
                raise WorldError(f"{where}.objects[{i}]: unknown shape/colour {o.shape!r}/{o.color!r}")
        for i, c in enumerate(self.containers):
            if c.color not in CONTAINER_COLORS:
                raise WorldError(f"{where}.containers[{i}]: unknown colour {c.color!r}")
        if not 0 <= self.target_object < len(self.objects):
            raise WorldError(f"{where}.target_object: {self.target_object} out of range")
        if not 0 <= self.target_container < len(self.containers):
            raise WorldError(f"{where}.target_container: {self.target_container} out of range")
        return self

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["instruction"] = self.instruction
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Scene:
        def tex(t: dict[str, Any]) -> TextureSpec:
            return TextureSpec(t["name"], tuple(t["jitter"]), float(t["phase"]), int(t["seed"]))

        return cls(
            split=d["split"],
            seed=int(d["seed"]),
            episode_seed=int(d["episode_seed"]),
            objects=tuple(ObjectSpec(o["shape"], o["color"], tuple(o["pos"])) for o in d["objects"]),
            containers=tuple(ContainerSpec(c["color"], tuple(c["pos"])) for c in d["containers"]),
            target_object=int(d["target_object"]),
            target_container=int(d["target_container"]),
            table=tex(d["table"]),
            background=tex(d["background"]),
            hand_start=tuple(d["hand_start"]),
            meta=dict(d.get("meta", {})),
        ).validate()


@dataclasses.dataclass
class WorldState:
    """Mutable simulation state: hand position [2], grip, held object index (-1 none), object positions [N, 2]."""

    hand: np.ndarray
    grip: float
    held: int
    obj_pos: np.ndarray
    t: int = 0

    def vector(self) -> np.ndarray:
        """The proprioceptive state, float32 ``[4]`` = (hand_x, hand_y, grip, held)."""
        return np.array([self.hand[0], self.hand[1], self.grip, float(self.held >= 0)], np.float32)


def initial_state(scene: Scene) -> WorldState:
    return WorldState(
        hand=np.array(scene.hand_start, np.float64),
        grip=0.0,
        held=-1,
        obj_pos=np.array([o.pos for o in scene.objects], np.float64).reshape(-1, 2),
    )


def video_token_cell(token_grid: tuple[int, int]) -> tuple[float, float]:
    """World units ``(dx, dy)`` one video token covers when the camera's ``WORLD_W x WORLD_H`` view is cut
    into ``token_grid = (rows, cols)`` tokens (image / VAE downsampling / patch size)."""
    rows, cols = token_grid
    return WORLD_W / cols, WORLD_H / rows


def inside_container(pos: np.ndarray, container_pos: tuple[float, float]) -> bool:
    inner = CONTAINER_HALF - CONTAINER_RIM
    return bool(np.all(np.abs(np.asarray(pos) - np.asarray(container_pos)) <= inner))


def is_success(scene: Scene, state: WorldState) -> bool:
    k = scene.target_object
    return state.held != k and inside_container(state.obj_pos[k], scene.containers[scene.target_container].pos)


def step_state(state: WorldState, action: np.ndarray) -> None:
    """Apply one action in place (see the module docstring for the conventions)."""
    a = np.asarray(action, np.float64).reshape(-1)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise WorldError(f"action: need 3 finite values (dx, dy, grip), got {np.asarray(action).tolist()}")
    move = np.clip(a[:2], -1.0, 1.0) * MAX_STEP
    x0, y0, x1, y1 = TABLE
    state.hand = np.clip(state.hand + move, [x0, y0], [x1, y1])
    prev = state.grip
    state.grip = float(state.grip + np.clip(np.clip(a[2], 0.0, 1.0) - state.grip, -GRIP_RATE, GRIP_RATE))
    if state.held >= 0 and state.grip < 0.5:
        state.held = -1
    elif state.held < 0 and prev < 0.5 <= state.grip and len(state.obj_pos):
        dist = np.linalg.norm(state.obj_pos - state.hand, axis=1)
        j = int(np.argmin(dist))
        if dist[j] <= GRASP_RADIUS:
            state.held = j
    if state.held >= 0:
        state.obj_pos[state.held] = state.hand
    state.t += 1
