"""Attacks on every exercise check: answers that are wrong in kind, crash, hang, flood or cheat.

Why: a check is the student's only teacher between two lessons. Whatever an answer does (return
None or a generator, NaN, a tensor on the wrong device, a huge object; raise, print a screenful a
line, loop forever inside a bare ``except:``, change its inputs), the check must end, quickly, with
:class:`CheckFailed` feedback that says what kind of value was expected: never a raw traceback, a
hang, or a pass it did not earn. Each check in ``labkit.course.checks.__all__`` gets the generic
attacks (None, a wrong type, a raising answer, a loop, a loop inside a bare ``except:``) and the
ones its inputs and outputs invite. The loops run under a short time limit so the file stays fast.
"""

from __future__ import annotations

import math
import re
import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import pytest
import torch

import dagger_loops  # tests/dagger_loops.py
from labkit import dagger, demos, embedding, episodes, language, oracle, policy, stacking, stats, tasks
from labkit import env as lkenv
from labkit.course import checks
from labkit.course.checks import CheckFailed, common

#: The checks' time limit while an attack loops (seconds): short, so the file stays fast.
LOOP_LIMIT_S = 0.1
#: An attack must be answered within this (seconds): the time limit, the stop, the check's own work.
ANSWERED_WITHIN_S = 30.0
#: The longest feedback a student should have to read (characters): a huge answer is not echoed whole.
MESSAGE_CHARS_MAX = 1500
#: What a flooding answer may still print into the check cell (characters).
PRINTED_CHARS_MAX = 20_000

#: Each check's reference implementation: a right answer.
REFERENCE: dict[str, Callable[..., Any]] = {
    "check_release_rule": lkenv.release_rule,
    "check_to_container_frame": lkenv.to_container_frame,
    "check_rests_inside": lkenv.rests_inside,
    "check_waypoint": oracle.waypoint,
    "check_yaw_quat": oracle.yaw_quat,
    "check_failure_filter": episodes.failure_reason,
    "check_algorithm_1": demos.algorithm_1,
    "check_aligned_input": embedding.aligned_input,
    "check_normalize_pos": policy.normalize_pos,
    "check_bc_loss": policy.bc_loss,
    "check_stack_frames": stacking.stack_frames,
    "check_early_fusion": stacking.early_fusion,
    "check_cosine_similarity": language.cosine_similarity,
    "check_mean_pool": language.mean_pool,
    "check_success_interval": stats.success_interval,
    "check_average_success": stats.average_success,
    "check_lookalikes": tasks.lookalikes,
    "check_wording_of": tasks.wording_of,
    "check_dagger_loop": dagger.dagger_loop,
    "check_hovering_near": dagger.hovering_near,
}
CHECKS = [name for name in checks.__all__ if name.startswith("check_")]


@dataclass(frozen=True)
class Attack:
    """An answer to one check and what must come of it: feedback matching ``expect``, or a pass (None)."""

    check: str
    case: str
    answer: Callable[..., Any]
    expect: tuple[str, ...] | None
    loops: bool = False

    @property
    def id(self) -> str:
        return f"{self.check.removeprefix('check_')}-{self.case}"


# --------------------------------------------------------------------------- generic answers


def returns_none(*args: Any, **kwargs: Any) -> None:
    return None


def returns_an_object(*args: Any, **kwargs: Any) -> object:
    return object()


def raises(*args: Any, **kwargs: Any) -> None:
    raise ValueError("boom")


def loops(*args: Any, **kwargs: Any) -> None:
    while True:
        pass


def loops_in_a_bare_except(*args: Any, **kwargs: Any) -> None:
    tries = 0
    while True:
        try:
            tries += math.factorial(30) % 7  # a stop that lands here is swallowed below
        except:  # noqa: E722 - the attack: it swallows a single stop
            pass


def sleeps_in_a_bare_except(*args: Any, **kwargs: Any) -> None:
    while True:
        try:
            time.sleep(0.005)
        except:  # noqa: E722 - the attack: every stop lands inside the try
            pass


def loops_in_a_try_in_a_loop(*args: Any, **kwargs: Any) -> None:
    while True:
        try:
            while True:
                math.factorial(50)
        except BaseException:  # noqa: BLE001 - the attack
            pass


def generic(check: str, none_expect: tuple[str, ...]) -> list[Attack]:
    """The attacks every check gets. ``none_expect``: the feedback for a None answer (for some checks None is an answer)."""
    return [
        Attack(check, "None", returns_none, none_expect),
        Attack(check, "object", returns_an_object, (r"\bobject\b|return",)),
        Attack(check, "raises", raises, ("raised ValueError: boom",)),
        Attack(check, "loops", loops, ("does it loop forever",), loops=True),
        Attack(check, "bare-except-loop", loops_in_a_bare_except, ("does it loop forever",), loops=True),
    ]


def reference(check: str) -> Callable[..., Any]:
    return REFERENCE[check]


def then(check: str, change: Callable[[Any], Any]) -> Callable[..., Any]:
    """The right answer, changed by ``change`` on the way out."""
    right = REFERENCE[check]

    def answer(*args: Any, **kwargs: Any) -> Any:
        return change(right(*args, **kwargs))

    return answer


def generator_of(value: Any) -> Any:
    return (v for v in value)


# --------------------------------------------------------------------------- attacks, check by check


def _release_rule() -> list[Attack]:
    c = "check_release_rule"
    return [
        *generic(c, ("holds nothing",)),
        Attack(c, "one-word-item", lambda release, held, touched: ("cyan",) if touched else None, ("return an item",)),
        Attack(c, "generator", then(c, lambda item: None if item is None else generator_of(item)), ("return an item",)),
        Attack(c, "list-item", then(c, lambda item: None if item is None else list(item)), None),
        Attack(c, "huge-string", lambda release, held, touched: "x" * 10**6, ("return an item",)),
    ]


def _container_frame_mutates(obj_pos, container_pos, container_quat):
    obj_pos -= container_pos  # in place: the caller's array changes
    return lkenv.to_container_frame(obj_pos + container_pos, container_pos, container_quat)


def _to_container_frame() -> list[Attack]:
    c = "check_to_container_frame"
    return [
        *generic(c, ("None", "3 numbers")),
        Attack(c, "text", lambda *a: np.array(["a", "b", "c"]), ("3 numbers",)),
        Attack(c, "nan", lambda *a: np.full(3, np.nan), ("NaN",)),
        Attack(c, "complex", then(c, lambda v: v + 1j), ("complex",)),
        Attack(c, "generator", then(c, generator_of), ("generator",)),
        Attack(c, "huge", lambda *a: np.zeros(10**6), (r"shape \(1000000,\)",)),
        Attack(c, "tensor-with-grad", then(c, lambda v: torch.tensor(v, requires_grad=True)), None),
        Attack(c, "list", then(c, lambda v: [float(x) for x in v]), None),
        Attack(c, "mutates", _container_frame_mutates, ("obj_pos", "in place")),
    ]


def _rests_inside_mutates(local_pos, inner_half_extent_m, floor_m, z_tolerance_m=lkenv.INSIDE_Z_TOLERANCE_M):
    local_pos[2] -= floor_m  # in place
    return lkenv.rests_inside(local_pos, inner_half_extent_m, 0.0, z_tolerance_m)


def _rests_inside() -> list[Attack]:
    c = "check_rests_inside"
    return [
        *generic(c, ("return True or False",)),
        Attack(c, "nan", lambda *a, **k: float("nan"), ("return True or False",)),
        Attack(c, "array", then(c, lambda v: np.array([v])), ("return True or False",)),
        Attack(c, "mutates", _rests_inside_mutates, ("local_pos", "in place")),
    ]


def _waypoint_with(release: Any) -> Callable[..., Any]:
    def answer(env, step):
        target, _ = oracle.waypoint(env, step)
        return target, release

    return answer


def _waypoint_target(change: Callable[[Any], Any]) -> Callable[..., Any]:
    def answer(env, step):
        target, release = oracle.waypoint(env, step)
        return change(target), release

    return answer


def _waypoint() -> list[Attack]:
    c = "check_waypoint"
    return [
        *generic(c, (r"return \(target, release\)",)),
        Attack(c, "release-0.9", _waypoint_with(0.9), ("release", "0", "1")),
        Attack(c, "release-text", _waypoint_with("1"), ("release", "0", "1")),
        Attack(c, "release-None", _waypoint_with(None), ("release", "0", "1")),
        Attack(c, "release-2", _waypoint_with(2), ("release", "0", "1")),
        Attack(c, "target-text", _waypoint_target(lambda t: ["x", "y", "z"]), ("x, y, z",)),
        Attack(c, "target-nan", _waypoint_target(lambda t: t * np.nan), ("NaN",)),
        Attack(c, "target-None", _waypoint_target(lambda t: None), ("x, y, z",)),
        Attack(c, "target-tensor-with-grad", _waypoint_target(lambda t: torch.tensor(t, requires_grad=True)), None),
        Attack(c, "generator", then(c, generator_of), (r"return \(target, release\)",)),
        Attack(c, "dict", then(c, lambda r: {"pos": r[0], "release": r[1]}), (r"return \(target, release\)",)),
        Attack(c, "scene-has-no-tip", lambda env, step: env.tip_pose(), ("raised AttributeError",)),
    ]


def _yaw_quat() -> list[Attack]:
    c = "check_yaw_quat"
    return [
        *generic(c, ("None", "4 numbers")),
        Attack(c, "text", lambda yaw: ["a", "b", "c", "d"], ("4 numbers",)),
        Attack(c, "nan", lambda yaw: np.full(4, np.nan), ("NaN",)),
        Attack(c, "complex", then(c, lambda q: q.astype(complex)), ("complex",)),
        Attack(c, "generator", then(c, generator_of), ("generator",)),
        Attack(c, "zero", lambda yaw: np.zeros(4), ("norm 0.0000",)),
        Attack(c, "tensor", then(c, torch.as_tensor), None),
    ]


def _failure_filter_clears(actions, infos):
    reason = episodes.failure_reason(actions, infos)
    infos.clear()  # in place: nothing left for anyone after it
    return reason


def _failure_filter() -> list[Attack]:
    c = "check_failure_filter"
    return [
        *generic(c, ("dropped|kept",)),
        Attack(c, "zero", lambda actions, infos: 0, ("return None to keep",)),
        Attack(c, "generator", then(c, lambda r: generator_of(r or "")), ("return None to keep",)),
        Attack(c, "mutates", _failure_filter_clears, ("infos", "in place")),
    ]


def _algorithm_1_generator(env, n, seed=0):
    kept, failed = demos.algorithm_1(env, n, seed)
    return generator_of(kept), failed


def _algorithm_1_bad_entries(env, n, seed=0):
    kept, failed = demos.algorithm_1(env, n, seed)
    return [(k, observations, 4) for k, observations, _ in kept], failed


def _algorithm_1_closes(env, n, seed=0):
    result = demos.algorithm_1(env, n, seed)
    env.close()  # the check's own work must not depend on the env it lent
    return result


def _algorithm_1() -> list[Attack]:
    c = "check_algorithm_1"
    return [
        *generic(c, (r"return \(kept, failed\)",)),
        Attack(c, "generator", _algorithm_1_generator, ("list",)),
        Attack(c, "bad-entries", _algorithm_1_bad_entries, ("actions",)),
        Attack(c, "closes-the-env", _algorithm_1_closes, ("raised",)),
    ]


def _aligned_input_mutates(rgb, masks, table):
    if masks is not None:
        masks.zero_()
        return embedding.aligned_input(rgb, masks, table)
    return embedding.aligned_input(rgb, masks, table)


def _aligned_input() -> list[Attack]:
    c = "check_aligned_input"
    return [
        *generic(c, ("return a tensor",)),
        Attack(c, "ndarray", then(c, lambda f: f.numpy()), ("return a tensor",)),
        Attack(c, "nan", then(c, lambda f: f * np.nan), ("NaN",)),
        Attack(c, "complex", then(c, lambda f: f.to(torch.complex64)), ("dtype torch.complex64",)),
        Attack(c, "meta-device", then(c, lambda f: torch.empty(f.shape, device="meta")), ("device",)),
        Attack(c, "generator", then(c, generator_of), ("return a tensor",)),
        Attack(c, "huge", lambda *a: torch.zeros(10**6), (r"shape \(1000000,\)",)),
        Attack(c, "mutates", _aligned_input_mutates, ("masks", "in place")),
    ]


def _normalize_in_place(pos_m):
    low = torch.tensor(lkenv.WORKSPACE_M[:, 0], dtype=pos_m.dtype)
    span = torch.tensor(lkenv.WORKSPACE_M[:, 1] - lkenv.WORKSPACE_M[:, 0], dtype=pos_m.dtype)
    pos_m -= low
    pos_m *= 2.0 / span
    pos_m -= 1.0
    return pos_m


def _normalize_pos() -> list[Attack]:
    c = "check_normalize_pos"
    return [
        *generic(c, ("return a tensor",)),
        Attack(c, "integers", then(c, lambda u: u.round().long()), ("dtype torch.int64",)),
        Attack(c, "nan", then(c, lambda u: u * np.nan), ("NaN",)),
        Attack(c, "meta-device", then(c, lambda u: torch.empty(u.shape, device="meta")), ("device",)),
        Attack(c, "generator", then(c, generator_of), ("return a tensor",)),
        Attack(c, "in-place", _normalize_in_place, ("pos_m", "in place")),
    ]


def _bc_loss_terms(change: Callable[[dict], dict]) -> Callable[..., Any]:
    def answer(pred, target, weights=(1.0, 1.0, 1.0)):
        total, terms = policy.bc_loss(pred, target, weights)
        return total, change(dict(terms))

    return answer


def _bc_loss_fresh_leaf(pred, target, weights=(1.0, 1.0, 1.0)):
    total, terms = policy.bc_loss(pred, target, weights)
    return torch.tensor(float(total.detach()), requires_grad=True), terms  # the right number, cut off from the prediction


def _bc_loss_flattens_target(pred, target, weights=(1.0, 1.0, 1.0)):
    target["release"] = target["release"].reshape(-1)  # in place: the caller's batch dict changes
    return policy.bc_loss(pred, target, weights)


def _bc_loss() -> list[Attack]:
    c = "check_bc_loss"
    return [
        *generic(c, (r"return \(total, terms\)",)),
        Attack(c, "text-term", _bc_loss_terms(lambda t: dict(t, pos="0.5")), ("pos term", "one number")),
        Attack(c, "None-term", _bc_loss_terms(lambda t: dict(t, rot=None)), ("rot term", "one number")),
        Attack(c, "nan-term", _bc_loss_terms(lambda t: dict(t, pos=t["pos"] * np.nan)), ("pos term", "NaN")),
        Attack(c, "text-total", lambda p, t, w=(1.0, 1.0, 1.0): ("1.0", policy.bc_loss(p, t, w)[1]),
               ("total", "one number")),
        Attack(c, "fresh-leaf-total", _bc_loss_fresh_leaf, ("no gradient",)),
        Attack(c, "generator", then(c, generator_of), (r"return \(total, terms\)",)),
        Attack(c, "mutates-target", _bc_loss_flattens_target, ("target", "in place")),
    ]


def _stack_frames_pads_in_place(history, n):
    while len(history) < n:
        history.insert(0, history[0])  # in place: the caller's history grows
    return list(history[-n:])


def _stack_frames() -> list[Attack]:
    c = "check_stack_frames"
    return [
        *generic(c, ("returned NoneType",)),
        Attack(c, "generator", then(c, generator_of), ("generator",)),
        Attack(c, "huge", lambda history, n: [history[0]] * 10**6, ("1000000 entries",)),
        Attack(c, "arrays", lambda history, n: [np.array([1, 2])] * n, ("the current observation",)),
        Attack(c, "pads-in-place", _stack_frames_pads_in_place, ("history", "in place")),
    ]


def _early_fusion() -> list[Attack]:
    c = "check_early_fusion"
    return [
        *generic(c, ("returned NoneType",)),
        Attack(c, "float64", then(c, lambda f: f.double()), ("dtype torch.float64",)),
        Attack(c, "nan", then(c, lambda f: f * np.nan), ("NaN",)),
        Attack(c, "meta-device", then(c, lambda f: torch.empty(f.shape, device="meta")), ("device",)),
        Attack(c, "transposes-in-place", lambda f: f.transpose_(1, 2).reshape(f.shape[0], -1, *f.shape[3:]),
               ("frames", "in place")),
    ]


def _cosine_in_place(a, b):
    a /= a.norm(dim=-1, keepdim=True)  # in place: the caller's vectors change
    b /= b.norm(dim=-1, keepdim=True)
    return a @ b.T


def _cosine_similarity() -> list[Attack]:
    c = "check_cosine_similarity"
    return [
        *generic(c, ("return a tensor",)),
        Attack(c, "object-array", lambda a, b: np.array([object()] * 3), ("return a tensor",)),
        Attack(c, "nan", then(c, lambda s: s * np.nan), ("NaN",)),
        Attack(c, "complex", then(c, lambda s: s.to(torch.complex64)), ("complex",)),
        Attack(c, "meta-device", then(c, lambda s: torch.empty(s.shape, device="meta")), ("device",)),
        Attack(c, "in-place", _cosine_in_place, (r"\ba\b", "in place")),
    ]


def _mean_pool_in_place(token_vectors, attention_mask):
    token_vectors *= attention_mask.unsqueeze(-1)  # in place
    return token_vectors.sum(dim=1) / attention_mask.sum(dim=1, keepdim=True)


def _mean_pool() -> list[Attack]:
    c = "check_mean_pool"
    return [
        *generic(c, ("return a tensor",)),
        Attack(c, "nan", then(c, lambda v: v * np.nan), ("NaN",)),
        Attack(c, "meta-device", then(c, lambda v: torch.empty(v.shape, device="meta")), ("device",)),
        Attack(c, "in-place", _mean_pool_in_place, ("token_vectors", "in place")),
    ]


def _success_interval() -> list[Attack]:
    c = "check_success_interval"
    return [
        *generic(c, ("two numbers",)),
        Attack(c, "text", then(c, lambda lh: tuple(str(v) for v in lh)), ("two numbers",)),
        Attack(c, "generator", then(c, generator_of), ("generator",)),
        Attack(c, "nan", lambda k, n: (math.nan, math.nan), ("NaN",)),
        Attack(c, "huge", lambda k, n: [0.5] * 10**6, ("two numbers",)),
        Attack(c, "array", then(c, np.array), None),
    ]


def _average_success_drops_records(history, from_epoch):
    history[:] = [h for h in history if "success_rate" in h]  # in place
    return stats.average_success(history, from_epoch)


def _average_success() -> list[Attack]:
    c = "check_average_success"
    return [
        *generic(c, ("one number",)),
        Attack(c, "text", then(c, str), ("one number",)),
        Attack(c, "nan", lambda history, e: math.nan, ("NaN",)),
        Attack(c, "list", then(c, lambda v: [v]), ("one number",)),
        Attack(c, "drops-records", _average_success_drops_records, ("history", "in place")),
    ]


def _lookalikes() -> list[Attack]:
    c = "check_lookalikes"
    return [
        *generic(c, (r"list of \(color, shape\) items",)),
        Attack(c, "generator", then(c, generator_of), ("generator",)),
        Attack(c, "names", then(c, lambda items: [" ".join(i) for i in items]), (r"\(color, shape\)",)),
        Attack(c, "mixed", lambda pick, place: [(1, 2), ("a", "b")], (r"\(color, shape\)",)),
        Attack(c, "dict", then(c, lambda items: dict.fromkeys(items)), (r"list of \(color, shape\) items",)),
        Attack(c, "set", then(c, set), None),
    ]


def _wording_of() -> list[Attack]:
    c = "check_wording_of"
    return [
        *generic(c, ("return the wording as a string",)),
        Attack(c, "array", then(c, lambda w: np.array([w])), ("return the wording as a string",)),
        Attack(c, "huge", lambda sentence, i: "{pick} {place} " * 10**5, ("wording_of returned",)),
        Attack(c, "bytes", then(c, str.encode), ("return the wording as a string",)),
    ]


def _hovering_near() -> list[Attack]:
    c = "check_hovering_near"
    return [
        *generic(c, ("return True or False",)),
        Attack(c, "array", lambda tip, point: np.array([dagger.hovering_near(tip, point)]), ("return True or False",)),
        Attack(c, "numpy-bool", lambda tip, point: np.bool_(dagger.hovering_near(tip, point)), None),
        Attack(c, "changes-tip", lambda tip, point: bool(tip.fill(0.0)), ("in place",)),
    ]


def _dagger_loop() -> list[Attack]:
    c = "check_dagger_loop"
    return [
        *generic(c, ("without calling roll_out or retrain",)),
        Attack(c, "policy-zero", dagger_loops.policy_zero_every_round, ("rolled out round 0's policy", "latest")),
        Attack(c, "latest-only", dagger_loops.latest_round_only, ("aggregates",)),
        Attack(c, "too-many", dagger_loops.one_round_too_many, ("asks for 3 rounds",)),
        Attack(c, "retrain-first", dagger_loops.retrain_first, ("rolls out, then retrains",)),
        Attack(c, "tuple", lambda *a: tuple(dagger.dagger_loop(*a)), None),
        Attack(c, "extends", dagger_loops.extends_one_list, None),
        Attack(c, "no-round-0", dagger_loops.no_round_zero, ("starts with round 0's policy",)),
    ]


ATTACKS = [*_release_rule(), *_to_container_frame(), *_rests_inside(), *_waypoint(), *_yaw_quat(),
           *_failure_filter(), *_algorithm_1(), *_aligned_input(), *_normalize_pos(), *_bc_loss(),
           *_stack_frames(), *_early_fusion(), *_cosine_similarity(), *_mean_pool(), *_success_interval(),
           *_average_success(), *_lookalikes(), *_wording_of(), *_hovering_near(), *_dagger_loop()]


def shorten_the_limit(monkeypatch: pytest.MonkeyPatch, seconds: float = LOOP_LIMIT_S) -> None:
    monkeypatch.setattr(common, "TIME_LIMIT_S", seconds)
    monkeypatch.setattr(checks.demos, "ALGORITHM_1_TIME_LIMIT_S", seconds)


def run_attack(attack: Attack) -> str | None:
    """The feedback ``attack`` gets (None: the check passed it); a raw exception propagates."""
    check = getattr(checks, attack.check)
    if attack.expect is None:
        assert check(attack.answer) is None
        return None
    with pytest.raises(CheckFailed) as caught:
        check(attack.answer)
    return str(caught.value)


def test_every_check_is_attacked() -> None:
    attacked = {a.check for a in ATTACKS}
    assert attacked == set(CHECKS), set(CHECKS) ^ attacked
    for check in CHECKS:
        cases = {a.case for a in ATTACKS if a.check == check}
        assert {"None", "object", "raises", "loops", "bare-except-loop"} <= cases, check


@pytest.mark.parametrize("attack", ATTACKS, ids=lambda a: a.id)
def test_attack(attack: Attack, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    if attack.loops:
        shorten_the_limit(monkeypatch)
    start = time.monotonic()
    message = run_attack(attack)
    assert time.monotonic() - start < ANSWERED_WITHIN_S
    out = capsys.readouterr().out
    if message is None:
        assert "cases pass" in out, out
        return
    for fragment in attack.expect:
        assert re.search(fragment, message), f"{fragment!r} not in: {message}"
    assert len(message) <= MESSAGE_CHARS_MAX, f"{len(message)} characters: {message[:300]}…"
    assert "Traceback" not in message


# --------------------------------------------------------------------------- the time limit itself


@pytest.mark.parametrize("answer", [sleeps_in_a_bare_except, loops_in_a_try_in_a_loop], ids=lambda f: f.__name__)
def test_a_stubborn_loop_is_stopped(answer: Callable[..., Any], monkeypatch: pytest.MonkeyPatch) -> None:
    shorten_the_limit(monkeypatch)
    with pytest.raises(CheckFailed, match="does it loop forever"):
        checks.check_mean_pool(answer)


def test_a_stopped_answer_does_not_run_on(monkeypatch: pytest.MonkeyPatch) -> None:
    """After the feedback the answer's thread has ended: it does not keep a CPU busy behind the notebook."""
    shorten_the_limit(monkeypatch)
    before = set(threading.enumerate())
    with pytest.raises(CheckFailed, match="does it loop forever"):
        checks.check_release_rule(loops_in_a_bare_except)
    assert set(threading.enumerate()) <= before


def test_the_limit_works_outside_the_main_thread(monkeypatch: pytest.MonkeyPatch) -> None:
    shorten_the_limit(monkeypatch)
    errors: list[BaseException] = []

    def run() -> None:
        try:
            checks.check_stack_frames(loops_in_a_bare_except)
        except BaseException as error:  # noqa: BLE001 - reported below
            errors.append(error)

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    thread.join(ANSWERED_WITHIN_S)
    assert not thread.is_alive(), "the check hangs outside the main thread"
    assert len(errors) == 1 and isinstance(errors[0], CheckFailed) and "loop forever" in str(errors[0])


def test_the_limit_works_without_sigalrm(monkeypatch: pytest.MonkeyPatch) -> None:
    """Windows has no SIGALRM: the limit does not need it."""
    shorten_the_limit(monkeypatch)
    for name in ("SIGALRM", "setitimer", "getitimer", "alarm"):
        monkeypatch.delattr(signal, name, raising=False)
    with pytest.raises(CheckFailed, match="does it loop forever"):
        checks.check_release_rule(loops_in_a_bare_except)


def test_an_answer_stuck_in_one_c_call_is_left_behind(monkeypatch: pytest.MonkeyPatch) -> None:
    """A sleep cannot be interrupted from Python: the check still ends, and says the answer runs on."""
    shorten_the_limit(monkeypatch)

    def sleeps(*args: Any) -> None:
        time.sleep(3)

    start = time.monotonic()
    with pytest.raises(CheckFailed, match="(?s)does it loop forever.*still running"):
        checks.check_release_rule(sleeps)
    assert time.monotonic() - start < 3


def test_only_the_answers_time_counts(monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    """check_algorithm_1 rolls out real episodes for its reference: a short limit stops the answer, not the check."""
    shorten_the_limit(monkeypatch, 5.0)
    checks.check_algorithm_1(demos.algorithm_1)
    assert "cases pass" in capsys.readouterr().out


def test_an_interrupt_stops_the_answer(monkeypatch: pytest.MonkeyPatch) -> None:
    """Kernel > Interrupt (SIGINT, in the main thread) ends the check and the answer's thread."""
    if threading.current_thread() is not threading.main_thread():
        pytest.skip("an interrupt goes to the main thread")
    import _thread

    shorten_the_limit(monkeypatch, 60.0)
    # SIGINT handled by Python, as in a kernel: a command a script starts in the background (`pytest … &`)
    # starts with it ignored, and then interrupt_main does nothing and the answer runs into the 60 s limit.
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    timer = threading.Timer(0.2, _thread.interrupt_main)
    before = set(threading.enumerate()) | {timer}
    try:
        timer.start()
        with pytest.raises(KeyboardInterrupt):
            checks.check_release_rule(loops_in_a_bare_except)
        timer.join()
    finally:
        signal.signal(signal.SIGINT, previous)
    time.sleep(0.1)
    assert set(threading.enumerate()) <= before


# --------------------------------------------------------------------------- what the answer prints and raises


def test_a_flood_of_printing_is_cut(capsys: pytest.CaptureFixture[str]) -> None:
    def chatty(release, held, touched):
        for i in range(20_000):
            print("debugging line", i)
        return lkenv.release_rule(release, held, touched)

    checks.check_release_rule(chatty)
    out = capsys.readouterr().out
    assert "✓ release rule: all 7 cases pass" in out
    assert "debugging line 0\n" in out  # the first lines are shown
    assert len(out) <= PRINTED_CHARS_MAX and re.search(r"\d+ more characters", out), out[-300:]


def test_what_an_answer_prints_comes_in_order(capsys: pytest.CaptureFixture[str]) -> None:
    def says(history, n):
        print("called with", len(history))
        return stacking.stack_frames(history, n)

    checks.check_stack_frames(says)
    lines = capsys.readouterr().out.splitlines()
    assert lines[0] == "called with 1" and lines[-1].startswith("✓ stack_frames") and len(lines) == 19


class Unprintable(Exception):
    def __str__(self) -> str:
        raise RuntimeError("no words")


@pytest.mark.parametrize("error, expect", [
    (Unprintable(), "raised Unprintable"),
    (SystemExit(3), "raised SystemExit"),
    (ValueError("x" * 10**6), "raised ValueError: xxx"),
], ids=["unprintable", "system-exit", "huge-message"])
def test_any_exception_of_an_answer_becomes_feedback(error: BaseException, expect: str) -> None:
    def answer(*args: Any) -> None:
        raise error

    with pytest.raises(CheckFailed, match=expect) as caught:
        checks.check_yaw_quat(answer)
    assert len(str(caught.value)) <= MESSAGE_CHARS_MAX


def test_an_answer_sees_the_callers_grad_mode() -> None:
    """check_aligned_input calls the answer under torch.no_grad(): the answer's thread is under it too."""
    seen: list[bool] = []

    def answer(rgb, masks, table):
        seen.append(torch.is_grad_enabled())
        return embedding.aligned_input(rgb, masks, table)

    def interval(k, n):
        seen.append(torch.is_grad_enabled())
        return stats.success_interval(k, n)

    with torch.no_grad():
        checks.check_success_interval(interval)
    checks.check_aligned_input(answer)
    assert len(seen) == 10 and not any(seen), seen


def test_the_checks_import_no_nbformat() -> None:
    """A notebook imports the checks (and checks.exercise) without the notebook tooling."""
    import subprocess

    code = ("import sys; from labkit.course import checks; assert checks.exercise; "
            "assert 'nbformat' not in sys.modules, 'nbformat imported'")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
