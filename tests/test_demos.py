"""Stage 3: Algorithm 1 keeps the same data however it is run, and the loader is safe and cheap."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

import labkit
from labkit import catalog
from labkit import episodes as ep
from labkit import rollouts
from labkit.dataset import DemoDataset, collect_demos
from labkit.demos import SettingsMismatchError, episode_seed
from labkit.folderlock import LOCK_FILE
from labkit.rollouts import DemoFormatError

SMALL = (32, 64)
N = 8
REPO = Path(__file__).resolve().parents[1]


def folder_contents(path: Path) -> dict[str, bytes]:
    """Every file a collection leaves, by name (meta.json without the version-dependent field)."""
    out = {f.name: f.read_bytes() for f in sorted(path.iterdir()) if f.name != "meta.json"}
    meta = json.loads((path / "meta.json").read_text())
    out["meta.json"] = json.dumps({k: v for k, v in meta.items() if k != "labkit_version"}, sort_keys=True).encode()
    return out


def assert_same_folder(path: Path, reference: Path) -> None:
    """Byte-for-byte equal folders; on failure, say which files and arrays differ."""
    got, want = folder_contents(path), folder_contents(reference)
    if got == want:
        return
    problems = [f"only in one: {sorted(set(got) ^ set(want))}"]
    for name in sorted(set(got) & set(want)):
        if got[name] != want[name]:
            if name.endswith(".npz"):
                with np.load(path / name) as a, np.load(reference / name) as b:
                    problems.append(f"{name}: {[k for k in a.files if not np.array_equal(a[k], b[k])]}")
            else:
                problems.append(f"{name}: {got[name][:300]!r} != {want[name][:300]!r}")
    pytest.fail("\n".join(problems))


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> Path:
    """An uninterrupted, single-process collection: what every other way of running must equal."""
    path = tmp_path_factory.mktemp("ref") / "demos"
    ds = collect_demos(path, N, seed=0, workers=1, image_size=SMALL)
    assert ds.summary.complete and ds.summary.kept == N
    return path


def test_layout_on_disk(reference):
    names = sorted(f.name for f in reference.iterdir() if f.name != LOCK_FILE)  # (the folder's lock file stays)
    assert names[-1] == "meta.json" and len([n for n in names if n.endswith(".npz")]) == N
    meta = json.loads((reference / "meta.json").read_text())
    s = meta["settings"]
    assert (s["format_version"], s["image_size"], s["n_distractors"], s["seed"]) == (rollouts.FORMAT_VERSION, list(SMALL), 1, 0)
    assert s["renderer"] == labkit.env.RENDERER and meta["labkit_version"] == labkit.__version__
    assert meta["complete"] and meta["n"] == N
    with np.load(reference / names[0]) as z:
        assert int(z["seed"]) == episode_seed(0, int(z["attempt"]))


def test_two_workers_keep_the_same_data(reference, tmp_path):
    collect_demos(tmp_path / "w2", N, seed=0, workers=2, image_size=SMALL)
    assert_same_folder(tmp_path / "w2", reference)  # byte for byte, no extras


def test_resume_after_a_stop_equals_an_uninterrupted_run(reference, tmp_path):
    first = collect_demos(tmp_path / "r", N, seed=0, image_size=SMALL, max_attempts=3).summary
    assert not first.complete and first.attempts == 3
    again = collect_demos(tmp_path / "r", N, seed=0, image_size=SMALL).summary
    assert again.complete and again.new_attempts == N - 3
    assert_same_folder(tmp_path / "r", reference)


def test_the_progress_bar_counts_the_episodes_on_disk_as_done(reference, tmp_path, capsys):
    """A resumed collection's bar starts at what is on disk, so its rate is of the episodes rolled
    out now (a fully cached run once showed some 100,000 demos/s)."""
    shutil.copytree(reference, tmp_path / "c")
    for stale in (tmp_path / "c").glob(".*.tmp"):
        stale.unlink()
    sorted((tmp_path / "c").glob("*.npz"))[-1].unlink()  # one episode lost
    capsys.readouterr()
    assert collect_demos(tmp_path / "c", N, seed=0, image_size=SMALL).summary.new_attempts == 1
    bar = capsys.readouterr().err
    assert f"{N - 1}/{N}" in bar and f"{N}/{N}" in bar
    collect_demos(tmp_path / "c", N, seed=0, image_size=SMALL)
    bar = capsys.readouterr().err
    assert f"{N}/{N}" in bar and "?demo/s" in bar, bar  # nothing rolled out: no rate
    assert_same_folder(tmp_path / "c", reference)


def test_growing_n_extends_the_same_sequence(reference, tmp_path):
    collect_demos(tmp_path / "g", N // 2, seed=0, workers=2, image_size=SMALL)
    collect_demos(tmp_path / "g", N, seed=0, image_size=SMALL)
    assert_same_folder(tmp_path / "g", reference)
    with pytest.raises(ValueError, match="not shrink"):
        collect_demos(tmp_path / "g", N - 1, seed=0, image_size=SMALL)


@pytest.mark.skipif(not hasattr(os, "killpg"), reason="kills a process group with SIGKILL (POSIX only)")
def test_resume_after_a_hard_kill(reference, tmp_path):
    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "labkit", "collect", "--n", str(N), "--out", str(out),
           "--workers", "2", "--image-size", "x".join(map(str, SMALL))]
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)  # its own group: the kill reaches its workers too
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None and len(list(out.glob("episode_*.npz"))) < 2:
        time.sleep(0.005)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL, "the collection finished before it could be killed"
    assert 2 <= len(list(out.glob("episode_*.npz"))) < N
    collect_demos(out, N, seed=0, workers=1, image_size=SMALL)
    assert_same_folder(out, reference)


def test_failures_are_dropped_counted_and_not_redone(tmp_path, monkeypatch):
    real = ep.run_episode
    doomed = {episode_seed(0, 1), episode_seed(0, 4)}
    calls = []

    def sometimes_failing(env, seed):
        calls.append(seed)
        observations, actions, infos = real(env, seed=seed)
        if seed in doomed:
            infos[-1] = {**infos[-1], "success": False}
        return observations, actions, infos

    monkeypatch.setattr(ep, "run_episode", sometimes_failing)
    summary = collect_demos(tmp_path / "f", 4, seed=0, image_size=SMALL).summary
    assert (summary.kept, summary.failed, summary.attempts) == (4, 2, 6)
    assert [int(a) for a in DemoDataset(tmp_path / "f").attempts] == [0, 2, 3, 5]
    record = json.loads((tmp_path / "f" / "failed.json").read_text())["failed"]
    assert [r["attempt"] for r in record] == [1, 4] and "f_eval" in record[0]["reason"]
    calls.clear()
    collect_demos(tmp_path / "f", 5, seed=0, image_size=SMALL)
    assert calls == [episode_seed(0, 6)]  # only the new attempt ran; failures were not retried


@pytest.mark.parametrize("change, message", [
    ({"n_distractors": 2}, "n_distractors: folder has 1, this run asks for 2"),
    ({"image_size": (48, 64)}, "image_size: folder has [32, 64], this run asks for [48, 64]"),
    ({"seed": 1, "image_size": SMALL}, "seed: folder has 0, this run asks for 1"),
])
def test_other_settings_on_an_existing_folder_are_refused(reference, tmp_path, change, message):
    shutil.copytree(reference, tmp_path / "d")
    kwargs = {"image_size": SMALL, **change}
    with pytest.raises(SettingsMismatchError) as error:
        collect_demos(tmp_path / "d", N, **kwargs)
    assert message in str(error.value)
    assert_same_folder(tmp_path / "d", reference)  # nothing touched


def test_bad_arguments_say_what_is_valid(tmp_path):
    with pytest.raises(TypeError, match="valid: n_distractors, image_size"):
        collect_demos(tmp_path / "x", 2, image_sise=SMALL)
    with pytest.raises(ValueError, match="positive integer"):
        collect_demos(tmp_path / "x", 0)
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "notes.txt").write_text("mine")
    with pytest.raises(FileExistsError, match="not a demonstration folder"):
        collect_demos(tmp_path / "busy", 2, image_size=SMALL)
    with pytest.raises(FileNotFoundError, match="meta.json not found"):
        DemoDataset(tmp_path / "nowhere")


@pytest.mark.parametrize("damage", ["truncate", "garbage", "wrong shape"])
def test_a_damaged_episode_file_is_named(reference, tmp_path, damage):
    shutil.copytree(reference, tmp_path / "d")
    victim = sorted((tmp_path / "d").glob("episode_*.npz"))[3]
    if damage == "truncate":
        victim.write_bytes(victim.read_bytes()[: victim.stat().st_size // 2])
    elif damage == "garbage":
        victim.write_bytes(os.urandom(2000))
    else:
        with np.load(victim) as z:
            arrays = dict(z)
        arrays["rgb_top"] = arrays["rgb_top"][:, :16]
        rollouts.write_npz_atomic(victim, arrays)
    with pytest.raises(DemoFormatError, match=victim.name):
        DemoDataset(tmp_path / "d")


def test_items_are_transitions_as_tensors(reference):
    ds = DemoDataset(reference)
    assert len(ds) == 4 * N == 4 * ds.episodes
    item = ds[5]  # episode 1, step 1
    h, w = SMALL
    assert item["rgb_top"].shape == (1, h, w, 3) and item["rgb_top"].dtype == torch.uint8
    assert item["seg_front"].shape == (1, h, w) and item["seg_front"].dtype == torch.uint8
    assert item["ee_state"].shape == (2,) and item["pos"].shape == (3,) and item["rot"].shape == (4,)
    assert item["release"].shape == (1,) and item["release"].dtype == torch.float32
    assert (int(item["episode"]), int(item["step"])) == (1, 1)
    catalog.parse_instruction(item["instruction"])
    observations, actions = ds.episode(1)
    assert np.array_equal(item["rgb_front"][0].numpy(), observations[1]["rgb_front"])
    assert np.array_equal(item["pos"].numpy(), actions[1]["pos"])
    assert [float(ds[4 + t]["release"]) for t in range(4)] == [0, 0, 0, 1]
    batch = next(iter(torch.utils.data.DataLoader(ds, batch_size=4)))
    assert batch["rgb_top"].shape == (4, 1, h, w, 3) and len(batch["instruction"]) == 4


def test_frame_stacking_is_indexing_not_copies(reference):
    flat, stacked = DemoDataset(reference, frames=1), DemoDataset(reference, frames=3)
    assert stacked.nbytes == flat.nbytes  # observations stored once, whatever `frames` is
    assert stacked.obs["rgb_top"].shape[0] == N * rollouts.OBSERVATIONS_PER_EPISODE
    assert stacked.frame_index.shape == (4 * N, 3)
    observations, _ = stacked.episode(2)
    for step, frames in [(0, [0, 0, 0]), (1, [0, 0, 1]), (2, [0, 1, 2]), (3, [1, 2, 3])]:
        item = stacked[2 * 4 + step]
        assert item["seg_top"].shape[0] == 3
        for slot, t in enumerate(frames):
            assert np.array_equal(item["rgb_top"][slot].numpy(), observations[t]["rgb_top"])
            assert np.array_equal(item["seg_top"][slot].numpy(), observations[t]["seg_top"])
    # the episode views alias the one stored copy
    assert np.shares_memory(observations[0]["rgb_top"], stacked.obs["rgb_top"])


def test_index_errors_and_bad_frames(reference):
    ds = DemoDataset(reference)
    with pytest.raises(IndexError):
        ds[len(ds)]
    with pytest.raises(ValueError, match="frames"):
        DemoDataset(reference, frames=0)


def test_collect_demos_keeps_what_the_textbook_loop_keeps(reference):
    env = labkit.PutInEnv(image_size=SMALL)
    kept, failed = labkit.demos.algorithm_1(env, N, seed=0)
    env.close()
    ds = DemoDataset(reference)
    assert [k for k, *_ in kept] == ds.attempts.tolist()
    for e, (_, observations, actions) in enumerate(kept):
        stored_obs, stored_actions = ds.episode(e)
        assert all(np.array_equal(o["rgb_front"], s["rgb_front"]) for o, s in zip(observations, stored_obs))
        assert all(np.array_equal(a["pos"], s["pos"]) for a, s in zip(actions, stored_actions))


def test_cli_collects_and_refuses_other_settings(reference, tmp_path, capsys):
    from labkit.__main__ import main

    shutil.copytree(reference, tmp_path / "d")
    size = "x".join(map(str, SMALL))
    assert main(["collect", "--n", str(N), "--out", str(tmp_path / "d"), "--image-size", size]) == 0
    assert f"{N} demos kept" in capsys.readouterr().out
    assert main(["collect", "--n", str(N), "--out", str(tmp_path / "d"), "--image-size", size,
                 "--distractors", "2"]) == 2  # a refused setting: exit 2, as every command
    assert "n_distractors: folder has 1, this run asks for 2" in capsys.readouterr().err


def test_collection_imports_no_torch_in_the_parent_nor_in_its_workers(tmp_path):
    """A collection worker must not load torch (about 450 MiB per process): not by importing labkit.demos
    (a fresh interpreter), and not in a worker of the pool collect starts (asked from inside it)."""
    code = ("import sys\nimport labkit.demos, labkit.shards\nassert 'torch' not in sys.modules\n"
            "from labkit import demos, episodes\nfrom concurrent.futures import ProcessPoolExecutor\n"
            f"pool = ProcessPoolExecutor(1, mp_context=demos._WorkerContext(), initializer=episodes.init_pool_worker, "
            f"initargs=({{'image_size': (16, 32)}}, {str(tmp_path)!r}, 0))\n"
            "print(pool.submit(eval, \"'torch' in __import__('sys').modules\").result())\npool.shutdown()\n")
    done = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-3000:]
    assert done.stdout.split() == ["False"], done.stdout

