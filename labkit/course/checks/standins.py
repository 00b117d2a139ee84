"""Grading the sweeps of notebooks 07 and 08 (``my_distractor_sweep``, ``my_wording_sweep``): a policy stand-in,
and :func:`grade_sweep`, the one comparison both hidden tests make.

Why this exists: a sweep's answer is right when it evaluates the policy it is given on the settings
it is given, on the notebook's held-out seeds, and returns rates. The shipped policy succeeds on
nearly every episode, so its rates are 1.0 whatever seeds, counts or wordings an answer used, and a
wrong sweep would pass; it is also slow. :class:`ChoosyExpert` is fast (small images, labkit's
expert, about 0.1–0.3 s an episode) and deterministic, and whether it succeeds depends on the
episode's instruction (so on the seed and the wording) and on how many items the scene holds (so
on the distractor count): a sweep that gets any of those wrong gets other rates.
"""

from __future__ import annotations

import sys
import zlib
from collections.abc import Sequence
from types import FrameType, SimpleNamespace
from typing import Any

import numpy as np

from labkit.course.checks.common import ATOL, CheckFailed, call_answer, shown
from labkit.env import DOWN_QUAT_XYZW, PutInEnv
from labkit.evaluation import evaluate
from labkit.expert import expert_action

__all__ = ["ChoosyExpert", "grade_sweep"]

#: The image size its episodes are rendered at (small: rendering is most of an episode's time).
OBSERVATION_SIZE = (32, 64)
#: How many callers up the stack :class:`ChoosyExpert` looks for the env it is rolled out in.
STACK_DEPTH_MAX = 12
#: Where the tip waits in an episode the stand-in gives up (metres, inside the workspace, over the table).
PARKED_M = np.array([0.5, 0.0, 0.3], dtype=np.float32)


class ChoosyExpert:
    """labkit's expert (:func:`labkit.expert.expert_action`) on the episodes its rule picks, a parked tip on the others.

    The rule: the CRC-32 of the instruction and the scene's item count, modulo ``modulus``, below
    ``succeed_below``. The expert needs the env's state, which a policy's ``act(history,
    instruction)`` is not given: the stand-in finds the :class:`labkit.env.PutInEnv` it is rolled out
    in among its callers' local variables (``labkit.rollouts.rollout``'s ``env``, or a loop's own).
    """

    def __init__(self, modulus: int = 5, succeed_below: int = 3) -> None:
        self.modulus, self.succeed_below = modulus, succeed_below
        self.config = SimpleNamespace(observation_size=OBSERVATION_SIZE)  # what evaluation renders at

    def picks(self, instruction: str, items: int) -> bool:
        """Whether the stand-in solves an episode of this instruction in a scene of this many items."""
        return zlib.crc32(f"{instruction}|{items}".encode()) % self.modulus < self.succeed_below

    def act(self, history: Sequence[Any], instruction: str) -> dict[str, Any]:
        env = _env_on_stack(sys._getframe(1))
        if self.picks(instruction, len(env.items)):
            return expert_action(env)
        return {"pos": PARKED_M.copy(), "rot": DOWN_QUAT_XYZW.astype(np.float32), "release": 0}

    def to(self, device: Any) -> "ChoosyExpert":
        """Nothing to move (``evaluate(..., device=...)`` calls it)."""
        return self


def _env_on_stack(frame: FrameType | None) -> Any:
    """The first :class:`labkit.env.PutInEnv` among the local variables of ``frame`` and its callers."""
    for _ in range(STACK_DEPTH_MAX):
        if frame is None:
            break
        for value in list(frame.f_locals.values()):
            try:
                env = getattr(value, "unwrapped", value)  # a gymnasium wrapper's env
            except Exception:  # noqa: BLE001 - any local of any caller: one that breaks getattr is not an env
                continue
            if isinstance(env, PutInEnv):
                return env
        frame = frame.f_back
    raise RuntimeError("the grading policy is rolled out in a labkit.PutInEnv (labkit.evaluation.evaluate does "
                       "it); it found none among its callers")


def grade_sweep(name: str, fn: Any, argument: str, settings: tuple, episodes: int, setting: str, key: str,
                seed: int, seed_name: str) -> None:
    """Grade a sweep ``fn(policy, settings, episodes) -> {setting: success rate}`` against
    :func:`labkit.evaluation.evaluate` with ``setting=value`` on ``episodes`` seeds from ``seed``, the
    policy a :class:`ChoosyExpert`. ``argument`` names the answer's parameter (e.g. "wordings"), ``key``
    one setting (e.g. "wording") and ``seed_name`` the seed's constant, in the feedback. Raises
    :class:`CheckFailed` saying what differs, never the expected rates."""
    policy = ChoosyExpert()
    on = f"for {argument}={settings} and episodes={episodes}"
    got = call_answer(name, fn, policy, settings, episodes, on=on)
    want = {value: evaluate(policy, episodes=episodes, seed=seed, keep_rollouts=False, **{setting: value})["success_rate"]
            for value in settings}
    _same_rates(name, got, want, episodes, on, key,
                f"evaluate the policy with {setting}=<the {key}> on the `episodes` seeds from {seed_name} ({seed}), "
                f"the same seeds for every {key}")


def _same_rates(name: str, got: object, want: dict, episodes: int, on: str, key: str, how: str) -> None:
    """A sweep's answer ``{setting: rate}`` against the reference's; feedback saying what differs, never the rates."""
    if not isinstance(got, dict):
        raise CheckFailed(f"{name} returned {shown(got)} {on}; return a dict {{{key}: success rate}}")
    if set(got) != set(want):
        missing, extra = [k for k in want if k not in got], [k for k in got if k not in want]
        said = "; ".join(part for part in (f"missing {missing}" if missing else "",
                                           f"not asked for {extra}" if extra else "") if part)
        raise CheckFailed(f"{name} returned the keys {list(got)} {on} ({said}); one key per {key} it is given, "
                          "each of them")
    values = {}
    for k in want:
        try:
            values[k] = float(got[k])
        except (TypeError, ValueError):
            raise CheckFailed(f"{name} returned {shown(got[k])} for {k!r} {on}; a success rate is one number") from None
    successes = {k: rate * episodes for k, rate in want.items()}
    if (any(not 0.0 <= v <= 1.0 for v in values.values())
            or all(abs(values[k] - successes[k]) < ATOL for k in want) and any(successes[k] > 0 for k in want)):
        raise CheckFailed(f"{name} returned {shown(got)} {on}; a success rate is the fraction of the episodes that "
                          "succeeded, in [0, 1], not a count of successes or a percent")
    for k, rate in want.items():
        if abs(values[k] - rate) > ATOL:
            raise CheckFailed(f"{name}'s rate for {k!r} {on} is not the policy's: {how}, and keep each "
                              "evaluation's success_rate")
