"""Stage 6: online evaluation, a policy acting in the simulator and its successes counted (§5.3).

A module of notebook 06 (``06_language_conditioning``), with :mod:`labkit.policy` and
:mod:`labkit.training`. What a success count says (its Wilson interval) is :mod:`labkit.stats`.

Validation loss is a poor guide for multimodal actions, so a policy is judged
the way the paper judges it: by rolling it out for whole episodes and recording
the success rate. Seeds are explicit: a training run validates on
``VALIDATION_SEED + k`` and a final test uses the seeds a user gives
(``python -m labkit evaluate --seed S`` uses S, S+1, …), never the seeds the
demonstrations were collected with.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from labkit.argcheck import MAX_SEED, positive_int, seed_int
from labkit.env import PutInEnv
from labkit.oracle import ACTIONS_PER_EPISODE, follows_plan, waypoint
from labkit.rollouts import rollout  # evaluate's loop; notebooks 04, 06 and 08 call it as evaluation.rollout
from labkit.tasks import Task, resolve_task

#: Base seed of the validation episodes a training run selects checkpoints on.
VALIDATION_SEED = 1_000_000


def evaluate(policy, episodes: int = 40, seed: int = 0, task: Task | None = None,
             exclude_seeds: set[int] | None = None, keep_rollouts: bool = True,
             env: PutInEnv | None = None, *, n_distractors: int | tuple[int, int] | None = None,
             distractor_sampler: str | None = None, wording: str | None = None, split: str | None = None,
             device=None, seeds: Sequence[int] | None = None) -> dict[str, Any]:
    """Roll ``policy`` out on seeds ``seed, seed+1, …`` (skipping ``exclude_seeds``), or on exactly ``seeds``.

    ``seeds``: explicit seeds, e.g. a demonstration folder's (``DemoDataset.seeds``), to ask how a
    policy does on the scenes it was trained on; ``episodes`` is then ``len(seeds)``, and ``seed``
    and ``exclude_seeds`` must be left at their defaults.

    The episodes ask what ``task`` says (a :class:`labkit.tasks.Task`; default: one random
    distractor, the template, every pair), or a task of ``n_distractors``, ``distractor_sampler``,
    ``wording`` and ``split`` (the others at their defaults; notebooks 07 and 08 sweep them so).
    Both are ignored when an ``env`` is given: its own task is used. Returns ``success_rate``,
    ``successes``, ``episodes``, ``seeds``, the task's four settings (:meth:`Task.to_json`) and
    (unless ``keep_rollouts`` is false) the :class:`labkit.rollouts.Rollout` of every episode.

    ``device``: where the policy's forward passes run ("auto", "cpu", "cuda", "mps":
    :func:`labkit.devices.resolve_device`; the policy is moved there, and each observation with
    it); ``None``: wherever the policy already is (a loaded checkpoint: the CPU). In fp32 on every device.
    """
    explicit = seeds
    if seeds is not None:
        if seed != 0 or exclude_seeds:
            raise ValueError("give either seeds (explicit) or seed and exclude_seeds (a range), not both")
        seeds = [seed_int(s, "each of seeds") for s in seeds]
        episodes = positive_int(len(seeds), "len(seeds) (episodes)")
    positive_int(episodes, "episodes")
    seed_int(seed)
    if seed + episodes + len(exclude_seeds or ()) > MAX_SEED:
        raise ValueError(f"seeds {seed}.. run past the largest seed (2**64 - 1): start lower")
    if device is not None:
        from labkit.devices import resolve_device  # torch only when a device is asked for: this module is torch-free

        policy.to(resolve_device(device))
    own_env = env is None
    if own_env:
        task = resolve_task(task, n_distractors=n_distractors, distractor_sampler=distractor_sampler,
                            wording=wording, split=split)
        env = PutInEnv(task=task, image_size=policy_observation_size(policy))
    exclude = exclude_seeds or set()
    if seeds is None:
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
                           "seed": seed if explicit is None else seeds[0], "seeds": seeds, **env.task.to_json()}
    if keep_rollouts:
        out["rollouts"] = results
    return out


def target_errors(policy, episodes: int = 20, seed: int = VALIDATION_SEED, task: Task | None = None,
                  steps: int = ACTIONS_PER_EPISODE, *,
                  return_off_plan: bool = False) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """How far each of a policy's first ``steps`` moves lands from the oracle's target, (episodes, steps) mm.

    Move ``t`` (``oracle.STEP_NAMES[t]``) is measured against the oracle's noiseless waypoint of
    action ``t`` (:func:`labkit.oracle.waypoint`), read in the state the *policy* reached, on the
    table (x, y), but only while the episode still follows the oracle's plan
    (:func:`labkit.oracle.follows_plan`: the cup holds what the script has it hold before that
    action). From the first move made off the plan (after a missed grip, an early grip, a
    distractor on the cup; every move past the fourth) to the episode's end, the errors are NaN: the
    oracle's step-``t`` target is not what it would aim at there. NaN too after an episode ended.
    So ``np.nanmedian(errors, axis=0)`` is each move's median over the episodes that reached it on
    the plan. With ``return_off_plan``, returns ``(errors, off_plan)``: ``off_plan`` a bool array
    of the same shape, True where a move was made off the plan (``off_plan.sum(axis=0)``: how many
    per move). The episodes ask what ``task`` says (default: :class:`labkit.tasks.Task`'s).
    """
    positive_int(episodes, "episodes")
    positive_int(steps, "steps")
    env = PutInEnv(task=resolve_task(task), image_size=policy_observation_size(policy))
    errors = np.full((episodes, steps), np.nan)
    off_plan = np.zeros((episodes, steps), dtype=bool)
    for e in range(episodes):
        obs, info = env.reset(seed=seed + e)
        history = [obs]
        for t in range(steps):
            if not follows_plan(env, t):
                off_plan[e, t:] = True
                break
            target, _ = waypoint(env, t)
            action = policy.act(history, info["instruction"])
            errors[e, t] = 1000.0 * float(np.linalg.norm(np.asarray(action["pos"][:2]) - target[:2]))
            obs, _, terminated, truncated, info = env.step(action)
            history.append(obs)
            if terminated or truncated:
                break
    env.close()
    return (errors, off_plan) if return_off_plan else errors


def policy_observation_size(policy) -> tuple[int, int]:
    """The image size a policy's observations are rendered at (its training data's)."""
    return tuple(policy.config.observation_size)


def summary_line(result: dict[str, Any]) -> str:
    """``success_rate: 0.87 (87/100)`` — the last line ``python -m labkit evaluate`` prints."""
    return f"success_rate: {result['success_rate']:.2f} ({result['successes']}/{result['episodes']})"


def as_json(result: dict[str, Any]) -> dict[str, Any]:
    """The JSON the CLI writes: counts and seeds, no rollouts."""
    return {k: v for k, v in result.items() if k != "rollouts"}
