"""Tests of labkit.course.checks: every check passes a right answer and fails wrong ones with useful feedback.

A wrong answer's feedback must name the input it failed on and what was expected in kind; where the
expected value would give the answer away, it must not appear in the message.
"""

from __future__ import annotations

import re

import numpy as np
import pytest
import torch

from labkit import demos, embedding, episodes, oracle, policy, stacking
from labkit import env as lkenv
from labkit.course import checks
from labkit.course.checks import CheckFailed
from labkit.kinematics import quat_to_matrix


def passes(check, fn, capsys: pytest.CaptureFixture[str]) -> str:
    assert check(fn) is None
    out = capsys.readouterr().out
    assert out.startswith("✓ ") and "cases pass" in out, out
    return out


def fails(check, fn, *fragments: str) -> str:
    with pytest.raises(CheckFailed) as caught:
        check(fn)
    message = str(caught.value)
    for fragment in fragments:
        assert re.search(fragment, message), f"{fragment!r} not in: {message}"
    return message


def test_unanswered_exercise_shows_its_hint() -> None:
    def unanswered(*args):
        raise NotImplementedError("compare |x| and |y| with the half extents")

    for check in (checks.check_rests_inside, checks.check_release_rule, checks.check_stack_frames):
        with pytest.raises(NotImplementedError, match="half extents"):
            check(unanswered)


def test_a_printout_says_whose_answer_it_shows(capsys: pytest.CaptureFixture[str]) -> None:
    """An unanswered exercise falls back to labkit's function: a cell must not call that answer "yours"."""
    def unanswered(x):
        raise NotImplementedError("double it")

    fallback, answered = checks.exercise(unanswered, lambda x: 2 * x), checks.exercise(lambda x: x + x, lambda x: 2 * x)
    with pytest.raises(ValueError, match="before asking whose"):
        checks.whose(fallback, "rule")
    assert fallback(2) == answered(2) == 4
    assert checks.whose(fallback, "rule") == "labkit's rule (yours is not answered yet)"
    assert checks.whose(answered, "rule") == "your rule"
    assert checks.whose(lambda x: x, "test") == "your test"  # a student's own function, not wrapped
    capsys.readouterr()


def test_a_crash_becomes_feedback() -> None:
    fails(checks.check_stack_frames, lambda history, n: history[n], "raised IndexError", "history of 1")


# --------------------------------------------------------------------------- 01


def test_release_rule(capsys: pytest.CaptureFixture[str]) -> None:
    passes(checks.check_release_rule, lkenv.release_rule, capsys)
    fails(checks.check_release_rule, lambda release, held, touched: None if release else touched or held,
          "never swaps", "holding the star")  # swaps what it holds for what it bumps into
    fails(checks.check_release_rule, lambda release, held, touched: held or touched,
          "release=1", "drops what it holds")  # never lets go
    fails(checks.check_release_rule, lambda release, held, touched: None if release and held else held or touched,
          "cannot grip")  # grips although the cup is off
    fails(checks.check_release_rule, lambda release, held, touched: "star", "return an item")


def test_release_rule_is_what_the_simulator_does() -> None:
    env = lkenv.PutInEnv(image_size=checks.demos.CHECK_IMAGE_SIZE)
    try:
        obs, info = env.reset(seed=0)
        expert = oracle.Oracle(env, seed=0)
        touched = [None, env.instruction.pick, None, None]  # the oracle's press (action 2) is its only touch
        for item in touched:
            held = env.holding
            action = expert.act(obs, info)
            obs, _, _, _, info = env.step(action)
            assert lkenv.release_rule(action["release"], held, item) == env.holding
        assert info["success"]
    finally:
        env.close()


def test_to_container_frame(capsys: pytest.CaptureFixture[str]) -> None:
    passes(checks.check_to_container_frame, lkenv.to_container_frame, capsys)

    def unturned(obj, pos, quat):
        return np.asarray(obj) - pos

    def turned_forward(obj, pos, quat):
        return quat_to_matrix(quat) @ (np.asarray(obj) - pos)

    def backwards(obj, pos, quat):
        return quat_to_matrix(quat).T @ (np.asarray(pos) - obj)

    fails(checks.check_to_container_frame, unturned, "turned 90 degrees", "not yet turned")
    message = fails(checks.check_to_container_frame, turned_forward, "inverse", "transpose")
    fails(checks.check_to_container_frame, backwards, "subtract the container's position")
    fails(checks.check_to_container_frame, lambda obj, pos, quat: np.zeros(2), "shape")
    # The feedback shows the answer's numbers, not the expected ones.
    obj = np.array([0.5, -0.2, 0.0]) + [0.03, 0.0, 0.01]
    want = lkenv.to_container_frame(obj, [0.5, -0.2, 0.0], checks.env._yaw_quat_xyzw(np.pi / 2))
    assert checks.common.fmt(want) not in message


def test_container_quaternions_match_pybullet() -> None:
    import pybullet as p

    assert np.allclose(checks.env._tilt_quat_xyzw(0.3, -0.2, 1.1), p.getQuaternionFromEuler([0.3, -0.2, 1.1]))
    assert np.allclose(checks.env._yaw_quat_xyzw(0.7), p.getQuaternionFromEuler([0.0, 0.0, 0.7]))


def test_rests_inside(capsys: pytest.CaptureFixture[str]) -> None:
    passes(checks.check_rests_inside, lkenv.rests_inside, capsys)

    def no_abs(local, half, floor, z_tolerance_m=lkenv.INSIDE_Z_TOLERANCE_M):
        x, y, z = local
        return bool(x <= half[0] and y <= half[1] and abs(z - floor) <= z_tolerance_m)

    def no_floor(local, half, floor, z_tolerance_m=lkenv.INSIDE_Z_TOLERANCE_M):
        return bool(abs(local[0]) <= half[0] and abs(local[1]) <= half[1])

    def fixed_tolerance(local, half, floor, z_tolerance_m=lkenv.INSIDE_Z_TOLERANCE_M):
        return lkenv.rests_inside(local, half, floor)

    fails(checks.check_rests_inside, no_abs, "returned True", "along -x", r"\|x\| <= h_x")
    fails(checks.check_rests_inside, no_floor, "hovering", "z_tolerance_m of the floor")
    fails(checks.check_rests_inside, fixed_tolerance, "tighter", "use the z_tolerance_m you are given")
    fails(checks.check_rests_inside, lambda *args, **kwargs: 1, "return True or False")


# --------------------------------------------------------------------------- 02


def test_waypoint(capsys: pytest.CaptureFixture[str]) -> None:
    passes(checks.check_waypoint, oracle.waypoint, capsys)

    up = np.array([0.0, 0.0, oracle.APPROACH_HEIGHT_M])

    def no_press(env, step):
        target, release = oracle.waypoint(env, step)
        return (env.grasp_point(env.instruction.pick), 0) if step == 1 else (target, release)

    def swapped_drop(env, step):
        pick, place = env.instruction.pick, env.instruction.place
        if step >= 2:
            return env.drop_point(pick, place) + (up if step == 2 else 0), int(step == 3)
        return oracle.waypoint(env, step)

    def always_released(env, step):
        return oracle.waypoint(env, step)[0], 1

    def hard_coded(env, step):  # the numbers of the first scene, whatever the scene
        first = checks.oracle.PlanningScene(checks.common.STAR, checks.common.PAN, (0.52, 0.17, 0.0), (0.54, -0.18, 0.0))
        return oracle.waypoint(first, step)

    def into_the_table(env, step):  # pressed PRESS_DEPTH_M down without stopping at the table top
        if step == 1:
            return env.grasp_point(env.instruction.pick) - [0.0, 0.0, oracle.PRESS_DEPTH_M], 0
        return oracle.waypoint(env, step)

    fails(checks.check_waypoint, no_press, "action 2", "grasp point itself", "PRESS_DEPTH_M below")
    fails(checks.check_waypoint, into_the_table, "action 2", "below the table top", "never below the table top")
    fails(checks.check_waypoint, swapped_drop, "action 3", "arguments swapped", "container first")
    fails(checks.check_waypoint, always_released, "action 1", "release flag", "must stay on")
    fails(checks.check_waypoint, hard_coded, "red block")
    fails(checks.check_waypoint, lambda env, step: oracle.waypoint(env, step)[0], r"return \(target, release\)")


def test_planning_scene_follows_the_env() -> None:
    """The made-up scene of check_waypoint answers like the simulator: lifted grasp, drop above the floor."""
    scene = checks.oracle.PlanningScene(checks.common.STAR, checks.common.PAN, (0.5, 0.1, 0.0), (0.5, -0.1, 0.0))
    assert scene.grasp_point(checks.common.STAR)[2] > 0.0
    assert scene.drop_point(checks.common.PAN, checks.common.STAR)[2] > scene.drop_point(checks.common.PAN, checks.common.PAN)[2] - 1.0
    with pytest.raises(KeyError, match="not in this scene"):
        scene.grasp_point(("red", "block"))


def test_yaw_quat(capsys: pytest.CaptureFixture[str]) -> None:
    passes(checks.check_yaw_quat, oracle.yaw_quat, capsys)
    passes(checks.check_yaw_quat, lambda yaw: -oracle.yaw_quat(yaw), capsys)  # -q is the same turn
    fails(checks.check_yaw_quat, lambda yaw: oracle.yaw_quat(-yaw), "yaw_quat\\(0.400\\)", "other way")
    fails(checks.check_yaw_quat, lambda yaw: oracle.yaw_quat(2 * yaw), "half angles")
    fails(checks.check_yaw_quat, lambda yaw: np.roll(oracle.yaw_quat(yaw), 1), r"\(x, y, z, w\)")
    fails(checks.check_yaw_quat, lambda yaw: np.array([0.0, 0.0, np.sin(yaw / 2), np.cos(yaw / 2)]),
          "straight down")
    fails(checks.check_yaw_quat, lambda yaw: 2 * oracle.yaw_quat(yaw), "norm 2.0000")


# --------------------------------------------------------------------------- 03


def test_failure_filter(capsys: pytest.CaptureFixture[str]) -> None:
    passes(checks.check_failure_filter, episodes.failure_reason, capsys)

    def any_success(actions, infos):
        return None if any(info["success"] for info in infos) else "no success"

    def last_success_only(actions, infos):
        return None if infos[-1]["success"] else "f_eval = 0"

    fails(checks.check_failure_filter, any_success, "kept an episode that passed f_eval in the middle",
          "last observation")
    fails(checks.check_failure_filter, last_success_only, "kept an episode that ended in success after three",
          "four actions")
    fails(checks.check_failure_filter, lambda actions, infos: not infos[-1]["success"], "return None to keep")


def test_algorithm_1(capsys: pytest.CaptureFixture[str]) -> None:
    passes(checks.check_algorithm_1, demos.algorithm_1, capsys)

    def keeps_failures(env, n, seed=0):
        kept = []
        for attempt in range(n):
            observations, actions, _ = oracle.run_episode(env, seed=demos.episode_seed(seed, attempt))
            kept.append((attempt, observations, actions))
        return kept, []

    def plain_seeds(env, n, seed=0):
        kept, failed, attempt = [], [], 0
        while len(kept) < n:
            observations, actions, infos = oracle.run_episode(env, seed=seed + attempt)
            if episodes.failure_reason(actions, infos) is None:
                kept.append((attempt, observations, actions))
            else:
                failed.append(attempt)
            attempt += 1
        return kept, failed

    fails(checks.check_algorithm_1, keeps_failures, r"kept attempt\(s\) \[0, 2\]", "f_eval rejects")
    fails(checks.check_algorithm_1, plain_seeds, "episode_seed")
    fails(checks.check_algorithm_1, lambda env, n, seed=0: None, r"return \(kept, failed\)")


# --------------------------------------------------------------------------- 04


def test_aligned_input(capsys: pytest.CaptureFixture[str]) -> None:
    torch.manual_seed(7)
    before = torch.rand(1)
    torch.manual_seed(7)
    passes(checks.check_aligned_input, embedding.aligned_input, capsys)
    assert torch.equal(torch.rand(1), before)  # the check leaves the student's random stream alone

    def unscaled(rgb, masks, table):
        image = rgb.movedim(-1, -3).float()
        return image if table is None else torch.cat([image, table(masks)], dim=-3)

    def embedding_first(rgb, masks, table):
        image = rgb.movedim(-1, -3).float() / 255
        return image if table is None else torch.cat([table(masks), image], dim=-3)

    def batch_only(rgb, masks, table):  # dim=1 works for (B, H, W, 3) only
        image = rgb.permute(0, 3, 1, 2).float() / 255 if rgb.dim() == 4 else rgb.movedim(-1, 1).float() / 255
        return image if table is None else torch.cat([image, table(masks)], dim=1)

    def reshaped(rgb, masks, table):  # a reshape is not a transpose: the pixels get mixed up
        image = rgb.reshape(*rgb.shape[:-3], 3, *rgb.shape[-3:-1]).float() / 255
        return image if table is None else torch.cat([image, table(masks)], dim=-3)

    fails(checks.check_aligned_input, unscaled, "up to 2\\d\\d", "scale")
    fails(checks.check_aligned_input, embedding_first, "RGB channels first")
    fails(checks.check_aligned_input, batch_only, "raised RuntimeError", "stacks of 4 frames")
    fails(checks.check_aligned_input, reshaped, "mixing pixels up")
    fails(checks.check_aligned_input, lambda rgb, masks, table: rgb.movedim(-1, -3), "dtype torch.uint8")


def test_normalize_pos(capsys: pytest.CaptureFixture[str]) -> None:
    passes(checks.check_normalize_pos, policy.normalize_pos, capsys)
    low = torch.tensor(lkenv.WORKSPACE_M[:, 0], dtype=torch.float32)
    span = torch.tensor(lkenv.WORKSPACE_M[:, 1] - lkenv.WORKSPACE_M[:, 0], dtype=torch.float32)
    fails(checks.check_normalize_pos, lambda pos: (pos - low) / span, "low corner", r"onto \[0, 1\]")
    fails(checks.check_normalize_pos, lambda pos: pos / span, "low corner", "must map to -1")
    fails(checks.check_normalize_pos, lambda pos: (2 * (pos - low) / span - 1).tolist(), "return a tensor")


def test_bc_loss(capsys: pytest.CaptureFixture[str]) -> None:
    passes(checks.check_bc_loss, policy.bc_loss, capsys)

    def summed_pos(pred, target, weights=(1.0, 1.0, 1.0)):
        total, terms = policy.bc_loss(pred, target, weights)
        terms = dict(terms, pos=((target["pos"] - pred["pos"]) ** 2).sum(-1).mean())
        return total, terms

    def broadcast_release(pred, target, weights=(1.0, 1.0, 1.0)):
        terms = {"pos": ((target["pos"] - pred["pos"]) ** 2).mean(), "rot": ((target["rot"] - pred["rot"]) ** 2).mean(),
                 "release": ((target["release"] - pred["release"]) ** 2).mean()}
        return sum(w * t for w, t in zip(weights, terms.values())), terms

    def unweighted(pred, target, weights=(1.0, 1.0, 1.0)):
        _, terms = policy.bc_loss(pred, target, weights)
        return sum(terms.values()), terms

    def detached(pred, target, weights=(1.0, 1.0, 1.0)):
        total, terms = policy.bc_loss(pred, target, weights)
        return total.detach().item(), terms

    fails(checks.check_bc_loss, summed_pos, "pos term", "sums the 3 squared differences", r"\(1\)")
    fails(checks.check_bc_loss, broadcast_release, "release term", r"shape \(5, 1\)", "broadcasts")
    fails(checks.check_bc_loss, unweighted, "weights \\(2, 0.5, 3\\)", "weighted sum")
    fails(checks.check_bc_loss, detached, "no gradient")
    fails(checks.check_bc_loss, lambda pred, target, weights: policy.bc_loss(pred, target, weights)[0],
          r"return \(total, terms\)")


# --------------------------------------------------------------------------- 05


def test_stack_frames(capsys: pytest.CaptureFixture[str]) -> None:
    passes(checks.check_stack_frames, stacking.stack_frames, capsys)

    def newest_first(history, n):
        return stacking.stack_frames(history, n)[::-1]

    def no_padding(history, n):
        return list(history[-n:])

    def padded_with_none(history, n):
        return [None] * (n - len(history)) + list(history[-n:])

    def padded_with_last(history, n):
        return [history[-1]] * (n - len(history)) + list(history[-n:])

    fails(checks.check_stack_frames, newest_first, "oldest first")
    fails(checks.check_stack_frames, no_padding, "returned 1 entries", "n=4")
    fails(checks.check_stack_frames, padded_with_none, "not an entry of history")
    fails(checks.check_stack_frames, padded_with_last, "copies of the first")


def test_early_fusion(capsys: pytest.CaptureFixture[str]) -> None:
    passes(checks.check_early_fusion, stacking.early_fusion, capsys)
    fails(checks.check_early_fusion, lambda f: f.transpose(1, 2).reshape(f.shape[0], -1, *f.shape[3:]),
          "interleaves", "frame 0's first")
    fails(checks.check_early_fusion, lambda f: f.reshape(-1, *f.shape[2:]), r"\(B, n·C, H, W\)")
    fails(checks.check_early_fusion, lambda f: f.permute(0, 1, 2, 4, 3).reshape(f.shape[0], -1, *f.shape[3:]),
          "pixels are mixed up")


# --------------------------------------------------------------------------- 06


def test_cosine_similarity(capsys: pytest.CaptureFixture[str]) -> None:
    from labkit import language

    passes(checks.check_cosine_similarity, language.cosine_similarity, capsys)

    def unit(x, dim=-1):
        return x / x.norm(dim=dim, keepdim=True)

    message = fails(checks.check_cosine_similarity, lambda a, b: a @ b.T, r"b of shape \(3, 3\)", "plain dot products",
                    r"\[-1, 1\]")
    fails(checks.check_cosine_similarity, lambda a, b: unit(a, 0) @ unit(b, 0).T, "each column", "dim=-1")
    fails(checks.check_cosine_similarity, lambda a, b: unit(a) @ unit(b), r"b of shape \(3, 3\)", r"a @ b\.T")
    fails(checks.check_cosine_similarity, lambda a, b: unit(a) @ b.T, "only one of a and b")
    fails(checks.check_cosine_similarity, lambda a, b: unit(b) @ unit(a).T, "swapped")
    fails(checks.check_cosine_similarity, lambda a, b: (unit(a) @ unit(b).T).tolist(), "return a tensor")
    # The feedback shows the answer's numbers, never a cosine it should have found (those lie in [-1, 1]).
    assert all(abs(float(x)) > 1 for x in re.findall(r"-?\d+\.\d+", message)), message


def test_mean_pool(capsys: pytest.CaptureFixture[str]) -> None:
    from labkit import language

    passes(checks.check_mean_pool, language.mean_pool, capsys)

    def with_padding(h, mask):
        return h.mean(dim=1)

    def padded_length(h, mask):
        return (h * mask.unsqueeze(-1)).sum(dim=1) / h.shape[1]

    def summed(h, mask):
        return (h * mask.unsqueeze(-1)).sum(dim=1)

    def vector_axis(h, mask):
        return (h * mask.unsqueeze(-1)).mean(dim=-1)

    def batch_axis(h, mask):
        return (h * mask.unsqueeze(-1)).sum(dim=0) / mask.sum(dim=0).unsqueeze(-1)

    fails(checks.check_mean_pool, with_padding, "5 and 3 tokens", "padding tokens are included")
    fails(checks.check_mean_pool, padded_length, "5 and 3 tokens", "divides by T", "real tokens")
    fails(checks.check_mean_pool, summed, "one text of 3 tokens", "the sum over the real tokens")
    fails(checks.check_mean_pool, vector_axis, r"shape \(1, 3\)", "vector axis", "token axis")
    fails(checks.check_mean_pool, batch_axis, r"shape \(3, 4\)", r"\(B, d\)")
    fails(checks.check_mean_pool, lambda h, mask: (h * mask.unsqueeze(-1)).sum(dim=1) / mask.sum(dim=1),
          "raised RuntimeError", "keepdim=True")  # (B, d) / (B,) broadcasts wrongly
    fails(checks.check_mean_pool, lambda h, mask: language.mean_pool(h, mask).numpy().tolist(), "return a tensor")


# --------------------------------------------------------------------------- notebook 07

def test_check_success_interval(capsys: pytest.CaptureFixture[str]) -> None:
    from labkit.stats import Z_95, success_interval

    passes(checks.check_success_interval, success_interval, capsys)

    def wald(k, n):
        p = k / n
        half = Z_95 * np.sqrt(p * (1 - p) / n)
        return p - half, p + half

    fails(checks.check_success_interval, wald, "85/100", "Wald", "Wilson")
    fails(checks.check_success_interval, lambda k, n: tuple(100 * v for v in success_interval(k, n)), "percent")
    fails(checks.check_success_interval, lambda k, n: success_interval(k, n)[::-1], "low is above high")
    fails(checks.check_success_interval, lambda k, n: k / n, "two numbers")


def test_check_average_success(capsys: pytest.CaptureFixture[str]) -> None:
    from labkit.stats import average_success

    passes(checks.check_average_success, average_success, capsys)

    def strict(history, from_epoch):
        rates = [h["success_rate"] for h in history if "success_rate" in h and h["epoch"] > from_epoch]
        return sum(rates) / len(rates)

    def zeros(history, from_epoch):
        rates = [h.get("success_rate", 0.0) for h in history if h["epoch"] >= from_epoch]
        return sum(rates) / len(rates)

    fails(checks.check_average_success, strict, "from epoch 10", "leaves out")
    fails(checks.check_average_success, zeros, "as 0 %")
    fails(checks.check_average_success, lambda h, e: max(r.get("success_rate", 0) for r in h), "average")


# --------------------------------------------------------------------------- time limit (issue 17)


# --------------------------------------------------------------------------- 08


def test_check_lookalikes(capsys: pytest.CaptureFixture[str]) -> None:
    from labkit import catalog, tasks

    passes(checks.check_lookalikes, tasks.lookalikes, capsys)
    fails(checks.check_lookalikes, lambda pick, place: [*tasks.lookalikes(pick, place), pick],
          "lists a named item itself")
    fails(checks.check_lookalikes, lambda pick, place: [i for i in tasks.lookalikes(pick, place) if i[0] != pick[0]],
          "it misses the cyan [\\w -]+, which shares the color of the cyan star")  # forgot the same color
    fails(checks.check_lookalikes, lambda pick, place: [i for i in catalog.ITEMS[:3]],  # not look-alikes at all
          "shares neither a color nor a shape")


def test_check_wording_of(capsys: pytest.CaptureFixture[str]) -> None:
    from labkit import tasks

    passes(checks.check_wording_of, tasks.wording_of, capsys)
    fails(checks.check_wording_of, lambda sentence, i: sentence.replace(i.pick[1], "{pick}").replace(i.place[1], "{place}"),
          "replace the whole names")  # only the shapes
    fails(checks.check_wording_of, lambda sentence, i: sentence.replace(" ".join(i.pick), "{place}")
          .replace(" ".join(i.place), "{pick}"), "in that order")
    fails(checks.check_wording_of, lambda sentence, i: sentence, "keeps '\\{pick\\}' and '\\{place\\}'")


def test_check_hovering_near(capsys: pytest.CaptureFixture[str]) -> None:
    from labkit import dagger

    passes(checks.check_hovering_near, dagger.hovering_near, capsys)
    fails(checks.check_hovering_near, lambda tip, point: bool(np.hypot(*(tip - point)[:2]) <= tip[2] - point[2]),
          "above the band")  # no band
    fails(checks.check_hovering_near, lambda tip, point: bool(
        0.05 <= tip[2] - point[2] <= 0.15 and np.linalg.norm(tip - point) <= tip[2] - point[2]), "x and y only")
    fails(checks.check_hovering_near, lambda tip, point: True, "flatter than 45")
    fails(checks.check_hovering_near, lambda tip, point: 1, "return True or False")


def test_check_dagger_loop(capsys: pytest.CaptureFixture[str]) -> None:
    import dagger_loops as loops  # tests/dagger_loops.py

    from labkit import dagger

    passes(checks.check_dagger_loop, dagger.dagger_loop, capsys)
    fails(checks.check_dagger_loop, loops.policy_zero_every_round, "rounds=3", "latest one")
    fails(checks.check_dagger_loop, loops.latest_round_only, "round 2 retrained on its own episodes only", "aggregates")
    fails(checks.check_dagger_loop, loops.rounds_from_zero, "numbered 1 to rounds")
    fails(checks.check_dagger_loop, loops.no_round_zero, "starts with round 0's policy")


# The limit needs no SIGALRM (labkit 0.7): the answer runs in a thread the check watches, on every
# platform (tests/test_attacks_checks.py attacks it: bare-except loops, other threads, no SIGALRM).


def test_a_check_stops_an_answer_that_loops_forever(monkeypatch: pytest.MonkeyPatch) -> None:
    from labkit.course.checks import common

    monkeypatch.setattr(common, "TIME_LIMIT_S", 0.5)

    def my_release_rule(release, held, under):
        while True:
            pass

    with pytest.raises(CheckFailed, match=r"your function ran for more than 0\.5 s: does it loop forever\?"):
        checks.check_release_rule(my_release_rule)


def test_the_limit_is_not_swallowed_by_the_answer(monkeypatch: pytest.MonkeyPatch) -> None:
    """An answer that catches every Exception in its loop is stopped all the same."""
    from labkit.course.checks import common

    monkeypatch.setattr(common, "TIME_LIMIT_S", 0.5)

    def my_cosine_similarity(a, b):
        while True:
            try:
                pass
            except Exception:
                pass

    with pytest.raises(CheckFailed, match="does it loop forever"):
        checks.check_cosine_similarity(my_cosine_similarity)


def test_the_limit_leaves_the_alarm_as_it_was(capsys: pytest.CaptureFixture[str]) -> None:
    import signal

    if not hasattr(signal, "SIGALRM"):
        pytest.skip("no SIGALRM to leave alone (Windows)")
    before = signal.getsignal(signal.SIGALRM)
    passes(checks.check_success_interval, stats_success_interval(), capsys)
    assert signal.getsignal(signal.SIGALRM) is before
    assert signal.getitimer(signal.ITIMER_REAL) == (0.0, 0.0)


def test_a_check_runs_outside_the_main_thread(capsys: pytest.CaptureFixture[str]) -> None:
    import threading

    errors: list[BaseException] = []

    def run() -> None:
        try:
            checks.check_success_interval(stats_success_interval())
        except BaseException as error:  # noqa: BLE001 - reported below
            errors.append(error)

    thread = threading.Thread(target=run)
    thread.start()
    thread.join()
    assert errors == []
    assert "cases pass" in capsys.readouterr().out


def test_every_check_has_a_time_limit() -> None:
    for name in checks.__all__:
        if name.startswith("check_"):
            check = getattr(checks, name)
            assert check.__code__.co_name == "limited" and check.__wrapped__.__name__ == name, f"{name} has no @time_limit"


def stats_success_interval():
    from labkit.stats import success_interval

    return success_interval
