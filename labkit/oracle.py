"""Stage 2: the scripted expert that demonstrations come from (paper §4).

The oracle cheats on purpose: it reads the true poses of the items from the
simulator, then emits exactly the action type the learned policy will emit.
Four actions make an episode (five observations):

1. above the object's grasp point,
2. down onto it, aiming below its top but not into the table (the cup grips on contact and the
   move stops there),
3. above the container,
4. down into the container, releasing.

Gaussian noise on every waypoint makes it stochastic, as the paper's oracle is,
so demonstrations cover a little more than one exact path.
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import numpy as np

from labkit.env import PutInEnv
from labkit.rollouts import ACTIONS_PER_EPISODE, rollout  # notebooks 02, 03, 05 read oracle.ACTIONS_PER_EPISODE
from labkit.tasks import Task

#: Height above the grasp and drop points of the approach waypoints.
APPROACH_HEIGHT_M = 0.1
#: How far below the grasp point the descent aims, never below the table top (contact stops it
#: earlier). 40 mm, not a few: a learned policy that aims a little too high still touches the object
#: (session 4: too-high descents were 3 of 7 failures of a notebook-scale policy at 15 mm).
PRESS_DEPTH_M = 0.04
#: The table top: no target is below it (the workspace's lowest z).
TABLE_TOP_Z_M = 0.0
#: Standard deviation of the noise on waypoint x and y, and on z.
XY_NOISE_M = 0.003
Z_NOISE_M = 0.003
#: Standard deviation of the yaw noise on the (otherwise straight down) tip orientation.
YAW_NOISE_RAD = 0.05
#: What each of the four actions does, for captions and printouts.
STEP_NAMES = ("above the object", "down onto it", "above the container", "into it, release")
#: Success the oracle must reach (SPEC, issue 3), by number of distractors.
REQUIRED_SUCCESS = {1: 0.97, 3: 0.90}
#: Seeded episodes for a quick success-rate estimate (notebook 02, about 10 s); tests use 100.
QUICK_EPISODES = 40


def yaw_quat(yaw_rad: float) -> np.ndarray:
    """The tip pointing straight down, turned ``yaw_rad`` about the vertical (x, y, z, w)."""
    # a turn about world z composed with the half turn about x that points the tip down
    return np.array([math.cos(yaw_rad / 2.0), math.sin(yaw_rad / 2.0), 0.0, 0.0])


class Oracle:
    """A stochastic scripted expert for :class:`labkit.PutInEnv`.

    ``act(obs, info)`` returns the next action of the four-step script; the
    step is read from ``info["actions"]`` (the env counts actions), so one
    oracle can follow any number of episodes. ``seed`` fixes its noise.
    """

    def __init__(self, env: gym.Env, seed: int | None = None) -> None:
        self.env: PutInEnv = env.unwrapped  # type: ignore[assignment]
        if not isinstance(self.env, PutInEnv):
            raise TypeError(f"the oracle drives a labkit PutInEnv, got {type(self.env).__name__}")
        self.rng = np.random.default_rng(seed)

    def _noisy(self, point: np.ndarray) -> np.ndarray:
        noise = self.rng.normal(0.0, [XY_NOISE_M, XY_NOISE_M, Z_NOISE_M])
        return point + noise

    def act(self, obs: dict[str, np.ndarray] | None = None, info: dict[str, Any] | None = None) -> dict[str, Any]:
        """The next action: ``{"pos", "rot", "release"}`` for the current episode."""
        env = self.env
        step = env.actions_taken if info is None else int(info["actions"])
        target, release = waypoint(env, step)
        target = self._noisy(target)
        if step == 1:
            target[2] = max(target[2], TABLE_TOP_Z_M)
        low, high = env.action_space["pos"].low, env.action_space["pos"].high
        return {
            "pos": np.clip(target, low, high).astype(np.float32),
            "rot": yaw_quat(float(self.rng.normal(0.0, YAW_NOISE_RAD))).astype(np.float32),
            "release": release,
        }


def waypoint(env: PutInEnv, step: int) -> tuple[np.ndarray, int]:
    """The noiseless tip target (metres, world frame) of action ``step`` and its release flag.

    Read from the true poses at the moment of the call, so the plan follows an object that
    moved (the drop point is computed once the object hangs from the cup). Steps past the
    fourth repeat the release.
    """
    if step < 0:
        raise ValueError(f"step counts actions from 0, got {step}")
    env = env.unwrapped  # type: ignore[assignment]
    pick, place = env.instruction.pick, env.instruction.place
    up = np.array([0.0, 0.0, APPROACH_HEIGHT_M])
    if step == 0:
        return env.grasp_point(pick) + up, 0
    if step == 1:
        press = env.grasp_point(pick) - [0.0, 0.0, PRESS_DEPTH_M]
        press[2] = max(press[2], TABLE_TOP_Z_M)  # never into the table
        return press, 0
    if step == 2:
        return env.drop_point(place, pick) + up, 0
    return env.drop_point(place, pick), 1


#: Whether the script has the named object on the cup before each of its actions (by
#: :data:`STEP_NAMES`): not before "above the object" and "down onto it", yes before "above the
#: container" and "into it, release".
HOLDS_OBJECT_BEFORE = (False, False, True, True)


def follows_plan(env: PutInEnv, step: int) -> bool:
    """Whether ``env`` is in a state the oracle's script reaches before action ``step`` (0-based).

    The script's state is what the cup holds (:data:`HOLDS_OBJECT_BEFORE`): nothing before the
    two pick moves, the named object before the two place moves. Past the fourth action the script
    has ended: False. Only where this holds is :func:`waypoint` (which counts actions) the target
    the oracle would aim at in that state: after a missed grip, its "above the container" is not.
    """
    if step < 0:
        raise ValueError(f"step counts actions from 0, got {step}")
    if step >= len(HOLDS_OBJECT_BEFORE):
        return False
    env = env.unwrapped  # type: ignore[assignment]
    holding = env.holding
    return holding == env.instruction.pick if HOLDS_OBJECT_BEFORE[step] else holding is None


def describe_action(action: dict[str, Any]) -> str:
    """One line for people: the tip target in metres, its yaw in degrees, and the release flag."""
    x, y, z = np.asarray(action["pos"], dtype=float)
    rot = np.asarray(action["rot"], dtype=float)
    yaw_deg = math.degrees(2.0 * math.atan2(rot[1], rot[0]))  # the oracle's tips point down (yaw_quat)
    return f"pos ({x:.3f}, {y:.3f}, {z:.3f}) m, yaw {yaw_deg:+.1f} deg, release {int(action['release'])}"


def run_episode(env: gym.Env, seed: int, oracle: Oracle | None = None, options: dict[str, Any] | None = None):
    """Roll the oracle out for one episode; returns ``(observations, actions, infos)``.

    The scene and (unless an ``oracle`` is given) the oracle's noise both come
    from ``seed``, so an episode is a function of its seed alone.
    ``observations`` has one more entry than ``actions``: the terminal one.
    """
    oracle = oracle or Oracle(env, seed=seed)
    episode = rollout(env, lambda history, instruction: oracle.act(history[-1]), seed, options,
                      max_actions=ACTIONS_PER_EPISODE)
    return episode.observations, episode.actions, episode.infos


def success_rate(n_episodes: int, n_distractors: int | tuple[int, int] | None = None, seed: int = 0, *,
                 task: Task | None = None, **env_kwargs) -> float:
    """Fraction of seeded oracle episodes that ``f_eval`` (the env's success test) accepts.

    The episodes ask what ``task`` says, or a task of ``n_distractors`` (and ``distractor_sampler``,
    ``wording``, ``split`` among ``env_kwargs``), as :class:`PutInEnv` takes them; default: its task.
    """
    env = PutInEnv(n_distractors=n_distractors, task=task, **env_kwargs)
    wins = 0
    for k in range(n_episodes):
        *_, infos = run_episode(env, seed=seed + k)
        wins += bool(infos[-1]["success"])
    env.close()
    return wins / n_episodes
