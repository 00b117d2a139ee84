"""The one episode format (labkit.rollouts): demonstrations keep their bytes, saved rollouts use the
same arrays, and every file written before still loads."""

from __future__ import annotations

import io
import json
import zipfile
from pathlib import Path

import numpy as np
import pytest

from labkit import rollouts
from labkit.env import PutInEnv
from labkit.oracle import Oracle
from labkit.rollouts import EPISODE_ARRAYS, ROLLOUT_ARRAYS, DemoFormatError, Rollout, load_episode

REPO = Path(__file__).resolve().parents[1]
#: A kept failure shipped in git, written by the Rollout.save of labkit 0.6.0 (the legacy layout).
SHIPPED_FAILURE = REPO / "data/results/failures/gen_lookalikes_seed3000013.npz"
SIZE = (16, 32)


def made_up_episode(actions: int, seed: int = 0) -> tuple[list[dict], list[dict], list[dict]]:
    """Observations, actions and infos of the env's kinds and dtypes, without a simulator."""
    rng = np.random.default_rng(seed)
    h, w = SIZE
    observations = [{"rgb_top": rng.integers(0, 256, (h, w, 3), np.uint8), "seg_top": rng.integers(0, 9, (h, w), np.uint8),
                     "rgb_front": rng.integers(0, 256, (h, w, 3), np.uint8),
                     "seg_front": rng.integers(0, 9, (h, w), np.uint8),
                     "ee_state": np.array([1.0, 0.0] if t < 2 else [0.0, 1.0], np.float32)}
                    for t in range(actions + 1)]
    moves = [{"pos": rng.uniform(-0.5, 0.5, 3).astype(np.float32), "rot": np.array([1, 0, 0, 0], np.float32),
              "release": int(t == actions - 1)} for t in range(actions)]
    infos = [{"instruction": "put the cyan star into the pink pan", "success": False, "failure": None,
              "holding": "cyan star" if 2 <= t else None, "reached": True, "pos_error_m": 0.001 * t,
              "physics_steps": 100 + t, "actions": t} for t in range(actions + 1)]
    return observations, moves, infos


# --------------------------------------------------------------------------- the layouts as labkit 0.6.0 wrote them


def demo_file_bytes_of_0_6_0(path: Path, observations, actions, infos, attempt: int, seed: int) -> bytes:
    """A demonstration file exactly as labkit.episodes wrote it before the format moved (frozen here)."""
    arrays = {key: np.stack([obs[key] for obs in observations])
              for key in ("rgb_top", "rgb_front", "seg_top", "seg_front", "ee_state")}
    arrays["action_pos"] = np.stack([np.asarray(a["pos"], np.float32) for a in actions])
    arrays["action_rot"] = np.stack([np.asarray(a["rot"], np.float32) for a in actions])
    arrays["action_release"] = np.array([int(a["release"]) for a in actions], np.uint8)
    arrays["pos_error_m"] = np.array([i["pos_error_m"] for i in infos[1:]], np.float32)
    arrays["physics_steps"] = np.array([i["physics_steps"] for i in infos[1:]], np.int32)
    arrays["instruction"] = np.array(infos[0]["instruction"])
    arrays["attempt"] = np.array(attempt, np.int64)
    arrays["seed"] = np.array(seed, np.int64)
    with open(path, "wb") as raw, zipfile.ZipFile(raw, "w", allowZip64=True) as archive:
        for key in sorted(arrays):
            buffer = io.BytesIO()
            np.lib.format.write_array(buffer, np.asarray(arrays[key], order="C"), allow_pickle=False)
            info = zipfile.ZipInfo(f"{key}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.external_attr = 0o644 << 16
            archive.writestr(info, buffer.getvalue(), compress_type=zipfile.ZIP_DEFLATED, compresslevel=1)
    return path.read_bytes()


def save_as_0_6_0(r: Rollout, path: Path) -> None:
    """``Rollout.save`` of labkit 0.6.0 (frozen here): ``obs_<key>``, int64 releases, a JSON header."""
    arrays = {f"obs_{key}": np.stack([o[key] for o in r.observations]) for key in r.observations[0]}
    if r.actions:
        arrays["action_pos"] = np.stack([np.asarray(a["pos"], np.float32) for a in r.actions])
        arrays["action_rot"] = np.stack([np.asarray(a["rot"], np.float32) for a in r.actions])
        arrays["action_release"] = np.array([int(a["release"]) for a in r.actions], np.int64)
    header = {"instruction": r.instruction, "seed": r.seed, "success": r.success, "failure": r.failure, "infos": r.infos}
    arrays["header"] = np.array(json.dumps(header))
    np.savez_compressed(path, **arrays)


def assert_same_rollout(got: Rollout, want: Rollout) -> None:
    assert (got.instruction, got.seed, got.success, got.failure) == (want.instruction, want.seed, want.success,
                                                                     want.failure)
    assert got.infos == want.infos and len(got.observations) == len(want.observations)
    for a, b in zip(got.observations, want.observations):
        assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) and a[k].dtype == b[k].dtype for k in a)
    assert len(got.actions) == len(want.actions)
    for a, b in zip(got.actions, want.actions):
        assert np.array_equal(a["pos"], b["pos"]) and np.array_equal(a["rot"], b["rot"])
        assert int(a["release"]) == int(b["release"])


# --------------------------------------------------------------------------- demonstrations


def test_a_demonstration_file_has_the_bytes_it_had_before_the_format_moved(tmp_path):
    observations, actions, infos = made_up_episode(rollouts.ACTIONS_PER_EPISODE)
    before = demo_file_bytes_of_0_6_0(tmp_path / "old.npz", observations, actions, infos, attempt=7, seed=1234)
    rollouts.write_npz_atomic(tmp_path / "new.npz", rollouts.episode_arrays(observations, actions, infos, 7, 1234))
    assert (tmp_path / "new.npz").read_bytes() == before
    arrays = load_episode(tmp_path / "new.npz", *SIZE)
    assert set(arrays) == set(EPISODE_ARRAYS) and int(arrays["attempt"]) == 7


def test_a_demonstration_file_reads_as_a_rollout(tmp_path):
    observations, actions, infos = made_up_episode(rollouts.ACTIONS_PER_EPISODE)
    path = tmp_path / "episode_000003.npz"
    rollouts.write_npz_atomic(path, rollouts.episode_arrays(observations, actions, infos, 3, 99))
    demo = Rollout.load(path)
    assert demo.success and demo.failure is None and demo.seed == 99 and demo.instruction == infos[0]["instruction"]
    assert_same_rollout(demo, Rollout(demo.instruction, 99, observations, actions, True, None, []))


# --------------------------------------------------------------------------- saved rollouts


@pytest.mark.parametrize("steps, failure", [(4, None), (8, "the cyan star left the table"), (0, None)])
def test_a_saved_rollout_is_an_episode_file_and_loads_back(tmp_path, steps, failure):
    observations, actions, infos = made_up_episode(steps)
    r = Rollout(infos[0]["instruction"], 5, observations, actions, failure is None and steps > 0, failure, infos)
    path = r.save(tmp_path / "r.npz")
    assert_same_rollout(Rollout.load(path), r)
    with np.load(path, allow_pickle=False) as data:
        arrays = {name: data[name] for name in data.files}
    assert set(arrays) == (set(EPISODE_ARRAYS) - {"attempt"}) | set(ROLLOUT_ARRAYS)
    for name, (dtype, shape) in {**EPISODE_ARRAYS, **ROLLOUT_ARRAYS}.items():
        if name in arrays:
            got = arrays[name]
            assert got.dtype.kind == "U" if dtype == "str" else got.dtype == np.dtype(dtype), name
            assert got.ndim == len(shape), name
    assert len(arrays["rgb_top"]) == steps + 1 and len(arrays["action_pos"]) == len(arrays["pos_error_m"]) == steps
    with zipfile.ZipFile(path) as archive:  # the demonstrations' writer: fixed timestamps
        assert {info.date_time for info in archive.infolist()} == {rollouts.ZIP_EPOCH}
    again = r.save(tmp_path / "again.npz")
    assert again.read_bytes() == path.read_bytes()  # the same rollout, the same bytes


def test_a_saved_rollout_is_not_a_demonstration(tmp_path):
    observations, actions, infos = made_up_episode(rollouts.ACTIONS_PER_EPISODE)
    path = Rollout(infos[0]["instruction"], 5, observations, actions, True, None, infos).save(tmp_path / "r.npz")
    with pytest.raises(DemoFormatError, match="attempt"):
        load_episode(path, *SIZE)


def test_an_oracle_rollout_round_trips(tmp_path):
    env = PutInEnv(image_size=SIZE)
    try:
        oracle = Oracle(env, seed=3)
        r = rollouts.rollout(env, lambda history, instruction: oracle.act(history[-1]), 3,
                             max_actions=rollouts.ACTIONS_PER_EPISODE)
    finally:
        env.close()
    assert len(r.actions) == rollouts.ACTIONS_PER_EPISODE and len(r.infos) == len(r.observations)
    assert_same_rollout(Rollout.load(r.save(tmp_path / "oracle.npz")), r)


def test_a_rollout_that_cannot_be_saved_says_why(tmp_path):
    observations, actions, infos = made_up_episode(2)
    with pytest.raises(ValueError, match="one info per observation"):
        Rollout("x", 0, observations, actions, False, None, infos[:1]).save(tmp_path / "r.npz")
    with pytest.raises(ValueError, match="lack"):
        Rollout("x", 0, [{"rgb_top": o["rgb_top"]} for o in observations], actions, False, None, infos).save(
            tmp_path / "r.npz")
    assert not list(tmp_path.iterdir())


# --------------------------------------------------------------------------- files written before


def test_a_rollout_saved_by_labkit_0_6_0_still_loads(tmp_path):
    observations, actions, infos = made_up_episode(6)
    r = Rollout(infos[0]["instruction"], 11, observations, actions, False, "the cyan star left the table", infos)
    save_as_0_6_0(r, tmp_path / "old.npz")
    loaded = Rollout.load(tmp_path / "old.npz")
    assert_same_rollout(loaded, r)
    again = Rollout.load(loaded.save(tmp_path / "new.npz"))  # re-saved in today's layout: the same rollout
    assert_same_rollout(again, r)


def test_the_shipped_failures_still_load():
    assert SHIPPED_FAILURE.exists(), "the shipped failure this test reads moved: pick another under data/results/"
    r = Rollout.load(SHIPPED_FAILURE)
    assert r.seed == 3000013 and not r.success and r.instruction == "put the blue block into the green box"
    assert len(r.observations) == len(r.actions) + 1 == len(r.infos)
    assert r.observations[0]["rgb_top"].dtype == np.uint8 and r.observations[0]["rgb_top"].shape[-1] == 3
    for path in sorted((REPO / "data/results/failures").glob("*.npz")):
        loaded = Rollout.load(path)
        assert len(loaded.observations) == len(loaded.actions) + 1, path.name


def test_what_is_not_a_rollout_is_refused(tmp_path):
    (tmp_path / "junk.npz").write_bytes(b"not a rollout")
    np.save(tmp_path / "array.npy", np.zeros(3))
    np.savez(tmp_path / "other.npz", x=np.zeros(3))
    for name in ("junk.npz", "array.npy", "other.npz"):
        with pytest.raises(ValueError, match="not a readable labkit rollout"):
            Rollout.load(tmp_path / name)
    with pytest.raises(FileNotFoundError, match="no rollout at .*missing.npz"):  # as every labkit reader says it
        Rollout.load(tmp_path / "missing.npz")
