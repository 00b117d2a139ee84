"""Issue 18: every allowed scene builds, the same seed builds the same scene, and no seed that built a scene before
builds another one now (stored datasets and results are keyed on seeds)."""

import gymnasium
import numpy as np
import pybullet as p
import pytest

from labkit import catalog, env as env_module
from labkit.assets import asset_library
from labkit.env import (
    LAYOUT_RESTART_BUDGET,
    MAX_DISTRACTORS,
    PLACEMENT_GAP_M,
    PLACEMENT_TRY_BUDGET,
    PLACEMENT_ZONE_M,
    TASK_ITEM_COUNT,
    PutInEnv,
    grid_layout,
    grid_pitch_m,
    grid_slots_m,
)

SMALL_IMAGE = (32, 64)
#: (n_distractors, seed) whose reset raised "could not place 6 items without overlap" before restarts.
SEEDS_THAT_FAILED = [(4, 249), (4, 531), (4, 576), (4, 588), (3, 217)]
#: Layout-only seeds per distractor count compared with the original sampler.
REFERENCE_SEED_COUNT = 300
#: Seeds of the hardest scene tried until one falls back to the grid.
GRID_SEARCH_SEED_COUNT = 10
#: How far an item may slide while the scene settles after reset.
SETTLE_DRIFT_TOLERANCE_M = 1e-5
SETTLE_YAW_TOLERANCE_RAD = 1e-4

#: (item, x m, y m, yaw rad) of seeds 0, 1, 2 with 4 distractors, recorded with labkit 0.3.0 before issue 18.
RECORDED_LAYOUTS = {
    0: [(("blue", "flower"), 0.3309310900578504, 0.27162725020655276, -2.930568260297326),
        (("green", "pallet"), 0.6403368962744254, 0.08104318958305667, 1.441969420022903),
        (("blue", "block"), 0.5148324970982439, 0.3306550420787039, 1.9845664104768632),
        (("orange", "round"), 0.5140968148846912, -0.15221896319158756, -0.4857705158280976),
        (("purple", "round"), 0.3396286881894574, -0.2855447098603314, 1.072064815449135),
        (("purple", "flower"), 0.578082851786181, -0.24650172834205517, 2.281920468786123)],
    1: [(("blue", "round"), 0.343461578065829, 0.021727840077616467, -0.2555001831838615),
        (("yellow", "box"), 0.5129687264945546, -0.12940389546068998, 1.8122509915502087),
        (("blue", "block"), 0.6634506479324211, 0.3508594671844779, 1.4123968530700362),
        (("blue", "L-shaped block"), 0.37557417706403606, -0.07363413030018179, -1.8632456747047232),
        (("white", "frame"), 0.5168618538088403, -0.35905507393526803, 1.5928698396029661),
        (("green", "pan"), 0.47393099265067573, 0.2490539713035358, -0.5705186522445032)],
    2: [(("red", "flower"), 0.5037624310136563, 0.29731915122044017, 1.7314193145328831),
        (("pink", "frame"), 0.5777105791160102, -0.2371951842413814, -2.795096174990151),
        (("purple", "block"), 0.6589282238478501, 0.1391292649553152, -0.6809412564547146),
        (("cyan", "round"), 0.43816984420922733, 0.3224048413451863, -0.18277858053988316),
        (("purple", "star"), 0.3810211695238143, -0.05120059898836177, 1.0637262989486214),
        (("pink", "pallet"), 0.42348958508805296, 0.11964909130545037, 0.39122669752378414)],
}


def original_sample_layout(env, items):
    """The placement loop of labkit 0.3.0, verbatim but for the error: the reference every working seed must match."""
    rng = env.np_random
    order = sorted(range(len(items)), key=lambda k: -env.assets.shapes[items[k][1]].radius_m)
    placed = [None] * len(items)
    for k in order:
        radius = env.assets.shapes[items[k][1]].radius_m
        for _ in range(PLACEMENT_TRY_BUDGET):
            x, y = rng.uniform(PLACEMENT_ZONE_M[:, 0], PLACEMENT_ZONE_M[:, 1])
            clear = all(
                np.hypot(x - q[1], y - q[2]) >= radius + env.assets.shapes[q[0][1]].radius_m + PLACEMENT_GAP_M
                for q in placed if q is not None
            )
            if clear:
                placed[k] = (items[k], float(x), float(y), float(rng.uniform(-np.pi, np.pi)))
                break
        else:
            return None
    return placed


def seeded_items(env, seed):
    """Seed the env as reset does and choose its task: the items whose layout reset then samples."""
    gymnasium.Env.reset(env, seed=seed)
    instruction, distractors = env._choose_task({})
    return [instruction.pick, instruction.place, *distractors]


def scene(env):
    """Item names and poses after reset (what the observation is rendered from)."""
    return [(item, *env.item_pose(item)) for item in env.items]


def assert_same_scene(a, b):
    (obs_a, scene_a), (obs_b, scene_b) = a, b
    assert obs_a.keys() == obs_b.keys()
    for key in obs_a:
        assert np.array_equal(obs_a[key], obs_b[key]), key
    assert [s[0] for s in scene_a] == [s[0] for s in scene_b]
    for (_, pos_a, quat_a), (_, pos_b, quat_b) in zip(scene_a, scene_b):
        assert np.array_equal(pos_a, pos_b) and np.array_equal(quat_a, quat_b)


def assert_no_overlap(env):
    for i, a in enumerate(env.items):
        for b in env.items[i + 1:]:
            gap = np.hypot(*(env.item_pose(a)[0][:2] - env.item_pose(b)[0][:2]))
            need = env.shape_info(a).radius_m + env.shape_info(b).radius_m + PLACEMENT_GAP_M
            assert gap >= need - SETTLE_DRIFT_TOLERANCE_M, (a, b)


@pytest.fixture(scope="module")
def envs():
    made = {n: PutInEnv(n_distractors=n, image_size=SMALL_IMAGE) for n in range(MAX_DISTRACTORS + 1)}
    yield made
    for e in made.values():
        e.close()


@pytest.mark.parametrize("n, seed", SEEDS_THAT_FAILED)
def test_seeds_that_failed_now_build_a_scene(envs, n, seed):
    obs, _ = envs[n].reset(seed=seed)
    assert envs[n].observation_space.contains(obs)
    assert len(envs[n].items) == TASK_ITEM_COUNT + n
    assert envs[n].layout_restarts >= 1
    assert_no_overlap(envs[n])


@pytest.mark.parametrize("seed", [0, 249])  # 249 needs a restart
def test_same_seed_same_scene_bit_for_bit(envs, seed):
    other = PutInEnv(n_distractors=4, image_size=SMALL_IMAGE)
    other.reset(seed=seed + 1)  # an episode before must not leak into the next one
    first = envs[4].reset(seed=seed)[0], scene(envs[4])
    again = other.reset(seed=seed)[0], scene(other)
    assert_same_scene(first, again)
    assert envs[4].layout_restarts == other.layout_restarts
    other.close()


@pytest.mark.parametrize("seed", sorted(RECORDED_LAYOUTS))
def test_working_seeds_keep_their_recorded_scene(envs, seed):
    env = envs[4]
    assert env._sample_layout(seeded_items(env, seed)) == RECORDED_LAYOUTS[seed]
    env.reset(seed=seed)
    assert env.layout_restarts == 0
    assert list(env.items) == [item for item, *_ in RECORDED_LAYOUTS[seed]]
    for item, x, y, yaw in RECORDED_LAYOUTS[seed]:
        pos, quat = env.item_pose(item)
        assert np.allclose(pos[:2], [x, y], atol=SETTLE_DRIFT_TOLERANCE_M)
        assert np.isclose(p.getEulerFromQuaternion(quat)[2], yaw, atol=SETTLE_YAW_TOLERANCE_RAD)


@pytest.mark.parametrize("n", range(MAX_DISTRACTORS + 1))
def test_first_attempt_is_the_original_sampler(envs, n):
    """Wherever the original sampler fit, the layout and the generator state after it are unchanged."""
    env, restarted = envs[n], []
    for seed in range(REFERENCE_SEED_COUNT):
        expected = original_sample_layout(env, seeded_items(env, seed))
        expected_state = env.np_random.bit_generator.state
        got = env._sample_layout(seeded_items(env, seed))
        if expected is None:
            restarted.append(seed)
            assert env.layout_restarts >= 1
            continue
        assert got == expected, seed
        assert env.np_random.bit_generator.state == expected_state, seed
        assert env.layout_restarts == 0
    assert restarted == [s for m, s in SEEDS_THAT_FAILED if m == n and s < REFERENCE_SEED_COUNT]


def test_largest_items_fit_on_the_grid():
    """The geometric guarantee: the grid holds an object, a container and the most distractors, all the largest."""
    largest_m = max(asset_library().shapes[shape].radius_m for _, shape in catalog.ITEMS)
    pitch_m = grid_pitch_m(largest_m)
    slots = grid_slots_m(pitch_m)
    assert len(slots) >= TASK_ITEM_COUNT + MAX_DISTRACTORS
    assert np.all((slots >= PLACEMENT_ZONE_M[:, 0]) & (slots <= PLACEMENT_ZONE_M[:, 1]))
    gaps = np.hypot(*(slots[:, None, :] - slots[None, :, :]).transpose(2, 0, 1))
    assert gaps[~np.eye(len(slots), dtype=bool)].min() >= pitch_m
    items = [("c", str(k)) for k in range(len(slots))]
    layout = grid_layout(items, pitch_m, np.random.default_rng(0))
    assert len({(x, y) for _, x, y, _ in layout}) == len(slots)


def test_the_hardest_scene_builds(envs):
    """Five pans and an L-shaped block: the rejection sampler nearly always fails, the grid fallback fits them."""
    env = envs[4]
    options = {"instruction": "put the red L-shaped block into the green pan",
               "distractors": ["pink pan", "yellow pan", "brown pan", "white pan"]}
    first = env.reset(seed=0, options=options)[0], scene(env)
    restarts = env.layout_restarts
    assert_no_overlap(env)
    again = env.reset(seed=0, options=options)[0], scene(env)
    assert_same_scene(first, again)
    assert env.layout_restarts == restarts
    on_grid = []
    for seed in range(GRID_SEARCH_SEED_COUNT):
        env.reset(seed=seed, options=options)
        assert_no_overlap(env)
        on_grid.append(env.layout_restarts == LAYOUT_RESTART_BUDGET + 1)
    assert any(on_grid), "the grid fallback is exercised"


SMALL_ZONE_M = np.array([[0.45, 0.55], [-0.2, 0.2]])  # holds two pans side by side, no more


def test_scenes_that_might_not_fit_are_refused_at_construction(monkeypatch):
    monkeypatch.setattr(env_module, "PLACEMENT_ZONE_M", SMALL_ZONE_M)
    refused = r"3 items \(1 distractors\) might not fit.*holds 2 of the largest.*valid: 0 to 0 distractors"
    with pytest.raises(ValueError, match=refused):
        PutInEnv(n_distractors=1, image_size=SMALL_IMAGE)
    env = PutInEnv(n_distractors=0, image_size=SMALL_IMAGE)
    with pytest.raises(ValueError, match="valid: 0 to 0 distractors"):
        env.reset(seed=0, options={"distractors": ["yellow bowl"]})
    obs, _ = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    env.close()


def test_grid_refuses_more_items_than_slots():
    with pytest.raises(ValueError, match="7 items do not fit on the 6 grid slots; valid: at most 6"):
        grid_layout([("c", str(k)) for k in range(7)], grid_pitch_m(0.143), np.random.default_rng(0))
