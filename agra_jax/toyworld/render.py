"""Rasteriser of the toy world: RGB frame plus per-pixel ground truth (class map, instance map, interaction mask).

Pixel ``(i, j)`` of an ``H x W`` render samples world point ``((j + 0.5) W_w / W, (i + 0.5) H_w / H)``, so the
same scene renders at any size (multiples of 16); the default 64 x 96 is isotropic (64 px per world unit).
Shapes are drawn with flat palette colours and no anti-aliasing, so a pixel's colour tells its owner
exactly: objects use ``COLORS``, boxes a rim colour plus a floor colour, the robot ``HAND_COLORS``; texture
pixels that happen to equal a reserved colour are nudged by one level.

Ground truth per frame (what the top-most drawn thing is at each pixel):
- ``class_map`` uint8 ``[H, W]``: index into ``world.CLASSES`` (background, table, robot, container, shapes).
- ``instance_map`` uint8 ``[H, W]``: 0 background/table, 1 robot, ``2 + i`` box ``i``, ``4 + j`` object ``j``.
- ``interaction`` bool ``[H, W]``: the gripper (palm + fingers, not the arm) and the instructed object.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from agra_jax.toyworld.world import (
    CLASSES,
    COLORS,
    CONTAINER_COLORS,
    CONTAINER_HALF,
    CONTAINER_RIM,
    GRASP_RADIUS,
    HAND_COLORS,
    INSTANCE_CONTAINER0,
    INSTANCE_OBJECT0,
    INSTANCE_ROBOT,
    OBJECT_RADIUS,
    TABLE,
    WORLD_H,
    WORLD_W,
    Scene,
    TextureSpec,
    WorldError,
    WorldState,
)

# name -> (kind, colour 1, colour 2, period in world units)
TEXTURES: dict[str, tuple[str, tuple[int, int, int], tuple[int, int, int], float]] = {
    "oak_stripes": ("stripes_h", (150, 105, 65), (128, 88, 52), 0.06),
    "grey_plain": ("plain", (150, 150, 150), (150, 150, 150), 1.0),
    "beige_checker": ("checker", (215, 200, 170), (192, 178, 148), 0.1),
    "marble_speckle": ("speckle", (226, 226, 232), (160, 160, 172), 1.0),
    "walnut_diagonal": ("stripes_d", (92, 62, 42), (70, 46, 30), 0.07),
    "white_wall": ("plain", (236, 236, 230), (236, 236, 230), 1.0),
    "cream_stripes": ("stripes_v", (230, 220, 190), (208, 198, 168), 0.1),
    "sky_plain": ("plain", (170, 200, 225), (170, 200, 225), 1.0),
    "brick": ("bricks", (165, 82, 62), (205, 195, 185), 0.08),
    "dark_checker": ("checker", (52, 66, 60), (84, 100, 92), 0.12),
}
OPEN_GAP = 2.0 * GRASP_RADIUS  # the open fingers span the grasp radius on either side of the hand centre
CLOSED_GAP, FINGER_W, FINGER_UP, FINGER_DOWN = 0.03, 0.03, 0.06, 0.05
PALM_H, ARM_HALF_W = 0.03, 0.025
CLASS_ID = {name: i for i, name in enumerate(CLASSES)}


def container_floor(color: str) -> tuple[int, int, int]:
    c = np.asarray(CONTAINER_COLORS[color], np.float64)
    return tuple(int(v) for v in np.round(0.45 * c + 0.55 * 225.0))


RESERVED = np.array(
    list(COLORS.values())
    + list(CONTAINER_COLORS.values())
    + [container_floor(c) for c in CONTAINER_COLORS]
    + list(HAND_COLORS.values()),
    np.int16,
)


class Frame(NamedTuple):
    image: np.ndarray  # uint8 [H, W, 3]
    class_map: np.ndarray  # uint8 [H, W]
    instance_map: np.ndarray  # uint8 [H, W]
    interaction: np.ndarray  # bool [H, W]


def shape_mask(shape: str, dx: np.ndarray, dy: np.ndarray, r: float = OBJECT_RADIUS) -> np.ndarray:
    """Boolean mask of ``shape`` centred at the origin; ``dx, dy`` are pixel offsets in world units."""
    if shape == "ball":
        return dx * dx + dy * dy <= r * r
    if shape == "cube":
        return np.maximum(np.abs(dx), np.abs(dy)) <= 0.85 * r
    if shape == "triangle":
        big = 1.2 * r
        return (dy <= 0.5 * big) & (dy >= -big + np.sqrt(3.0) * np.abs(dx))
    if shape == "diamond":
        return np.abs(dx) + np.abs(dy) <= 1.15 * r
    if shape == "cross":
        ax, ay = np.abs(dx), np.abs(dy)
        return ((ax <= 0.36 * r) & (ay <= r)) | ((ay <= 0.36 * r) & (ax <= r))
    if shape == "star":
        rho = np.hypot(dx, dy)
        u = np.mod(np.arctan2(dy, dx) * 5.0 / (2.0 * np.pi) + 0.25, 1.0)
        return rho <= 0.5 * r + 0.7 * r * (1.0 - 2.0 * np.abs(u - 0.5))
    raise WorldError(f"shape: unknown {shape!r}")


def _box(x: np.ndarray, y: np.ndarray, x0: float, y0: float, x1: float, y1: float) -> np.ndarray:
    return (x >= x0) & (x <= x1) & (y >= y0) & (y <= y1)


class Renderer:
    """Renders scenes at ``height x width`` (multiples of 16). Caches the static layer of the last scene."""

    def __init__(self, height: int = 64, width: int = 96):
        for name, v in (("height", height), ("width", width)):
            if not isinstance(v, int) or v < 16 or v % 16:
                raise WorldError(f"render {name}: need a positive multiple of 16, got {v!r}")
        self.height, self.width = height, width
        ys = (np.arange(height) + 0.5) * (WORLD_H / height)
        xs = (np.arange(width) + 0.5) * (WORLD_W / width)
        self.x, self.y = np.meshgrid(xs, ys)
        self._static_scene: Scene | None = None
        self._static: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    def texture(self, spec: TextureSpec) -> np.ndarray:
        """uint8 ``[H, W, 3]`` fill of a named texture."""
        if spec.name not in TEXTURES:
            raise WorldError(f"texture: unknown {spec.name!r} (known: {sorted(TEXTURES)})")
        kind, c1, c2, period = TEXTURES[spec.name]
        jit = np.asarray(spec.jitter, np.float64)
        c1, c2 = np.asarray(c1) + jit, np.asarray(c2) + jit
        x, y = self.x + spec.phase, self.y + spec.phase
        if kind == "plain":
            t = np.zeros_like(x)
        elif kind == "stripes_h":
            t = np.floor(y / period) % 2
        elif kind == "stripes_v":
            t = np.floor(x / period) % 2
        elif kind == "stripes_d":
            t = np.floor((x + y) / period) % 2
        elif kind == "checker":
            t = (np.floor(x / period) + np.floor(y / period)) % 2
        elif kind == "speckle":
            t = np.random.default_rng(spec.seed).random(x.shape) ** 3
        elif kind == "bricks":
            row = np.floor(y / period)
            u = np.mod(x / (2 * period) + 0.5 * (row % 2), 1.0)
            v = np.mod(y / period, 1.0)
            t = ((u < 0.08) | (v < 0.16)).astype(np.float64)
        else:
            raise WorldError(f"texture {spec.name!r}: unknown kind {kind!r}")
        img = c1 * (1.0 - t[..., None]) + c2 * t[..., None]
        return np.clip(np.round(img), 0, 255).astype(np.uint8)

    def _static_layer(self, scene: Scene) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if self._static_scene is scene and self._static is not None:
            return self._static
        x, y = self.x, self.y
        table = _box(x, y, *TABLE)
        img = np.where(table[..., None], self.texture(scene.table), self.texture(scene.background))
        # Nudge texture pixels that collide with a reserved palette colour (keeps colour -> owner exact).
        hit = np.any(np.all(img.astype(np.int16)[:, :, None, :] == RESERVED[None, None], axis=-1), axis=-1)
        img[..., 0] = np.where(hit, np.where(img[..., 0] < 255, img[..., 0] + 1, 254), img[..., 0])
        cls = np.where(table, CLASS_ID["table"], CLASS_ID["background"]).astype(np.uint8)
        inst = np.zeros(x.shape, np.uint8)
        h, inner = CONTAINER_HALF, CONTAINER_HALF - CONTAINER_RIM
        for i, c in enumerate(scene.containers):
            cx, cy = c.pos
            outer = _box(x, y, cx - h, cy - h, cx + h, cy + h)
            floor = _box(x, y, cx - inner, cy - inner, cx + inner, cy + inner)
            img[outer] = CONTAINER_COLORS[c.color]
            img[floor] = container_floor(c.color)
            cls[outer] = CLASS_ID["container"]
            inst[outer] = INSTANCE_CONTAINER0 + i
        self._static_scene, self._static = scene, (img, cls, inst)
        return self._static

    def render(self, scene: Scene, state: WorldState) -> Frame:
        """Render ``state`` of ``scene``: objects (held one last), then arm, palm and fingers on top."""
        base_img, base_cls, base_inst = self._static_layer(scene)
        img, cls, inst = base_img.copy(), base_cls.copy(), base_inst.copy()
        x, y = self.x, self.y
        order = [j for j in range(len(scene.objects)) if j != state.held] + ([state.held] if state.held >= 0 else [])
        for j in order:
            o = scene.objects[j]
            m = shape_mask(o.shape, x - state.obj_pos[j, 0], y - state.obj_pos[j, 1])
            img[m] = COLORS[o.color]
            cls[m] = CLASS_ID[o.shape]
            inst[m] = INSTANCE_OBJECT0 + j
        hx, hy = state.hand
        gap = OPEN_GAP * (1.0 - state.grip) + CLOSED_GAP * state.grip
        if state.held >= 0:
            gap = max(gap, 2.0 * OBJECT_RADIUS)
        half = 0.5 * gap
        palm_y0 = hy - FINGER_UP - PALM_H
        arm = _box(x, y, hx - ARM_HALF_W, -1.0, hx + ARM_HALF_W, palm_y0)
        palm = _box(x, y, hx - half - FINGER_W, palm_y0, hx + half + FINGER_W, hy - FINGER_UP)
        fingers = _box(x, y, hx - half - FINGER_W, hy - FINGER_UP, hx - half, hy + FINGER_DOWN) | _box(
            x, y, hx + half, hy - FINGER_UP, hx + half + FINGER_W, hy + FINGER_DOWN
        )
        for part, m in (("arm", arm), ("palm", palm), ("finger", fingers)):
            img[m] = HAND_COLORS[part]
            cls[m] = CLASS_ID["robot"]
            inst[m] = INSTANCE_ROBOT
        interaction = palm | fingers | (inst == INSTANCE_OBJECT0 + scene.target_object)
        return Frame(img, cls, inst, interaction)
