"""Same physics on every pybullet build and every CPU: seeded oracle episodes hash to the stored bytes.

Why: requirements.txt installs the official ``pybullet`` where it has a wheel (Linux x86_64,
Python 3.10/3.11) and the ``pybullet-arm64`` fork elsewhere. Both provide the same ``pybullet``
module; this test holds them to the same episodes, bit for bit — every observation (both views'
RGB and masks, ee_state), every action and every outcome — so that stored notebook outputs and
datasets mean the same thing on every student's machine. CI runs it on Python 3.11 (the official
build) and 3.12 (the fork).

Same bytes on every x86-64 CPU too: the simulator's own geometry (kinematics, poses, waypoints,
meshes) goes through :mod:`labkit.geometry`, never through BLAS or numpy's SIMD-dispatched
transcendentals, whose kernels differ by CPU. :func:`test_the_simulator_calls_no_cpu_dependent_numpy`
keeps it so, and :func:`test_the_hashes_hold_with_numpy_dispatch_turned_down` re-hashes episodes with
numpy's SIMD dispatch turned off, as a CPU without those instructions runs them.

The episodes: :data:`EPISODES` (50), with 0–4 distractors, random, look-alike and mixed
distractors, the template, seen and held-out wordings. If a build ever differs, the test names the
first episode that does. After a deliberate change of the simulator or the oracle, rewrite the
stored hashes with ``python tests/test_physics_hash.py --write`` and say why in the commit.
"""

from __future__ import annotations

import ast
import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from labkit import bench
from labkit.env import PutInEnv
from labkit.oracle import run_episode

STORED = Path(__file__).with_name("physics_hashes.json")
#: Rendered at the notebooks' size: every pixel of both views still goes into the hash.
IMAGE_SIZE = (64, 128)
#: (distractors, distractor sampler, wording, first seed) for each group of 10 episodes.
GROUPS = (
    (1, "random", "template", 0),
    ((0, 4), "random", "seen", 100),
    ((2, 4), "lookalike", "template", 200),
    ((0, 4), "mixed", "held-out", 300),
    (4, "lookalike", "held-out", 400),
)
EPISODES_PER_GROUP = 10
EPISODES = [(n, sampler, wording, seed + k) for n, sampler, wording, seed in GROUPS for k in range(EPISODES_PER_GROUP)]


def pybullet_build() -> str:
    """The build that provides the ``pybullet`` module here, e.g. ``pybullet 3.2.7``."""
    return " ".join(bench.pybullet_build())


def _feed(digest, value) -> None:
    array = np.ascontiguousarray(value)
    digest.update(f"{array.dtype.str}{array.shape}".encode())
    digest.update(array.tobytes())


def episode_hash(n_distractors, sampler: str, wording: str, seed: int) -> str:
    """sha256 of one oracle episode: its instruction, every observation, action and info outcome."""
    env = PutInEnv(n_distractors=n_distractors, image_size=IMAGE_SIZE, distractor_sampler=sampler, wording=wording)
    try:
        observations, actions, infos = run_episode(env, seed=seed)
    finally:
        env.close()
    digest = hashlib.sha256(infos[0]["instruction"].encode())
    for obs in observations:
        for key in sorted(obs):
            _feed(digest, obs[key])
    for action in actions:
        _feed(digest, np.asarray(action["pos"], np.float64))
        _feed(digest, np.asarray(action["rot"], np.float64))
        _feed(digest, int(action["release"]))
    for info in infos:
        digest.update(json.dumps([bool(info.get("success")), info.get("failure")]).encode())
    return digest.hexdigest()[:16]


def _key(n_distractors, sampler: str, wording: str, seed: int) -> str:
    return f"seed {seed}, {n_distractors} distractors, {sampler}, {wording}"


def all_hashes() -> dict[str, str]:
    return {_key(*episode): episode_hash(*episode) for episode in EPISODES}


def test_episodes_hash_to_the_stored_bytes():
    stored = json.loads(STORED.read_text())["episodes"]
    assert list(stored) == [_key(*e) for e in EPISODES], "the stored hashes are of other episodes: --write them"
    for episode in EPISODES:  # in order, so that the first episode that differs is the one named
        key = _key(*episode)
        got = episode_hash(*episode)
        assert got == stored[key], (f"with {pybullet_build()}, episode '{key}' is not the stored one "
                                    f"({got} vs {stored[key]}): the physics or rendering differ from the "
                                    f"build the hashes were recorded with ({json.loads(STORED.read_text())['build']})")


def test_the_episodes_cover_crowds_lookalikes_and_held_out_wordings():
    counts = [n if isinstance(n, int) else n[1] for n, *_ in EPISODES]
    assert len(EPISODES) >= 50 and min(n for n, *_ in EPISODES if isinstance(n, int)) <= 1 and max(counts) == 4
    assert {"random", "lookalike", "mixed"} <= {s for _, s, _, _ in EPISODES}
    assert "held-out" in {w for *_, w, _ in EPISODES}
    assert len({seed for *_, seed in EPISODES}) == len(EPISODES)


#: The modules that decide an episode's bytes (scene, physics inputs, oracle, meshes).
SIMULATOR_MODULES = ("env", "kinematics", "oracle", "expert", "assets", "tasks", "catalog", "episodes", "rollouts",
                     "geometry")
#: numpy calls whose result can depend on the CPU: BLAS/LAPACK, and float kernels numpy dispatches
#: per instruction set (AVX-512 SVML among them); labkit.geometry and math do these the same everywhere.
CPU_DEPENDENT_NUMPY = {
    "dot", "matmul", "vdot", "inner", "outer", "einsum", "tensordot", "cross", "linalg",
    "sin", "cos", "tan", "arcsin", "arccos", "arctan", "arctan2", "sinh", "cosh", "tanh", "hypot",
    "exp", "exp2", "expm1", "log", "log2", "log10", "log1p", "power", "cbrt", "sum", "mean", "prod",
}
#: Every numpy dispatch group numpy 2.4 names above its x86-64 baseline (those this CPU lacks are ignored).
NUMPY_DISPATCH_GROUPS = "X86_V3 X86_V4 AVX512_ICL AVX512_SPR"


def _cpu_dependent_calls(module: str) -> list[str]:
    tree = ast.parse((Path(__file__).parents[1] / "labkit" / f"{module}.py").read_text(encoding="utf-8"))
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.BinOp) and isinstance(node.op, ast.MatMult):
            found.append(f"labkit/{module}.py:{node.lineno} '@'")
        if (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id == "np"
                and node.attr in CPU_DEPENDENT_NUMPY):
            found.append(f"labkit/{module}.py:{node.lineno} np.{node.attr}")
    return found


def test_the_simulator_calls_no_cpu_dependent_numpy():
    found = [call for module in SIMULATOR_MODULES for call in _cpu_dependent_calls(module)]
    assert not found, ("these calls can give other bits on another CPU (BLAS kernels, SIMD-dispatched float "
                       "functions); use labkit.geometry or math instead: " + ", ".join(found))


def test_the_hashes_hold_with_numpy_dispatch_turned_down():
    episodes = EPISODES[::5]  # one in five, from every group
    code = ("import json, sys; sys.path.insert(0, 'tests'); import test_physics_hash as t; "
            f"print(json.dumps([t.episode_hash(*e) for e in {episodes!r}]))")
    env = {**os.environ, "NPY_DISABLE_CPU_FEATURES": NUMPY_DISPATCH_GROUPS}
    done = subprocess.run([sys.executable, "-c", code], cwd=Path(__file__).parents[1], env=env,
                          capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    stored = json.loads(STORED.read_text())["episodes"]
    assert json.loads(done.stdout.splitlines()[-1]) == [stored[_key(*e)] for e in episodes]


if __name__ == "__main__":
    if sys.argv[1:] != ["--write"]:
        sys.exit("usage: python tests/test_physics_hash.py --write   (rewrites tests/physics_hashes.json)")
    STORED.write_text(json.dumps({"build": pybullet_build(), "image_size": list(IMAGE_SIZE), "episodes": all_hashes()},
                                 indent=1) + "\n")
    print(f"wrote {STORED.name}: {len(EPISODES)} episodes with {pybullet_build()}")
