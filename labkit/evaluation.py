"""Stage 6: online evaluation, a policy acting in the simulator and its successes counted (§5.3).

A module of notebook 06 (``06_language_conditioning``), with :mod:`labkit.policy` and
:mod:`labkit.training`; notebook 07's exercise :func:`success_interval` lives here too.

Validation loss is a poor guide for multimodal actions, so a policy is judged
the way the paper judges it: by rolling it out for whole episodes and recording
the success rate. Seeds are explicit: a training run validates on
``VALIDATION_SEED + k`` and a final test uses the seeds a user gives
(``python -m labkit evaluate --seed S`` uses S, S+1, …), never the seeds the
demonstrations were collected with.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from labkit.atomic import atomic_write
from labkit.env import PutInEnv

#: Base seed of the validation episodes a training run selects checkpoints on.
VALIDATION_SEED = 1_000_000


@dataclass
class Rollout:
    """One episode as a policy (or the oracle) lived it: what it saw, what it did, how it ended."""

    instruction: str
    seed: int
    observations: list[dict[str, np.ndarray]]
    actions: list[dict[str, Any]]
    success: bool
    failure: str | None = None
    infos: list[dict[str, Any]] = field(default_factory=list)

    def save(self, path: str | Path) -> Path:
        """Write the rollout as one compressed ``.npz`` (atomic)."""
        path = Path(path)
        if not self.observations:
            raise ValueError("this rollout has no observations (frames) to save; it needs at least the first one")
        arrays: dict[str, np.ndarray] = {}
        for key in self.observations[0]:
            arrays[f"obs_{key}"] = np.stack([o[key] for o in self.observations])
        if self.actions:
            arrays["action_pos"] = np.stack([np.asarray(a["pos"], np.float32) for a in self.actions])
            arrays["action_rot"] = np.stack([np.asarray(a["rot"], np.float32) for a in self.actions])
            arrays["action_release"] = np.array([int(a["release"]) for a in self.actions], np.int64)
        header = {"instruction": self.instruction, "seed": self.seed, "success": self.success,
                  "failure": self.failure, "infos": self.infos}
        arrays["header"] = np.array(json.dumps(header))
        with atomic_write(path) as file:
            np.savez_compressed(file, **arrays)
        return path

    @classmethod
    def load(cls, path: str | Path) -> "Rollout":
        """Read a rollout written by :meth:`save`."""
        try:
            with np.load(path) as data:
                header = json.loads(str(data["header"]))
                keys = [k for k in data.files if k.startswith("obs_")]
                steps = len(data[keys[0]])
                observations = [{k[4:]: data[k][t] for k in keys} for t in range(steps)]
                actions = []
                if "action_pos" in data.files:
                    actions = [{"pos": p, "rot": r, "release": int(rel)} for p, r, rel in
                               zip(data["action_pos"], data["action_rot"], data["action_release"])]
        except (OSError, ValueError, KeyError, IndexError) as error:
            raise ValueError(f"{path} is not a readable labkit rollout ({error.__class__.__name__})") from None
        return cls(header["instruction"], header["seed"], observations, actions, header["success"],
                   header["failure"], header["infos"])


def rollout(env: PutInEnv, act: Callable[[list[dict[str, np.ndarray]], str], dict[str, Any]], seed: int,
            options: dict[str, Any] | None = None, max_actions: int | None = None) -> Rollout:
    """One episode of ``act(history, instruction) -> action`` until it ends.

    It ends on success or failure, on the env's action budget, or after
    ``max_actions`` actions when that is given (the oracle's script has four).
    """
    obs, info = env.reset(seed=seed, options=options)
    observations, actions, infos = [obs], [], [info]
    done = False
    while not done:
        action = act(observations, info["instruction"])
        obs, _, terminated, truncated, info = env.step(action)
        observations.append(obs)
        actions.append(action)
        infos.append(info)
        done = terminated or truncated or (max_actions is not None and len(actions) >= max_actions)
    return Rollout(infos[0]["instruction"], seed, observations, actions, bool(info["success"]), info["failure"], infos)


def evaluate(policy, episodes: int = 40, seed: int = 0, n_distractors: int | tuple[int, int] = 1,
             exclude_seeds: set[int] | None = None, keep_rollouts: bool = True,
             env: PutInEnv | None = None, *, distractor_sampler: str = "random", wording: str = "template",
             split: str = "all", device=None) -> dict[str, Any]:
    """Roll ``policy`` out on seeds ``seed, seed+1, …`` (skipping ``exclude_seeds``).

    The episodes ask what ``n_distractors``, ``distractor_sampler``, ``wording`` and ``split`` say
    (:mod:`labkit.tasks`; ignored when an ``env`` is given: its own settings are used). Returns
    ``success_rate``, ``successes``, ``episodes``, ``seeds``, those four settings and (unless
    ``keep_rollouts`` is false) the :class:`Rollout` of every episode.

    ``device``: where the policy's forward passes run ("auto", "cpu", "cuda", "mps":
    :func:`labkit.devices.resolve_device`; the policy is moved there, and each observation with
    it); ``None``: wherever the policy already is (a loaded checkpoint: the CPU). In fp32 on every device.
    """
    if isinstance(episodes, bool) or not isinstance(episodes, (int, np.integer)) or episodes < 1:
        raise ValueError(f"episodes must be a positive integer, got {episodes!r}")
    if device is not None:
        from labkit.devices import resolve_device

        policy.to(resolve_device(device))
    own_env = env is None
    env = env or PutInEnv(n_distractors=n_distractors, image_size=policy_observation_size(policy),
                          distractor_sampler=distractor_sampler, wording=wording, split=split)
    exclude = exclude_seeds or set()
    seeds, s = [], seed
    while len(seeds) < episodes:
        if s not in exclude:
            seeds.append(s)
        s += 1
    results = [rollout(env, policy.act, s) for s in seeds]
    if own_env:
        env.close()
    successes = sum(r.success for r in results)
    out: dict[str, Any] = {"success_rate": successes / episodes, "successes": successes, "episodes": episodes,
                           "seed": seed, "seeds": seeds, **task_settings(env)}
    if keep_rollouts:
        out["rollouts"] = results
    return out


def task_settings(env: PutInEnv) -> dict[str, Any]:
    """What an env's episodes ask, as JSON: n_distractors (a count or [low, high]), sampler, wording, split."""
    count = env.n_distractors
    return {"n_distractors": list(count) if isinstance(count, tuple) else count,
            "distractor_sampler": env.distractor_sampler, "wording": env.wording, "split": env.split}


def target_errors(policy, episodes: int = 20, seed: int = VALIDATION_SEED, n_distractors: int = 1,
                  steps: int = 4) -> np.ndarray:
    """How far each of a policy's first ``steps`` moves lands from where the oracle would go, (episodes, steps) mm.

    At every step the oracle's noiseless waypoint (:func:`labkit.oracle.waypoint`) is read in the
    state the *policy* reached, and the distance is measured on the table (x, y). NaN after an
    episode ended. The notebooks use it to show *which* move goes wrong.
    """
    from labkit.oracle import waypoint

    env = PutInEnv(n_distractors=n_distractors, image_size=policy_observation_size(policy))
    errors = np.full((episodes, steps), np.nan)
    for e in range(episodes):
        obs, info = env.reset(seed=seed + e)
        history = [obs]
        for t in range(steps):
            target, _ = waypoint(env, t)
            action = policy.act(history, info["instruction"])
            errors[e, t] = 1000.0 * float(np.linalg.norm(np.asarray(action["pos"][:2]) - target[:2]))
            obs, _, terminated, truncated, info = env.step(action)
            history.append(obs)
            if terminated or truncated:
                break
    env.close()
    return errors


def policy_observation_size(policy) -> tuple[int, int]:
    """The image size a policy's observations are rendered at (its training data's)."""
    return tuple(policy.config.observation_size)


def summary_line(result: dict[str, Any]) -> str:
    """``success_rate: 0.87 (87/100)`` — the last line ``python -m labkit evaluate`` prints."""
    return f"success_rate: {result['success_rate']:.2f} ({result['successes']}/{result['episodes']})"


def as_json(result: dict[str, Any]) -> dict[str, Any]:
    """The JSON the CLI writes: counts and seeds, no rollouts."""
    return {k: v for k, v in result.items() if k != "rollouts"}




#: The normal quantile of a two-sided 95 % interval.
Z_95 = 1.959964


def success_interval(successes: int, episodes: int, z: float = Z_95) -> tuple[float, float]:
    """Wilson score interval of a success rate (95 % by default): what ``k/n`` episodes say about p.

    Unlike the textbook p ± z·sqrt(p(1-p)/n) it stays inside [0, 1] and does not collapse to a
    point at 0/n or n/n. 85/100 gives about (0.77, 0.91): two runs of 100 episodes that differ by
    a few successes do not differ.
    """
    if episodes < 1 or not 0 <= successes <= episodes:
        raise ValueError(f"need 0 <= successes <= episodes and episodes >= 1, got {successes}/{episodes}")
    p = successes / episodes
    centre = (p + z * z / (2 * episodes)) / (1 + z * z / episodes)
    half = z * np.sqrt(p * (1 - p) / episodes + z * z / (4 * episodes * episodes)) / (1 + z * z / episodes)
    return float(max(0.0, centre - half)), float(min(1.0, centre + half))
