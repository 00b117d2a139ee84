"""Stage 1: the put-A-into-B simulator as a Gymnasium environment.

A UR5 with a suction cup stands at the near edge of a table. Each episode
places the object to move, the container, and some distractors at random
non-overlapping poses, and asks for one sentence of the template
"put the {color} {object} into the {color} {container}".

An action moves the suction tip to a pose (``pos``, ``rot``) by inverse
kinematics under position control, for at most ``move_step_budget`` physics
steps (never a wall-clock timeout: the same seed gives the same episode, bit
for bit, on any machine). With ``release=0`` the cup is on: it grips the first
item the tip touches and the move stops there. With ``release=1`` the cup is
off and drops what it holds at the end of the move.

Why one module of about 760 lines: stage 1 is one environment, and notebook 01 reads it top to
bottom in three parts, each needing the one before: the pure rules a student writes again (the
release rule, the success test, the layout), then the scene in pybullet (its bodies, the moves,
the grip), then :class:`PutInEnv`, the Gymnasium class, with its ground-truth queries
(:class:`SceneQueries`). Split, a reader of the class would chase its rules through three files.
"""

from __future__ import annotations

import contextlib
import math
import os
import re
from dataclasses import dataclass
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from labkit import catalog, geometry, tasks
from labkit.argcheck import is_int, positive_int, seed_int, shown
from labkit.assets import TABLE_X_RANGE_M, TABLE_Y_RANGE_M, AssetLibrary, ShapeInfo, asset_library
from labkit.catalog import Instruction, Item
from labkit.kinematics import HOME_JOINTS_RAD, ROBOT_BASE_POSE, inverse_kinematics


@contextlib.contextmanager
def _quiet_stderr():
    """Silence what pybullet's C code writes to stderr on import (its build banner)."""
    try:
        fd = os.dup(2)
    except OSError:  # no real stderr (some embedded interpreters)
        yield
        return
    with open(os.devnull, "w") as null:
        os.dup2(null.fileno(), 2)
        try:
            yield
        finally:
            os.dup2(fd, 2)
            os.close(fd)


with _quiet_stderr():
    import pybullet as p

#: Where actions may put the suction tip (metres, world frame): x, y, z ranges.
WORKSPACE_M = np.array([[0.25, 0.75], [-0.5, 0.5], [0.0, 0.4]])
#: Where item centres are placed at reset (inside the workspace, clear of its edges).
PLACEMENT_ZONE_M = np.array([[0.33, 0.67], [-0.38, 0.38]])
#: Gap kept between the footprints of two items at reset.
PLACEMENT_GAP_M = 0.015
#: Tries of the rejection sampler per item before that layout attempt is given up.
PLACEMENT_TRY_BUDGET = 200
#: Whole-layout restarts after the first attempt fails, before the grid fallback (a count, never a time).
LAYOUT_RESTART_BUDGET = 8
#: Most distractors per scene (the limit is labkit.tasks'; check_fits proves the table holds them).
MAX_DISTRACTORS = tasks.MAX_DISTRACTORS
#: The object to move and the container are in every scene, beside the distractors.
TASK_ITEM_COUNT = 2
#: The cameras' image size (height, width) in pixels unless asked otherwise: the paper's 128×256.
DEFAULT_IMAGE_SIZE_PX = (128, 256)
#: The smallest and the largest image side (height or width) in pixels the env renders.
IMAGE_SIDE_RANGE_PX = (16, 1024)

PHYSICS_HZ = 240
#: Joint speed of the straight-line joint-space motion of a move.
JOINT_SPEED_RAD_S = 2.0
#: A move has arrived when every joint is this close to its target.
JOINT_TOLERANCE_RAD = 2e-3
JOINT_FORCES_NM = (150.0, 150.0, 150.0, 28.0, 28.0, 28.0)
SUCTION_MAX_FORCE_N = 50.0
#: Physics steps that let the scene come to rest after reset and after a release.
SETTLE_STEPS = 48
#: An item whose height drops below this has left the table.
FELL_OFF_Z_M = -0.05
#: The tip pose is reported reached within these tolerances.
POS_TOLERANCE_M = 0.005

#: Pointing straight down, PyBullet (x, y, z, w) order: the natural tip orientation.
DOWN_QUAT_XYZW = np.array([1.0, 0.0, 0.0, 0.0])


@dataclass(frozen=True)
class Camera:
    """A pinhole camera: where it is, what it looks at, and its vertical field of view."""

    eye_m: tuple[float, float, float]
    target_m: tuple[float, float, float]
    up: tuple[float, float, float]
    fov_deg: float
    near_m: float = 0.05
    far_m: float = 4.0


#: Actions an episode may take before it is truncated (the oracle needs 4).
DEFAULT_ACTION_BUDGET = 8

#: Top-down, nearly orthographic: high up with a narrow field; the robot is at the image top.
TOP_CAMERA = Camera(eye_m=(0.5, 0.0, 1.6), target_m=(0.5, 0.0, 0.0), up=(-1.0, 0.0, 0.0), fov_deg=18.0)
#: Oblique, from the far side of the table looking back at the robot (like Ravens' front camera).
FRONT_CAMERA = Camera(eye_m=(1.15, 0.0, 0.55), target_m=(0.45, 0.0, 0.03), up=(0.0, 0.0, 1.0), fov_deg=36.0)
CAMERAS = {"top": TOP_CAMERA, "front": FRONT_CAMERA}


def camera_matrices(cam: Camera, image_size: tuple[int, int]) -> tuple[list[float], list[float]]:
    """pybullet's view and projection matrices of ``cam`` for (H, W) images: what the env renders
    with and what :func:`labkit.viz.world_to_pixels` projects with (plain geometry, no simulation)."""
    height, width = image_size
    view = p.computeViewMatrix(cam.eye_m, cam.target_m, cam.up)
    proj = p.computeProjectionMatrixFOV(cam.fov_deg, width / height, cam.near_m, cam.far_m)
    return view, proj

#: The renderer every image is made with (recorded with datasets: never mix renderers).
RENDERER = "tiny_renderer"


def plain_text(message: str) -> str:
    """A library message without terminal color codes (Gymnasium colors its warnings)."""
    return re.sub(r"\x1b\[[0-9;]*m", "", message).removeprefix("WARN: ")


class ActionError(ValueError):
    """An action the simulator refuses; the message says what is valid."""


def release_rule(release: int, held: Item | None, touched: Item | None) -> Item | None:
    """What the suction cup holds after an action: the rule :meth:`PutInEnv.step` follows.

    ``held`` is what it held before the action, ``touched`` the first other item the tip
    touches during the move (None if none). With ``release=1`` the cup is off: it grips
    nothing and drops what it held. With ``release=0`` it keeps what it holds, or grips
    what it touches.
    """
    if release:
        return None
    return held if held is not None else touched


#: How far (up or down) from the container's floor an object's base may rest and count as inside.
INSIDE_Z_TOLERANCE_M = 0.025


def validate_action(action: Any) -> tuple[np.ndarray, np.ndarray, bool]:
    """An action checked and made canonical: (pos clipped to the workspace, unit quaternion, release).

    Pure, like :func:`release_rule`: what :meth:`PutInEnv.step` accepts. Anything else raises
    :class:`ActionError` saying what is valid.
    """
    if not isinstance(action, dict) or set(action) != {"pos", "rot", "release"}:
        got = sorted(action) if isinstance(action, dict) else type(action).__name__
        raise ActionError(f"an action is a dict with keys 'pos', 'rot', 'release'; got {got}")
    pos = _action_vector(action["pos"], 3, "pos")
    low, high = WORKSPACE_M[:, 0], WORKSPACE_M[:, 1]
    if np.any(pos < low - 1e-6) or np.any(pos > high + 1e-6):
        ranges = ", ".join(f"{a} in [{lo:g}, {hi:g}]" for a, lo, hi in zip("xyz", low, high))
        raise ActionError(f"pos {np.round(pos, 4).tolist()} is outside the workspace ({ranges} metres)")
    quat = _action_vector(action["rot"], 4, "rot")
    norm = geometry.norm(quat)
    if norm < 1e-6:
        raise ActionError("rot is a zero quaternion; give (x, y, z, w) with a non-zero norm, e.g. (1, 0, 0, 0)")
    release = np.asarray(action["release"])
    if release.size != 1 or release.reshape(()).item() not in (0, 1):
        raise ActionError(f"release must be 0 (keep the cup on) or 1 (drop what it holds), got {action['release']!r}")
    return np.clip(pos, low, high), quat / norm, bool(release.reshape(()).item())


def _action_vector(value: Any, size: int, name: str) -> np.ndarray:
    try:
        vec = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise ActionError(f"{name} must be {size} numbers, got {value!r}") from None
    if vec.size != size:
        raise ActionError(f"{name} must be {size} numbers, got {vec.size}")
    if not np.all(np.isfinite(vec)):
        raise ActionError(f"{name} must be finite, got {vec.tolist()}")
    return vec


def to_container_frame(obj_pos: np.ndarray, container_pos: np.ndarray, container_quat: np.ndarray) -> np.ndarray:
    """An object's base point seen from the container: x, y along its sides, z up from its base."""
    rot = np.array(p.getMatrixFromQuaternion(container_quat)).reshape(3, 3)
    return geometry.matmul(rot.T, np.asarray(obj_pos, dtype=float) - np.asarray(container_pos, dtype=float))


def rests_inside(local_pos: np.ndarray, inner_half_extent_m: tuple[float, float], floor_m: float,
                 z_tolerance_m: float = INSIDE_Z_TOLERANCE_M) -> bool:
    """The success test in the container's frame: over the inner region, at floor height."""
    x, y, z = local_pos
    hx, hy = inner_half_extent_m
    return bool(abs(x) <= hx and abs(y) <= hy and abs(z - floor_m) <= z_tolerance_m)


def placed_inside(obj_pos: np.ndarray, container_pos: np.ndarray, container_quat: np.ndarray,
                  container: ShapeInfo) -> bool:
    """Whether an object whose base is at ``obj_pos`` rests inside (or on) a container."""
    local = to_container_frame(obj_pos, container_pos, container_quat)
    return rests_inside(local, container.inner_half_extent_m, container.floor_m)


#: One item's place at reset: the item, its centre x, y (metres) and its yaw (radians).
Placement = tuple[Item, float, float, float]


def rejection_layout(items: list[Item], radii_m: list[float], rng: np.random.Generator) -> list[Placement] | None:
    """One attempt of the rejection sampler, largest item first; None when an item finds no free spot.

    Every stored dataset was built by this attempt alone: it must keep drawing from ``rng`` exactly
    as it always has, so that each seed whose first attempt fits keeps its scene bit for bit.
    """
    order = sorted(range(len(items)), key=lambda k: -radii_m[k])
    placed: list[Placement | None] = [None] * len(items)
    for k in order:
        for _ in range(PLACEMENT_TRY_BUDGET):
            x, y = rng.uniform(PLACEMENT_ZONE_M[:, 0], PLACEMENT_ZONE_M[:, 1])
            clear = all(
                geometry.norm((x - q[1], y - q[2])) >= radii_m[k] + radii_m[j] + PLACEMENT_GAP_M
                for j, q in enumerate(placed) if q is not None
            )
            if clear:
                placed[k] = (items[k], float(x), float(y), float(rng.uniform(-np.pi, np.pi)))
                break
        else:
            return None
    return placed  # type: ignore[return-value]


def grid_slots_m(pitch_m: float) -> np.ndarray:
    """Centres (x, y metres) of the densest grid over :data:`PLACEMENT_ZONE_M` with slots ``pitch_m`` apart or more.

    Any items whose radii sum with :data:`PLACEMENT_GAP_M` to at most ``pitch_m`` fit on distinct slots: the
    geometric guarantee behind the grid fallback and the check at construction.
    """
    axes = []
    for low, high in PLACEMENT_ZONE_M:
        count = int(np.floor((high - low) / pitch_m)) + 1
        axes.append(np.linspace(low, high, count) if count > 1 else np.array([(low + high) / 2]))
    xs, ys = np.meshgrid(*axes, indexing="ij")
    return np.column_stack([xs.ravel(), ys.ravel()])


def grid_pitch_m(largest_radius_m: float) -> float:
    """Slot spacing at which two of the largest items, each on its own slot, keep :data:`PLACEMENT_GAP_M` apart."""
    return 2 * largest_radius_m + PLACEMENT_GAP_M


def grid_layout(items: list[Item], pitch_m: float, rng: np.random.Generator) -> list[Placement]:
    """Items on distinct, randomly chosen grid slots with random yaws: the layout that always fits."""
    slots = grid_slots_m(pitch_m)
    if len(items) > len(slots):
        raise ValueError(f"{len(items)} items do not fit on the {len(slots)} grid slots; "
                         f"valid: at most {len(slots)} items")
    chosen = rng.permutation(len(slots))[: len(items)]
    return [(item, float(slots[s, 0]), float(slots[s, 1]), float(rng.uniform(-np.pi, np.pi)))
            for item, s in zip(items, chosen)]


def render_item(item: Item, size_px: int = 96) -> np.ndarray:
    """A close-up RGB portrait of one catalog item alone on the table (for galleries)."""
    lib = asset_library()
    client = p.connect(p.DIRECT)
    try:
        p.loadURDF(str(lib.table_urdf), useFixedBase=True, physicsClientId=client)
        p.loadURDF(str(lib.item_urdf(*item)), [0.5, 0.0, 0.0], physicsClientId=client)
        shape = lib.shapes[item[1]]
        reach = 2.6 * shape.radius_m + 0.03  # the camera backs off with the item's size
        view = p.computeViewMatrix((0.5 + reach, 0.0, 0.8 * reach), (0.5, 0.0, shape.height_m / 2), (0, 0, 1),
                                   physicsClientId=client)
        proj = p.computeProjectionMatrixFOV(40.0, 1.0, 0.05, 2.0, physicsClientId=client)
        _, _, rgba, _, _ = p.getCameraImage(size_px, size_px, view, proj, shadow=0, lightDirection=(0.4, -0.3, 1.0),
                                            renderer=p.ER_TINY_RENDERER, physicsClientId=client)
    finally:
        p.disconnect(physicsClientId=client)
    return np.asarray(rgba, dtype=np.uint8).reshape(size_px, size_px, 4)[:, :, :3].copy()


def env_spaces(image_size: tuple[int, int]) -> tuple[spaces.Dict, spaces.Dict]:
    """The observation and action spaces of :class:`PutInEnv` at ``image_size`` (H, W)."""
    height, width = image_size
    image = spaces.Box(0, 255, (height, width, 3), np.uint8)
    mask = spaces.Box(0, catalog.NUM_SEMANTIC_IDS - 1, (height, width), np.uint8)
    observation = spaces.Dict({"rgb_top": image, "rgb_front": image, "seg_top": mask, "seg_front": mask,
                               "ee_state": spaces.Box(0.0, 1.0, (2,), np.float32)})
    low, high = WORKSPACE_M[:, 0].astype(np.float32), WORKSPACE_M[:, 1].astype(np.float32)
    action = spaces.Dict({"pos": spaces.Box(low, high, (3,), np.float32), "rot": spaces.Box(-1.0, 1.0, (4,), np.float32),
                          "release": spaces.Discrete(2)})
    return observation, action


def _check_env_settings(image_size: Any, action_budget: Any, move_step_budget: Any, render_mode: Any) -> None:
    """Refuse, with what is valid, an env setting :class:`PutInEnv` cannot run with."""
    low, high = IMAGE_SIDE_RANGE_PX
    if not (isinstance(image_size, (tuple, list)) and len(image_size) == 2
            and all(is_int(side) and low <= side <= high for side in image_size)):
        raise ValueError(f"image_size is (height, width), each {low}..{high} pixels, got {shown(image_size)}")
    if render_mode not in (None, "rgb_array"):
        raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
    for name, value in (("action_budget", action_budget), ("move_step_budget", move_step_budget)):
        positive_int(value, f"{name} (a count, never a time)")


def sample_layout(items: list[Item], radii_m: list[float], grid_pitch_m_: float,
                  rng: np.random.Generator) -> tuple[list[Placement], int]:
    """Non-overlapping (x, y, yaw) for each item, drawn from ``rng``; always succeeds. Returns (layout, restarts).

    The first attempt is the original rejection sampler, so every seed that ever built a scene builds
    the same one. When an item finds no free spot the whole layout restarts, continuing the same
    generator (the scene still follows from the seed alone), at most :data:`LAYOUT_RESTART_BUDGET`
    times; then the items take distinct slots of a grid that holds them for sure.
    """
    for restart in range(LAYOUT_RESTART_BUDGET + 1):
        layout = rejection_layout(items, radii_m, rng)
        if layout is not None:
            return layout, restart
    return grid_layout(items, grid_pitch_m_, rng), LAYOUT_RESTART_BUDGET + 1


def parse_item(name: str) -> Item:
    """``"yellow bowl"`` → ("yellow", "bowl"): a catalog item by name, any case."""
    for item in catalog.ITEMS:
        if name.strip().lower() == f"{item[0]} {item[1]}".lower():
            return item
    raise ValueError(f"unknown item {name!r}; an item is '<color> <shape>' from labkit.catalog.ITEMS, e.g. 'yellow bowl'")


# --------------------------------------------------------------------------- the scene in pybullet


@dataclass(frozen=True)
class SceneBodies:
    """The pybullet bodies of one episode's scene, and the map from body ids to semantic ids."""

    robot: int
    tip_link: int
    items: dict[Item, int]
    seg_lut: np.ndarray  # body id + 1 -> semantic id (background 0 for the table and the void)


def build_scene(client: int, assets: AssetLibrary, layout: list[Placement]) -> SceneBodies:
    """A fresh simulation on ``client``: table, robot at home, and each item of ``layout`` at its pose."""
    c = client
    p.resetSimulation(physicsClientId=c)
    p.setPhysicsEngineParameter(
        fixedTimeStep=1.0 / PHYSICS_HZ, deterministicOverlappingPairs=1, numSolverIterations=50, physicsClientId=c
    )
    p.setGravity(0, 0, -9.81, physicsClientId=c)
    p.loadURDF(str(assets.table_urdf), useFixedBase=True, physicsClientId=c)
    base_quat = p.getQuaternionFromEuler([0, 0, math.atan2(ROBOT_BASE_POSE[1, 0], ROBOT_BASE_POSE[0, 0])])
    robot = p.loadURDF(str(assets.robot_urdf), ROBOT_BASE_POSE[:3, 3], base_quat, useFixedBase=True, physicsClientId=c)
    items = {}
    for item, x, y, yaw in layout:
        quat = p.getQuaternionFromEuler([0, 0, yaw])
        items[item] = p.loadURDF(str(assets.item_urdf(*item)), [x, y, 0.0], quat, physicsClientId=c)
    tip_link = p.getNumJoints(robot, physicsClientId=c) - 1
    for j, q in enumerate(HOME_JOINTS_RAD):
        p.resetJointState(robot, j, q, physicsClientId=c)
    set_joint_targets(c, robot, HOME_JOINTS_RAD)
    lut = np.zeros(max(items.values()) + 2, dtype=np.uint8)
    lut[robot + 1] = catalog.ROBOT_ID
    for item, body in items.items():
        lut[body + 1] = catalog.semantic_id(item)
    return SceneBodies(robot=robot, tip_link=tip_link, items=items, seg_lut=lut)


def set_joint_targets(client: int, robot: int, joints: np.ndarray) -> None:
    """Position-control targets for the arm's six joints, at :data:`JOINT_FORCES_NM`."""
    p.setJointMotorControlArray(
        robot, list(range(6)), p.POSITION_CONTROL, targetPositions=list(joints),
        forces=list(JOINT_FORCES_NM), physicsClientId=client,
    )


def joint_positions(client: int, robot: int) -> np.ndarray:
    """The arm's six joint angles (radians)."""
    return np.array([s[0] for s in p.getJointStates(robot, range(6), physicsClientId=client)])


def move_joints(client: int, robot: int, target: np.ndarray, step_budget: int,
                grip: Callable[[], bool] | None = None) -> int:
    """Straight line in joint space at :data:`JOINT_SPEED_RAD_S`; returns the physics steps used.

    It ends when every joint is within :data:`JOINT_TOLERANCE_RAD` of ``target``, after ``step_budget``
    steps (never a time), or when ``grip()``, asked after each step, grips something: the arm
    then holds still where it is.
    """
    start = joint_positions(client, robot)
    ramp_steps = max(1, int(np.ceil(np.max(np.abs(target - start)) / JOINT_SPEED_RAD_S * PHYSICS_HZ)))
    for step in range(1, step_budget + 1):
        set_joint_targets(client, robot, start + (target - start) * min(1.0, step / ramp_steps))
        p.stepSimulation(physicsClientId=client)
        if grip is not None and grip():
            set_joint_targets(client, robot, joint_positions(client, robot))
            return step
        if step >= ramp_steps and np.max(np.abs(joint_positions(client, robot) - target)) < JOINT_TOLERANCE_RAD:
            return step
    return step_budget


def attach_touched(client: int, robot: int, tip_link: int, bodies: set[int]) -> tuple[int, int] | None:
    """Suction: attach the body the tip touches deepest with a fixed constraint; (body, constraint), or None.

    Ties of depth go to the lower body id. The constraint's force is :data:`SUCTION_MAX_FORCE_N`.
    """
    contacts = [(pt[8], pt[2]) for pt in p.getContactPoints(bodyA=robot, linkIndexA=tip_link, physicsClientId=client)
                if pt[2] in bodies]
    if not contacts:
        return None
    _, body = min(contacts)  # smallest signed distance = deepest contact; ties by body id
    tip_pos, tip_quat = p.getLinkState(robot, tip_link, physicsClientId=client)[4:6]
    body_pos, body_quat = p.getBasePositionAndOrientation(body, physicsClientId=client)
    inv_pos, inv_quat = p.invertTransform(tip_pos, tip_quat)
    rel_pos, rel_quat = p.multiplyTransforms(inv_pos, inv_quat, body_pos, body_quat)
    constraint = p.createConstraint(robot, tip_link, body, -1, p.JOINT_FIXED, (0, 0, 0), rel_pos, (0, 0, 0),
                                    rel_quat, physicsClientId=client)
    p.changeConstraint(constraint, maxForce=SUCTION_MAX_FORCE_N, physicsClientId=client)
    return body, constraint


def item_left_table(client: int, items: dict[Item, int]) -> str | None:
    """Which item left the table (fell below :data:`FELL_OFF_Z_M`, or off an edge below its top), if any."""
    for item, body in items.items():
        (x, y, z), _ = p.getBasePositionAndOrientation(body, physicsClientId=client)
        off_edge = not (TABLE_X_RANGE_M[0] <= x <= TABLE_X_RANGE_M[1] and TABLE_Y_RANGE_M[0] <= y <= TABLE_Y_RANGE_M[1])
        if z < FELL_OFF_Z_M or (off_edge and z < 0.0):
            return f"the {item[0]} {item[1]} left the table"
    return None


def check_fits(n_distractors: int, grid_pitch_m_: float) -> None:
    """Refuse, before any scene is built, a distractor count whose scene might not fit on the table.

    Fitting is proved, not hoped for: the grid of :func:`grid_slots_m` (slots ``grid_pitch_m_`` apart)
    holds that many of the largest items.
    """
    capacity = len(grid_slots_m(grid_pitch_m_))
    if TASK_ITEM_COUNT + n_distractors > capacity:
        raise ValueError(
            f"scenes of {TASK_ITEM_COUNT + n_distractors} items ({n_distractors} distractors) might not fit: the "
            f"placement zone surely holds {capacity} of the largest items, the object and container included; "
            f"valid: 0 to {capacity - TASK_ITEM_COUNT} distractors"
        )


class SceneQueries:
    """What the oracle, the checks and the notebooks read of the current scene: its ground truth.

    Apart from :class:`PutInEnv` so that the environment's class reads as the Gymnasium API and the
    scene it builds; these only look. They read what :class:`PutInEnv` keeps: its physics client
    (``_client``), the robot and its tip link, the items' bodies, the held body, the episode's
    instruction and sentence, its action count and layout restarts, and the asset library.
    """

    @property
    def instruction(self) -> Instruction:
        """The current episode's parsed instruction."""
        if self._instruction is None:
            raise RuntimeError("call reset() first")
        return self._instruction

    @property
    def sentence(self) -> str:
        """The current episode's instruction in the words it was given (what a policy reads)."""
        return self._sentence

    def item_pose(self, item: Item) -> tuple[np.ndarray, np.ndarray]:
        """World position and (x, y, z, w) orientation of an item's base."""
        pos, quat = p.getBasePositionAndOrientation(self._items[tuple(item)], physicsClientId=self._client)
        return np.array(pos), np.array(quat)

    def shape_info(self, item: Item) -> ShapeInfo:
        """Geometry facts of an item's shape (footprint, height, grasp point…)."""
        return self.assets.shapes[item[1]]

    @property
    def items(self) -> tuple[Item, ...]:
        """The items in the scene: the object, the container, then the distractors."""
        return tuple(self._items)

    @property
    def layout_restarts(self) -> int:
        """Restarts the last reset's layout needed: 0 when the first attempt fit (nearly every seed),
        ``LAYOUT_RESTART_BUDGET + 1`` when it fell back to the grid."""
        return self._layout_restarts

    @property
    def actions_taken(self) -> int:
        """Actions stepped since the last reset."""
        return self._action_count

    @property
    def holding(self) -> Item | None:
        """The item the suction cup holds, if any."""
        for item, body in self._items.items():
            if body == self._held:
                return item
        return None

    def is_success(self) -> bool:
        """``f_eval``: the named object rests released inside the named container."""
        pick, place = self.instruction.pick, self.instruction.place
        if self.holding == pick:
            return False
        obj_pos, _ = self.item_pose(pick)
        box_pos, box_quat = self.item_pose(place)
        return placed_inside(obj_pos, box_pos, box_quat, self.shape_info(place))

    def grasp_point(self, item: Item) -> np.ndarray:
        """World point on the item's top face where suction finds material."""
        pos, quat = self.item_pose(item)
        info = self.shape_info(item)
        rot = np.array(p.getMatrixFromQuaternion(quat)).reshape(3, 3)
        return pos + geometry.matmul(rot, np.array([*info.grasp_offset_m, info.height_m]))

    def drop_point(self, container: Item, held: Item, clearance_m: float = 0.02) -> np.ndarray:
        """Where the tip releases ``held`` so it falls ``clearance_m`` onto the container's floor."""
        pos, _ = self.item_pose(container)
        return pos + np.array([0.0, 0.0, self.shape_info(container).floor_m + self.shape_info(held).height_m + clearance_m])

    def tip_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """World position and orientation of the suction tip."""
        state = p.getLinkState(self._robot, self._tip_link, physicsClientId=self._client)
        return np.array(state[4]), np.array(state[5])


class PutInEnv(SceneQueries, gym.Env):
    """The "put the {color} {object} into the {color} {container}" task.

    Observation (``Dict``): ``rgb_top``, ``rgb_front`` (uint8 H×W×3),
    ``seg_top``, ``seg_front`` (uint8 H×W semantic ids, see
    :func:`labkit.catalog.item_name`), ``ee_state`` ([1, 0] empty, [0, 1] holding).
    Action (``Dict``): ``pos`` (x, y, z metres, inside :data:`WORKSPACE_M`),
    ``rot`` (quaternion x, y, z, w; normalized here), ``release`` (0 or 1).

    What each episode asks (:mod:`labkit.tasks`): ``n_distractors`` (a count, or a ``(low, high)``
    range drawn per episode), ``distractor_sampler`` ("random", "lookalike", "mixed"), ``wording``
    ("template", "seen", "held-out") and ``split`` (which object × container pairs, see
    :data:`labkit.tasks.SPLITS`), or all four as one ``task`` (:class:`labkit.tasks.Task`, not both);
    ``env.task`` is the Task they make. ``info["instruction"]`` is the sentence as said.

    The ground truth the oracle reads (poses, what the cup holds, ``f_eval``) is
    :class:`SceneQueries`'; the physics pieces are this module's functions.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 4}

    def __init__(
        self,
        n_distractors: int | tuple[int, int] | None = None,
        image_size: tuple[int, int] = DEFAULT_IMAGE_SIZE_PX,
        action_budget: int = DEFAULT_ACTION_BUDGET,
        move_step_budget: int = 480,
        render_mode: str | None = None,
        distractor_sampler: str | None = None,
        wording: str | None = None,
        split: str | None = None,
        task: tasks.Task | None = None,
    ) -> None:
        # the four task settings (None: the default, 1, "random", "template", "all") or a whole task
        self.task = tasks.resolve_task(task, n_distractors=n_distractors, distractor_sampler=distractor_sampler,
                                       wording=wording, split=split)
        _check_env_settings(image_size, action_budget, move_step_budget, render_mode)
        height, width = image_size
        self.n_distractors = self.task.n_distractors  # a count, or a (low, high) range drawn per episode
        self.distractor_sampler, self.wording, self.split = self.task.distractor_sampler, self.task.wording, self.task.split
        self.image_size = (int(height), int(width))
        self.action_budget = int(action_budget)
        self.move_step_budget = int(move_step_budget)
        self.render_mode = render_mode
        self.assets: AssetLibrary = asset_library()
        self._grid_pitch_m = grid_pitch_m(max(self.assets.shapes[shape].radius_m for _, shape in catalog.ITEMS))
        check_fits(self.task.distractor_range[1], self._grid_pitch_m)
        self._layout_restarts = 0

        self.observation_space, self.action_space = env_spaces(self.image_size)
        self._client = p.connect(p.DIRECT)
        self._views = {name: camera_matrices(cam, self.image_size) for name, cam in CAMERAS.items()}
        self._robot = -1
        self._tip_link = -1
        self._items: dict[Item, int] = {}
        self._seg_lut = np.zeros(1, dtype=np.uint8)
        self._held: int | None = None  # the body on the suction cup
        self._constraint: int | None = None  # the constraint that holds it there
        self._instruction: Instruction | None = None
        self._sentence = ""
        self._action_count = 0
        self._last_obs: dict[str, np.ndarray] | None = None

    # ----------------------------------------------------------------- Gymnasium API

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """Build a new scene; ``options`` may hold ``instruction`` (in any wording) and ``distractors``.

        Without an ``instruction`` the task, the distractors and the wording are drawn from the seed as
        ``n_distractors``, ``distractor_sampler``, ``wording`` and ``split`` say (:mod:`labkit.tasks`).
        """
        if seed is not None:
            seed = seed_int(seed)  # gymnasium's own refusal is not a ValueError and names no range
        if options is not None and not isinstance(options, dict):
            raise ValueError(f"reset options are a dict ('instruction', 'distractors'), got {type(options).__name__}")
        super().reset(seed=seed)
        options = dict(options or {})
        unknown = set(options) - {"instruction", "distractors"}
        if unknown:
            raise ValueError(f"unknown reset option(s) {sorted(unknown)}; valid: 'instruction', 'distractors'")
        instruction, distractors = self._choose_task(options)
        layout = self._sample_layout([instruction.pick, instruction.place, *distractors])
        self._build_scene(layout)
        self._instruction = instruction
        # drawn last, so a seed builds the same scene whatever the wording
        self._sentence = (str(options["instruction"]) if "instruction" in options
                          else tasks.say(instruction, tasks.choose_wording(self.wording, self.np_random)))
        self._action_count = 0
        self._held, self._constraint = None, None
        self._settle()
        obs = self._observe()
        return obs, self._info(success=False, failure=None, reached=True, pos_error_m=0.0, steps=0)

    def step(self, action: dict[str, Any]):
        """Move the tip to ``action['pos'], action['rot']``; release if asked.

        ``info`` holds ``instruction``, ``success`` (``f_eval``), ``failure``
        (why the episode failed early, else None), ``holding`` (the item on the
        cup, else None), ``reached`` (the tip ended within :data:`POS_TOLERANCE_M`
        of ``pos``, or gripped on the way), ``pos_error_m``, ``physics_steps``
        used by this action and ``actions`` taken so far.
        """
        if self._instruction is None:
            raise RuntimeError("call reset() before step()")
        pos, quat, release = validate_action(action)
        self._action_count += 1
        ik = inverse_kinematics(pos, quat, start=self._joint_positions())
        steps = self._move(ik.joints, suction_on=not release)
        if release and self._held is not None:
            p.removeConstraint(self._constraint, physicsClientId=self._client)
            self._held, self._constraint = None, None
        if release:
            self._settle()
            steps += SETTLE_STEPS
        tip = np.array(p.getLinkState(self._robot, self._tip_link, physicsClientId=self._client)[4])
        pos_error = geometry.norm(tip - pos)
        failure = self._left_table()
        success = failure is None and self.is_success()
        terminated = success or failure is not None
        truncated = not terminated and self._action_count >= self.action_budget
        obs = self._observe()
        info = self._info(success, failure, reached=pos_error <= POS_TOLERANCE_M or self._held is not None,
                          pos_error_m=pos_error, steps=steps)
        return obs, float(success), terminated, truncated, info

    def render(self) -> np.ndarray | None:
        """The front view of the latest observation (``render_mode="rgb_array"``)."""
        if self.render_mode != "rgb_array" or self._last_obs is None:
            return None
        return self._last_obs["rgb_front"].copy()

    def close(self) -> None:
        """Disconnect the physics client (safe to call twice)."""
        if getattr(self, "_client", None) is not None:
            with contextlib.suppress(Exception):
                p.disconnect(physicsClientId=self._client)
            self._client = None
        super().close()

    # ----------------------------------------------------------------- scene

    def _choose_task(self, options: dict[str, Any]) -> tuple[Instruction, list[Item]]:
        rng = self.np_random
        if "instruction" in options:
            instruction = catalog.parse_instruction(options["instruction"])
        else:
            instruction = tasks.choose_instruction(self.split, rng)
        if "distractors" not in options:
            count = tasks.distractor_count(self.n_distractors, rng)
            return instruction, tasks.choose_distractors(instruction, count, self.distractor_sampler, self.split, rng)
        taken = [instruction.pick, instruction.place]
        distractors = [parse_item(name) for name in options["distractors"]]
        if len(distractors) > MAX_DISTRACTORS:
            raise ValueError(f"at most {MAX_DISTRACTORS} distractors fit on the table, got {len(distractors)}")
        check_fits(len(distractors), self._grid_pitch_m)
        for item in distractors:
            if item in taken:
                raise ValueError(f"{' '.join(item)!r} is named twice: each item appears at most once in a scene")
            taken.append(item)
        return instruction, distractors

    def _sample_layout(self, items: list[Item]) -> list[Placement]:
        radii_m = [self.assets.shapes[shape].radius_m for _, shape in items]
        layout, self._layout_restarts = sample_layout(items, radii_m, self._grid_pitch_m, self.np_random)
        return layout

    def _build_scene(self, layout: list[Placement]) -> None:
        scene = build_scene(self._client, self.assets, layout)
        self._robot, self._tip_link, self._items, self._seg_lut = scene.robot, scene.tip_link, scene.items, scene.seg_lut

    def _joint_positions(self) -> np.ndarray:
        return joint_positions(self._client, self._robot)

    def _settle(self) -> None:
        for _ in range(SETTLE_STEPS):
            p.stepSimulation(physicsClientId=self._client)

    def _move(self, target: np.ndarray, suction_on: bool) -> int:
        """Straight line in joint space; an empty cup that is on grips what the tip touches on the way."""
        grip = self._grip if suction_on and self._held is None else None
        return move_joints(self._client, self._robot, target, self.move_step_budget, grip)

    def _grip(self) -> bool:
        """Attach the item the tip touches deepest, if any (see :func:`attach_touched`)."""
        attached = attach_touched(self._client, self._robot, self._tip_link, set(self._items.values()))
        if attached is None:
            return False
        self._held, self._constraint = attached
        return True

    def _left_table(self) -> str | None:
        return item_left_table(self._client, self._items)

    # ----------------------------------------------------------------- observation

    def render_view(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """RGB (uint8 H×W×3) and semantic mask (uint8 H×W) from camera ``name``."""
        height, width = self.image_size
        view, proj = self._views[name]
        _, _, rgba, _, seg = p.getCameraImage(
            width, height, view, proj, shadow=0, lightDirection=(0.4, -0.3, 1.0),
            renderer=p.ER_TINY_RENDERER, physicsClientId=self._client,
        )
        rgb = np.asarray(rgba, dtype=np.uint8).reshape(height, width, 4)[:, :, :3].copy()
        seg = np.asarray(seg).reshape(height, width)
        return rgb, self._seg_lut[np.clip(seg + 1, 0, len(self._seg_lut) - 1)]

    def _observe(self) -> dict[str, np.ndarray]:
        obs: dict[str, np.ndarray] = {}
        for name in ("top", "front"):
            obs[f"rgb_{name}"], obs[f"seg_{name}"] = self.render_view(name)
        obs["ee_state"] = np.array([0.0, 1.0] if self._held is not None else [1.0, 0.0], dtype=np.float32)
        self._last_obs = obs
        return obs

    def _info(self, success: bool, failure: str | None, reached: bool, pos_error_m: float, steps: int) -> dict[str, Any]:
        return {
            "instruction": self._sentence,
            "success": bool(success),
            "failure": failure,
            "holding": None if self.holding is None else " ".join(self.holding),
            "reached": bool(reached),
            "pos_error_m": float(pos_error_m),
            "physics_steps": int(steps),
            "actions": int(self._action_count),
        }
