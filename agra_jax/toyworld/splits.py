"""The four evaluation splits of the toy world, mirroring the AGRA paper's ID / OOD regimes.

Every scene is a pure function of ``(split, seed, episode_seed)`` (numpy ``SeedSequence``), so a dataset
(``seed`` = data seed) and an evaluation (another ``seed``) never share scenes by accident.

- ``id``: 2-3 objects, 1-2 boxes; every object is a SEEN shape x colour combination; distractors differ
  from the target in both shape and colour (one word of the instruction suffices); TRAIN textures.
- ``semantic``: 4 objects and 2 boxes (more than ID ever shows). Episodes come in groups of 4 sharing a
  scenario (``episode_seed // 4``) with two candidates ``a, b``: the 4 trials are {instruct a, instruct b}
  x {positions as sampled, positions of a and b swapped}, as in the paper. 80 % of scenarios are "pick"
  (``a, b`` are objects sharing exactly one attribute, so both words are needed), 20 % "place" (``a, b``
  are the two boxes). SEEN combinations, TRAIN textures.
- ``instance``: like ID, but the target is a HELD-OUT combination (never shown in the other splits) at
  one of 5 fixed table positions (``episode_seed % 5``), as the paper's 5 pre-designed positions.
- ``attribute``: like ID, but table and background textures come from the TEST sets (never in the other
  splits).
"""

from __future__ import annotations

import itertools

import numpy as np

from agra_jax.toyworld.world import (
    COLORS,
    CONTAINER_COLORS,
    CONTAINER_HALF,
    HAND_START_REGION,
    OBJECT_RADIUS,
    SHAPES,
    TABLE,
    ContainerSpec,
    ObjectSpec,
    Scene,
    TextureSpec,
    WorldError,
)

SPLITS = ("id", "semantic", "instance", "attribute")
COLOR_NAMES = tuple(COLORS)
HELDOUT_COMBOS = frozenset((SHAPES[i], COLOR_NAMES[(i + 3) % len(COLOR_NAMES)]) for i in range(len(SHAPES)))
SEEN_COMBOS = tuple(c for c in itertools.product(SHAPES, COLOR_NAMES) if c not in HELDOUT_COMBOS)
TRAIN_TABLES, TEST_TABLES = ("oak_stripes", "grey_plain", "beige_checker"), ("marble_speckle", "walnut_diagonal")
TRAIN_BACKGROUNDS, TEST_BACKGROUNDS = ("white_wall", "cream_stripes", "sky_plain"), ("brick", "dark_checker")
# The instance split's fixed target positions (world units).
INSTANCE_POSITIONS = ((0.3, 0.5), (0.75, 0.62), (1.2, 0.5), (0.45, 0.85), (1.05, 0.85))
OBJECT_GAP, BOX_GAP = 0.05, 0.04


def _rng(split: str, seed: int, key: int) -> np.random.Generator:
    return np.random.default_rng([SPLITS.index(split), seed, key])


def _overlaps(p: np.ndarray, half: float, placed: list[tuple[np.ndarray, float]], gap: float) -> bool:
    return any(np.all(np.abs(p - q) < half + h + gap) for q, h in placed)


def _sample_pos(rng: np.random.Generator, half: float, placed: list[tuple[np.ndarray, float]], gap: float):
    x0, y0, x1, y1 = TABLE
    m = half + 0.01
    for _ in range(100):
        p = np.array([rng.uniform(x0 + m, x1 - m), rng.uniform(y0 + m, y1 - m)])
        if not _overlaps(p, half, placed, gap):
            return p
    return None


def _layout(rng, n_containers: int, n_objects: int, fixed_object: np.ndarray | None = None):
    """Non-overlapping box and object centres; ``fixed_object`` pins object 0. Retries until it fits."""
    for _ in range(100):
        placed: list[tuple[np.ndarray, float]] = []
        if fixed_object is not None:
            placed.append((np.asarray(fixed_object, np.float64), OBJECT_RADIUS))
        boxes = []
        for _ in range(n_containers):
            p = _sample_pos(rng, CONTAINER_HALF, placed, BOX_GAP)
            if p is None:
                break
            boxes.append(p)
            placed.append((p, CONTAINER_HALF))
        objs = [] if fixed_object is None else [np.asarray(fixed_object, np.float64)]
        while len(boxes) == n_containers and len(objs) < n_objects:
            p = _sample_pos(rng, OBJECT_RADIUS, placed, OBJECT_GAP)
            if p is None:
                break
            objs.append(p)
            placed.append((p, OBJECT_RADIUS))
        if len(boxes) == n_containers and len(objs) == n_objects:
            return boxes, objs
    raise WorldError("layout: could not place the scene (too crowded)")


def _texture(rng: np.random.Generator, names: tuple[str, ...]) -> TextureSpec:
    name = names[int(rng.integers(len(names)))]
    jitter = tuple(int(v) for v in rng.integers(-10, 11, size=3))
    return TextureSpec(name, jitter, float(rng.uniform(0.0, 0.25)), int(rng.integers(2**31)))


def _distractors(rng, target: tuple[str, str], n: int, exclude: set[tuple[str, str]]) -> list[tuple[str, str]]:
    """``n`` distinct SEEN combos differing from ``target`` in both shape and colour, not in ``exclude``."""
    pool = [c for c in SEEN_COMBOS if c[0] != target[0] and c[1] != target[1] and c not in exclude]
    return [pool[i] for i in rng.choice(len(pool), size=n, replace=False)]


def _hand_start(rng: np.random.Generator) -> tuple[float, float]:
    x0, y0, x1, y1 = HAND_START_REGION
    return (float(rng.uniform(x0, x1)), float(rng.uniform(y0, y1)))


def _pt(p) -> tuple[float, float]:
    return (float(p[0]), float(p[1]))


def sample_scene(split: str, seed: int, episode_seed: int) -> Scene:
    """The scene of episode ``episode_seed`` of ``split`` under data/eval seed ``seed`` (all ints >= 0)."""
    if split not in SPLITS:
        raise WorldError(f"split: unknown {split!r}, choose one of {SPLITS}")
    for name, v in (("seed", seed), ("episode_seed", episode_seed)):
        if not isinstance(v, int | np.integer) or v < 0:
            raise WorldError(f"{name}: need an integer >= 0, got {v!r}")
    seed, episode_seed = int(seed), int(episode_seed)
    if split == "semantic":
        return _semantic(seed, episode_seed)
    rng = _rng(split, seed, episode_seed)
    n_obj, n_box = int(rng.integers(2, 4)), int(rng.integers(1, 3))
    if split == "instance":
        held = sorted(HELDOUT_COMBOS)
        target = held[int(rng.integers(len(held)))]
        fixed = np.asarray(INSTANCE_POSITIONS[episode_seed % len(INSTANCE_POSITIONS)])
    else:
        target = SEEN_COMBOS[int(rng.integers(len(SEEN_COMBOS)))]
        fixed = None
    combos = [target] + _distractors(rng, target, n_obj - 1, set())
    boxes, objs = _layout(rng, n_box, n_obj, fixed)
    box_colors = rng.choice(list(CONTAINER_COLORS), size=n_box, replace=False)
    perm = rng.permutation(n_obj) if fixed is None else np.arange(n_obj)
    textures = (TEST_TABLES, TEST_BACKGROUNDS) if split == "attribute" else (TRAIN_TABLES, TRAIN_BACKGROUNDS)
    return Scene(
        split=split,
        seed=seed,
        episode_seed=episode_seed,
        objects=tuple(ObjectSpec(combos[k][0], combos[k][1], _pt(objs[k])) for k in perm),
        containers=tuple(ContainerSpec(str(c), _pt(p)) for c, p in zip(box_colors, boxes, strict=True)),
        target_object=int(np.argmax(perm == 0)),
        target_container=int(rng.integers(n_box)),
        table=_texture(rng, textures[0]),
        background=_texture(rng, textures[1]),
        hand_start=_hand_start(rng),
    ).validate()


def _semantic(seed: int, episode_seed: int) -> Scene:
    scenario, variant = divmod(episode_seed, 4)
    rng = _rng("semantic", seed, scenario)
    kind = "pick" if rng.random() < 0.8 else "place"
    boxes, objs = _layout(rng, 2, 4)
    box_colors = [str(c) for c in rng.choice(list(CONTAINER_COLORS), size=2, replace=False)]
    a = SEEN_COMBOS[int(rng.integers(len(SEEN_COMBOS)))]
    if kind == "pick":
        partners = [c for c in SEEN_COMBOS if (c[0] == a[0]) != (c[1] == a[1])]
        b = partners[int(rng.integers(len(partners)))]
        others = [c for c in SEEN_COMBOS if c not in (a, b)]
        combos = [a, b] + [others[i] for i in rng.choice(len(others), size=2, replace=False)]
    else:
        combos = [a] + _distractors(rng, a, 3, set())
    perm = [int(i) for i in rng.permutation(4)]  # slot k of the scene holds combos[perm[k]]
    box_target = int(rng.integers(2))
    table, background = _texture(rng, TRAIN_TABLES), _texture(rng, TRAIN_BACKGROUNDS)
    hand = _hand_start(rng)
    pick_b, swapped = variant % 2 == 1, variant >= 2
    slot = {c: k for k, c in enumerate(perm)}  # combo index -> scene slot
    if kind == "pick":
        if swapped:
            objs[slot[0]], objs[slot[1]] = objs[slot[1]], objs[slot[0]]
        target_object, target_container = slot[1 if pick_b else 0], box_target
        candidates = [slot[0], slot[1]]
    else:
        if swapped:
            boxes[0], boxes[1] = boxes[1], boxes[0]
        target_object, target_container = slot[0], 1 if pick_b else 0
        candidates = [0, 1]
    return Scene(
        split="semantic",
        seed=seed,
        episode_seed=episode_seed,
        objects=tuple(ObjectSpec(combos[c][0], combos[c][1], _pt(objs[k])) for k, c in enumerate(perm)),
        containers=tuple(ContainerSpec(c, _pt(p)) for c, p in zip(box_colors, boxes, strict=True)),
        target_object=target_object,
        target_container=target_container,
        table=table,
        background=background,
        hand_start=hand,
        meta={"scenario": scenario, "kind": kind, "candidates": candidates, "swapped": swapped},
    ).validate()
