"""Toy world: expert success per split, masks vs rendered colours, split disjointness, determinism, env API."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from agra_jax.toyworld import (
    CLASSES,
    SPLITS,
    ExpertPolicy,
    RandomPolicy,
    Renderer,
    Scene,
    ToyWorldEnv,
    WorldError,
    rollout,
    sample_scene,
    save_rollout_grid,
)
from agra_jax.toyworld.render import HAND_COLORS, OPEN_GAP, container_floor
from agra_jax.toyworld.splits import (
    HELDOUT_COMBOS,
    INSTANCE_POSITIONS,
    SEEN_COMBOS,
    TEST_BACKGROUNDS,
    TEST_TABLES,
    TRAIN_BACKGROUNDS,
    TRAIN_TABLES,
)
from agra_jax.toyworld.world import (
    COLORS,
    CONTAINER_COLORS,
    GRASP_RADIUS,
    INSTANCE_CONTAINER0,
    INSTANCE_OBJECT0,
    INSTANCE_ROBOT,
    MAX_STEP,
    OBJECT_RADIUS,
    WORLD_H,
    WORLD_W,
)

EVAL_SEED = 7


@pytest.mark.parametrize("split", SPLITS)
def test_expert_succeeds_closed_loop_and_random_does_not(split):
    expert = rollout(ExpertPolicy(noise=0.1, seed=1), split, 40, seed=EVAL_SEED, horizon=60, keep_frames=False)
    assert expert.success_rate >= 0.95, (split, expert.success_rate, expert.lengths)
    assert expert.grasped[expert.success].all()  # success needs the instructed object carried there
    assert (expert.reached_any >= expert.grasped_any).all() and (expert.grasped_any >= expert.grasped).all()
    assert expert.reach_any_rate >= expert.grasp_any_rate >= expert.grasp_rate >= expert.success_rate
    assert expert.lengths[expert.success].max() <= 60
    rand = rollout(RandomPolicy(seed=1), split, 40, seed=EVAL_SEED, horizon=60, keep_frames=False)
    assert rand.success_rate <= 0.1, (split, rand.success_rate)
    assert np.all(rand.lengths[~rand.success] == 60)


def _check_frame(obs: dict, scene: Scene, held: int) -> None:
    img, inst, cls, inter = obs["image"], obs["instance_map"], obs["class_map"], obs["mask"]
    # Every object's pixels carry exactly its colour, and its colour appears nowhere else except on
    # other objects of the same colour; the class map names its shape.
    for j, o in enumerate(scene.objects):
        m = inst == INSTANCE_OBJECT0 + j
        assert m.any(), f"object {j} fully hidden"
        assert np.all(img[m] == COLORS[o.color])
        assert np.all(cls[m] == CLASSES.index(o.shape))
        same = np.all(img == COLORS[o.color], axis=-1)
        owners = {INSTANCE_OBJECT0 + k for k, p in enumerate(scene.objects) if p.color == o.color}
        assert np.isin(inst[same], list(owners)).all()
    for i, c in enumerate(scene.containers):
        m = inst == INSTANCE_CONTAINER0 + i
        colours = {tuple(CONTAINER_COLORS[c.color]), container_floor(c.color)}
        assert {tuple(v) for v in img[m].tolist()} <= colours
        assert np.all(cls[m] == CLASSES.index("container"))
    robot = inst == INSTANCE_ROBOT
    hand_px = np.zeros_like(robot)
    for rgb in HAND_COLORS.values():
        hand_px |= np.all(img == rgb, axis=-1)
    assert np.array_equal(robot, hand_px) and np.all(cls[robot] == CLASSES.index("robot"))
    gripper = np.all(img == HAND_COLORS["palm"], axis=-1) | np.all(img == HAND_COLORS["finger"], axis=-1)
    target = inst == INSTANCE_OBJECT0 + scene.target_object
    assert np.array_equal(inter, gripper | target) and gripper.any()
    assert np.all(cls[inst == 0] <= CLASSES.index("table"))
    # The target's pixels lie around its world position (within its size plus a pixel; the hand may occlude).
    h, w = img.shape[:2]
    ys, xs = np.nonzero(target)
    px, py = obs["privileged"]["target_pos"] * [w / WORLD_W, h / WORLD_H]
    reach = 1.2 * OBJECT_RADIUS * h / WORLD_H + 1.0
    assert np.all(np.hypot(xs + 0.5 - px, ys + 0.5 - py) <= reach)
    if held < 0 and inst[int(py), int(px)] != INSTANCE_ROBOT:
        assert target[int(py), int(px)]


@pytest.mark.parametrize("split", ["id", "attribute", "semantic"])
def test_masks_align_with_rendered_colours(split):
    env, expert = ToyWorldEnv(split, seed=3), ExpertPolicy()
    for ep in range(3):
        obs = env.reset(ep)
        _check_frame(obs, env.scene, -1)
        done, seen_held = False, False
        while not done:
            obs, _, done, info = env.step(expert(obs))
            _check_frame(obs, env.scene, info["held"])
            if info["held"] == env.scene.target_object:
                seen_held = True
                # the carried object sits between the fingers, inside the interaction mask
                assert obs["mask"][obs["instance_map"] == INSTANCE_OBJECT0 + info["held"]].all()
        assert info["success"] and seen_held


def _combos(scene: Scene) -> list[tuple[str, str]]:
    return [(o.shape, o.color) for o in scene.objects]


def test_splits_are_disjoint_as_specified():
    assert set(TRAIN_TABLES).isdisjoint(TEST_TABLES) and set(TRAIN_BACKGROUNDS).isdisjoint(TEST_BACKGROUNDS)
    assert HELDOUT_COMBOS.isdisjoint(SEEN_COMBOS) and len(HELDOUT_COMBOS) == 6
    # every shape and every colour is still seen in training, only the combination is new
    assert {s for s, _ in HELDOUT_COMBOS} <= {s for s, _ in SEEN_COMBOS}
    assert {c for _, c in HELDOUT_COMBOS} <= {c for _, c in SEEN_COMBOS}
    n = 120
    scenes = {split: [sample_scene(split, 0, e) for e in range(n)] for split in SPLITS}
    for split, ss in scenes.items():
        for s in ss:
            train_tex = split != "attribute"
            assert (s.table.name in TRAIN_TABLES) == train_tex and (s.background.name in TRAIN_BACKGROUNDS) == train_tex
            assert (
                s.table.name in TRAIN_TABLES + TEST_TABLES and s.background.name in TRAIN_BACKGROUNDS + TEST_BACKGROUNDS
            )
            combos, t = _combos(s), _combos(s)[s.target_object]
            others = [c for k, c in enumerate(combos) if k != s.target_object]
            if split == "instance":
                assert t in HELDOUT_COMBOS and all(c in SEEN_COMBOS for c in others)
                assert s.objects[s.target_object].pos == INSTANCE_POSITIONS[s.episode_seed % 5]
            else:
                assert all(c in SEEN_COMBOS for c in combos)
            if split == "semantic":
                assert len(s.objects) == 4 and len(s.containers) == 2
            else:  # ID-like: at most 3 objects, every distractor differs from the target in both words
                assert 2 <= len(s.objects) <= 3 and 1 <= len(s.containers) <= 2
                assert all(c[0] != t[0] and c[1] != t[1] for c in others)
    # semantic: groups of 4 trials = {a, b} x {as sampled, swapped}; pick scenarios need both words
    kinds = set()
    for g in range(n // 4):
        group = scenes["semantic"][4 * g : 4 * g + 4]
        meta = group[0].meta
        kinds.add(meta["kind"])
        assert {s.meta["scenario"] for s in group} == {g}
        assert [s.meta["swapped"] for s in group] == [False, False, True, True]
        ia, ib = meta["candidates"]
        if meta["kind"] == "pick":
            a, b = _combos(group[0])[ia], _combos(group[0])[ib]
            assert (a[0] == b[0]) != (a[1] == b[1])
            assert [s.target_object for s in group] == [ia, ib, ia, ib]
            assert group[2].objects[ia].pos == group[0].objects[ib].pos
            assert group[2].objects[ib].pos == group[0].objects[ia].pos
        else:
            assert [s.target_container for s in group] == [0, 1, 0, 1]
            assert group[2].containers[0].pos == group[0].containers[1].pos
        assert len({s.instruction for s in group}) == 2
    assert kinds == {"pick", "place"}


def test_rendering_is_deterministic_from_the_seed():
    def run(split, seed, ep):
        env, expert = ToyWorldEnv(split, seed), ExpertPolicy(noise=0.2, seed=5)
        obs, frames, done = env.reset(ep), [], False
        frames.append(obs["image"])
        while not done:
            obs, _, done, _ = env.step(expert(obs))
            frames.append(obs["image"])
        return np.stack(frames), env.scene

    a, sa = run("attribute", 11, 2)  # attribute has the random speckle texture
    b, sb = run("attribute", 11, 2)
    assert np.array_equal(a, b) and sa == sb
    assert Scene.from_dict(sa.to_dict()) == sa
    c, _ = run("attribute", 12, 2)
    d, _ = run("attribute", 11, 3)
    assert not np.array_equal(a[0], c[0]) and not np.array_equal(a[0], d[0])


def test_render_size_is_configurable_and_validated():
    scene = sample_scene("id", 0, 0)
    env = ToyWorldEnv("id", 0, height=48, width=128)
    obs = env.reset(scene=scene)
    assert obs["image"].shape == (48, 128, 3) and obs["mask"].shape == (48, 128)
    with pytest.raises(WorldError, match="height"):
        Renderer(50, 96)
    with pytest.raises(WorldError, match="split"):
        sample_scene("novel", 0, 0)


def test_env_api_and_chunked_policies(tmp_path):
    env = ToyWorldEnv("id", seed=0, horizon=60)
    with pytest.raises(WorldError, match="reset"):
        env.step([0, 0, 0])
    obs = env.reset(4)
    assert obs["image"].dtype == np.uint8 and obs["image"].shape == (64, 96, 3)
    assert obs["state"].dtype == np.float32 and obs["state"].shape == (4,)
    assert obs["instruction"].startswith("put the ") and obs["instruction"].endswith(" box")
    assert obs["mask"].dtype == bool and obs["class_map"].dtype == np.uint8
    with pytest.raises(WorldError, match="action"):
        env.step([0.0, np.nan, 0.0])
    expert, rewards, done = ExpertPolicy(), [], False
    while not done:
        obs, r, done, info = env.step(expert(obs))
        rewards.append(r)
    assert info["success"] and rewards[-1] == 1.0 and sum(rewards) == 1.0
    with pytest.raises(WorldError, match="done"):
        env.step([0, 0, 0])

    calls = []

    def still(obs):  # an action-chunk policy: 7 steps of "stay" per call
        calls.append(1)
        return np.zeros((7, 3), np.float32)

    res = rollout(still, "semantic", [0, 1], seed=0, horizon=20)
    assert not res.success.any() and res.lengths.tolist() == [20, 20] and len(calls) == 6
    assert not res.grasped.any() and res.grasp_rate == 0.0
    assert not res.grasped_any.any() and res.grasp_any_rate == 0.0
    assert res.frames[0].shape == (21, 64, 96, 3)

    good = rollout(ExpertPolicy(), "instance", 3, seed=0)
    path = save_rollout_grid(tmp_path / "grid.png", good, columns=5, scale=2)
    img = np.asarray(Image.open(path))
    assert img.shape == (3 * (64 * 2 + 4 + 12), 5 * (96 * 2 + 4), 3)
    # a success border is green: the pixel left of the first tile of row 0
    assert tuple(img[12, 0]) == (30, 160, 60)


class _FakePolicy:
    """The :class:`agra_jax.policy.Policy` surface ``image_reliance`` uses; ``sees`` picks whether the
    actions depend on the image."""

    image_size = (64, 96)

    def __init__(self, sees: bool):
        self.sees = sees

    def action_noise_shape(self, b):
        return (b, 4, 3)

    def video_noise_shape(self, b):
        return (b, 1, 8, 12, 4)

    def sample_normalized(self, obs, *, action_noise, video_noise):
        out = 0.1 * action_noise + np.asarray(obs["state"])[:, None, :3]
        if self.sees:  # where the red pixels are
            red = (obs["image"][..., 0] > 180) & (obs["image"][..., 1] < 80)
            out = out + red.mean(axis=(1, 2))[:, None, None] * 50.0
        return out


def test_image_reliance_tells_a_blind_policy_from_a_seeing_one():
    from agra_jax.demo.reliance import image_reliance

    blind = image_reliance(_FakePolicy(False), "id", episodes=12, seed=3)
    assert blind["image_swap_change"] == 0.0 and blind["noise_change"] > 0 and blind["image_reliance"] == 0.0
    seeing = image_reliance(_FakePolicy(True), "id", episodes=12, seed=3)
    assert seeing["image_reliance"] > 1.0
    with pytest.raises(ValueError, match="2 episodes"):
        image_reliance(_FakePolicy(True), "id", episodes=1)


def _reach_then_grip(obs: dict, goal, grip: float) -> np.ndarray:
    """An action towards ``goal`` at full speed with the gripper open; once there, stand still at ``grip``."""
    gap = np.asarray(goal) - obs["state"][:2]
    dist = np.linalg.norm(gap / MAX_STEP)
    if dist > 0.2:
        return np.array([*(gap / MAX_STEP / max(dist, 1.0)), 0.0], np.float32)
    return np.array([0.0, 0.0, grip], np.float32)


def test_rollout_tells_a_wrong_grasp_from_a_miss():
    """``grasped_any`` / ``reached_any``: a policy that picks a distractor reaches and grasps *an* object but
    never the instructed one; a hand that stays put reaches only what lies under its start."""

    def distractor(obs):
        p = obs["privileged"]
        other = next(i for i in range(len(p["object_positions"])) if i != p["target_object"])
        return _reach_then_grip(obs, p["object_positions"][other], 1.0)

    wrong = rollout(distractor, "id", 4, seed=0, horizon=40, keep_frames=False)
    assert wrong.reached_any.all() and wrong.grasped_any.all() and not wrong.grasped.any()
    assert wrong.grasp_any_rate == 1.0 and wrong.grasp_rate == 0.0 and wrong.success_rate == 0.0
    home = rollout(lambda obs: np.zeros(3, np.float32), "id", 24, seed=0, horizon=5, keep_frames=False)
    near = [min(np.hypot(*np.subtract(o.pos, sc.hand_start)) for o in sc.objects) <= GRASP_RADIUS for sc in home.scenes]
    assert home.reached_any.tolist() == near and 0 < sum(near) < 24  # a still hand reaches only what is under it
    assert home.reach_any_rate == np.mean(near) and not home.grasped_any.any()


def test_rollout_counts_drops_of_the_instructed_object():
    """``drops``: a release of the instructed object outside its box counts (a grip that flickers open right
    after the grasp drops it every time); the expert's one release, inside the box, does not."""

    def fumble(obs):  # close over the instructed object; once it is held, open again
        return _reach_then_grip(obs, obs["privileged"]["target_pos"], 1.0 - obs["state"][3])

    flicker = rollout(fumble, "id", 3, seed=0, horizon=30, keep_frames=False)
    assert flicker.grasped.all() and not flicker.success.any()
    assert (flicker.drops >= 5).all() and flicker.drops_per_episode == np.mean(flicker.drops)
    expert = rollout(ExpertPolicy(), "id", 6, seed=0, horizon=60, keep_frames=False)
    assert expert.success.all() and not expert.drops.any() and expert.drops_per_episode == 0.0


def test_tolerances_fit_the_demo_video_token():
    """The grasp radius and the box are sized to one video token of the demo (64x96 frames, 8x VAE, 2x2 patch):
    a hand at the centre of the token holding the instructed object's centre grasps it in >= 90 % of scenes, and
    that object opened over the centre of the box's token lands in the box (success) in every scene."""
    from agra_jax.demo.goal_oracle import snap_to_cell
    from agra_jax.toyworld.world import initial_state, is_success, step_state, video_token_cell
    from tests.helpers import demo_token_grid

    grid = demo_token_grid()
    cell = video_token_cell(grid)
    assert grid == (4, 6) and cell == (0.25, 0.25)
    assert OPEN_GAP == 2 * GRASP_RADIUS  # the rendered open fingers span the grasp radius
    grasped = placed = 0
    scenes = [sample_scene("id", EVAL_SEED, e) for e in range(200)]
    for sc in scenes:
        st = initial_state(sc)
        st.hand = snap_to_cell(st.obj_pos[sc.target_object], cell[0])
        step_state(st, np.array([0.0, 0.0, 1.0]))  # close: the grip crosses 0.5
        grasped += st.held == sc.target_object
        st.held, st.grip = sc.target_object, 1.0  # carry it (whether or not the snapped grasp caught it)
        st.hand = snap_to_cell(np.asarray(sc.containers[sc.target_container].pos), cell[0])
        st.obj_pos[sc.target_object] = st.hand
        for _ in range(2):
            step_state(st, np.zeros(3))  # open: released once the grip falls below 0.5
        placed += is_success(sc, st)
    assert grasped >= 0.9 * len(scenes) and placed == len(scenes), (grasped, placed)
