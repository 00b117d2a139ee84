"""Work the notebooks share, cached by content under the repository's ``data/cache/``.

Why: notebooks 04–06 each need demonstrations and small trained policies, and every notebook runs
twice under ``pytest --nbval`` (the instructor copy, then the student copy). A folder named by a
hash of *everything that decides the result* (the settings as sorted JSON, plus the labkit
version that last changed a result, :data:`CACHE_VERSION`) can be reused by any later notebook that asks for the same thing, and a change of any
setting lands in a new folder instead of silently reusing stale work.

Both helpers are thin: :func:`labkit.collect_demos` and :func:`labkit.training.train` already
resume from a folder, so a "hit" is a resume that finds nothing left to do; the recipe's defaults
come from :func:`labkit.training.resolve_schedule`, as ``train`` applies them. Two notebooks that
ask for one entry at once take turns on its folder's lock (:mod:`labkit.folderlock`): the second
waits, then finds the entry made.

Paths are resolved against the repository's ``data/`` folder (notebooks run with their own folder
as working directory) and shown relative to the working directory, so stored notebook outputs
never hold a machine's absolute paths.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from pathlib import Path
from typing import Any

import labkit
from labkit.folderlock import folder_lock
from labkit.progress import note
from labkit.rollouts import ACTIONS_PER_EPISODE
from labkit.tasks import DEFAULT_DISTRACTORS, Task

#: Demonstrations the notebooks of stages 4–6 train on (about 20 s to collect with 2 workers).
NOTEBOOK_DEMOS = 300
#: Image size (H, W) the notebooks' demonstrations are rendered at; the network sees half of it.
NOTEBOOK_OBSERVATION_SIZE = (64, 128)
#: Workers the notebooks collect with (the kept data does not depend on it).
NOTEBOOK_WORKERS = 2
#: Fresh episodes a notebook judges a policy it trained on (about 10 s per policy).
NOTEBOOK_EVAL_EPISODES = 20
#: The least gap in success rate notebook 04 asserts between `ours` and `no_embedding`: more than 20 episodes of noise explain.
CLEAR_MARGIN = 0.5
#: Characters of the settings hash in a cache folder's name.
HASH_CHARS = 12


def data_dir() -> Path:
    """The repository's ``data/`` folder, wherever the caller's working directory is."""
    return Path(labkit.__file__).resolve().parents[1] / "data"


#: Environment variable that moves the notebooks' cache elsewhere (a fresh, empty one for the
#: cold-cache timings of ``benchmarks/notebook_times.py``, or a bigger disk).
CACHE_ENV = "LABKIT_NOTEBOOK_CACHE"


def cache_dir() -> Path:
    """``data/cache/`` (or ``$LABKIT_NOTEBOOK_CACHE``): everything in it can be deleted and is made again on demand."""
    override = os.environ.get(CACHE_ENV)
    return Path(override) if override else data_dir() / "cache"


#: The labkit version a cache folder's name is hashed with: the last release that changed what a
#: collection or a training run produces. Not ``labkit.__version__``: 0.8 changed neither, and a
#: student's data/cache/ (and the folder names notebooks 04-06 print) must outlive such a release.
#: Set it to the new version in a release that changes their results.
CACHE_VERSION = "0.7.0"


def settings_hash(settings: dict[str, Any]) -> str:
    """A short hash of ``settings`` (JSON, sorted keys) and :data:`CACHE_VERSION`."""
    text = json.dumps({"settings": settings, "labkit_version": CACHE_VERSION}, sort_keys=True, default=str)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()[:HASH_CHARS]


def cache_folder(kind: str, settings: dict[str, Any]) -> Path:
    """``data/cache/<kind>-<hash>``: where the result of ``settings`` lives (not created here)."""
    return cache_dir() / f"{kind}-{settings_hash(settings)}"


def shown(path: Path) -> Path:
    """``path`` relative to the working directory (what a notebook may print), else as given."""
    try:
        return Path(os.path.relpath(path))
    except ValueError:  # another drive on Windows
        return path


def demos_folder(n: int = NOTEBOOK_DEMOS, seed: int = 0, image_size: tuple[int, int] = NOTEBOOK_OBSERVATION_SIZE,
                 n_distractors: int | tuple[int, int] = DEFAULT_DISTRACTORS) -> Path:
    """``data/cache/demos-<hash>/``: where :func:`cached_demos` keeps these demonstrations (not created here)."""
    from labkit.demos import collection_settings  # the collection machinery only when a notebook names its demos

    task = Task(n_distractors=n_distractors)
    # everything a collection depends on, the oracle's waypoint settings included
    return cache_folder("demos", {"n": int(n), **collection_settings(seed, task, {"image_size": tuple(image_size)})})


def cached_demos(n: int = NOTEBOOK_DEMOS, seed: int = 0, image_size: tuple[int, int] = NOTEBOOK_OBSERVATION_SIZE,
                 n_distractors: int | tuple[int, int] = DEFAULT_DISTRACTORS, workers: int = NOTEBOOK_WORKERS):
    """The first ``n`` successful oracle demonstrations for these settings, collected once.

    Returns a :class:`labkit.DemoDataset` of ``data/cache/demos-<hash>/``; a second call (or
    another notebook) with the same settings only reads the files.
    """
    from labkit.dataset import collect_demos  # demos (torch) only when a notebook asks for them

    folder = demos_folder(n, seed, image_size, n_distractors)
    return collect_demos(shown(folder), n, seed=seed, workers=workers, task=Task(n_distractors=n_distractors),
                         image_size=tuple(image_size))


def train_folder(config, demos, recipe="notebook", epochs: int | None = None, seed: int = 0,
                 eval_every: int | None = None, eval_episodes: int = NOTEBOOK_EVAL_EPISODES,
                 n_distractors: int = DEFAULT_DISTRACTORS, device="auto") -> Path:
    """``data/cache/train-<hash>/``: where :func:`cached_train` keeps this run (not created here).

    The arguments are :func:`cached_train`'s; ``demos`` needs only a DemoDataset's ``meta`` and ``episodes``.
    """
    # torch only when a notebook trains: notebooks 01-03 import this module without it
    from labkit.policy import PolicyConfig, get_config
    from labkit.devices import resolve_device
    from labkit.training import precision_name, resolve_schedule

    recipe, epochs, eval_every = resolve_schedule(recipe, epochs, eval_every)  # train's own defaults
    settings = {
        # the config's fields, not its name: a changed network is a new cache entry
        "config": dataclasses.asdict(config if isinstance(config, PolicyConfig) else get_config(config)),
        "recipe": dataclasses.asdict(recipe), "epochs": epochs, "seed": int(seed), "eval_every": eval_every,
        "eval_episodes": int(eval_episodes), "n_distractors": int(n_distractors),
        "demos": {"settings": demos.meta.get("settings"), "episodes": int(demos.episodes)},
        "precision": precision_name(recipe, resolve_device(device)),
    }
    return cache_folder("train", settings)


def cached_train(config, demos, recipe="notebook", epochs: int | None = None, seed: int = 0,
                 eval_every: int | None = None, eval_episodes: int = NOTEBOOK_EVAL_EPISODES,
                 n_distractors: int = DEFAULT_DISTRACTORS, device="auto"):
    """:func:`labkit.training.train` into ``data/cache/train-<hash>/``: trained once, then loaded.

    ``config``: a name of :data:`labkit.policy.CONFIGS` or a ``PolicyConfig``; ``demos``: a
    :class:`labkit.DemoDataset`. The hash covers the config, the recipe, the epochs, the seed, the
    evaluation settings, the demonstrations' own settings and the precision the run trains at
    (``$LABKIT_PRECISION`` or the device's: an fp32 and a bf16 run are different runs); not the
    device itself, so a run trained on a GPU loads on a CPU. Returns the ``TrainResult``.
    """
    from labkit.training import resolve_schedule, train  # torch only when a notebook trains

    folder = train_folder(config, demos, recipe, epochs, seed, eval_every, eval_episodes, n_distractors, device)
    recipe, epochs, eval_every = resolve_schedule(recipe, epochs, eval_every)  # train's own defaults
    with folder_lock(shown(folder), "training run"):  # held from here, so that the note says what this run finds
        if (folder / "history.json").exists():
            note(f"loading {shown(folder)}")
        else:
            note(f"training {shown(folder)}{expected_time(config, recipe, epochs, int(demos.episodes) * ACTIONS_PER_EPISODE, device)}")
        return train(config, demos, epochs=epochs, eval_every=eval_every, eval_episodes=eval_episodes, seed=seed,
                     out=folder, recipe=recipe, n_distractors=n_distractors, device=device)


def expected_time(config, recipe, epochs: int, samples: int, device="auto") -> str:
    """``": about N s here (…)"``: a training's expected length from a few steps measured now (CPU only)."""
    # torch only when a notebook trains: notebooks 01-03 import this module without it
    from labkit.bench import train_samples_per_s
    from labkit.devices import resolve_device

    if resolve_device(device).type != "cpu":
        return ""
    rate = train_samples_per_s(config, recipe)
    return (f": about {epochs * samples / rate:.0f} s of training here ({epochs} epochs of {samples} samples at "
            f"{rate:.0f} samples/s, measured on this machine just now), then the evaluation")


def dagger_folder(scale=None, device="auto") -> Path:
    """``data/cache/dagger-<hash>/``: where :func:`cached_dagger` keeps a comparison (not created here).

    The hash covers everything :func:`labkit.dagger.compare` refuses to continue with changed (the
    scale's settings, the expert's, the precision) and the budgets.
    """
    from labkit import dagger  # torch only when a notebook runs DAgger

    scale = dagger.NOTEBOOK_SCALE if scale is None else scale
    return cache_folder("dagger", {**scale.identity(device), "budgets": sorted(scale.budgets)})


def cached_dagger(loop=None, scale=None, device="auto", trainings: int | None = None) -> tuple[Path, dict[str, Any] | None]:
    """Notebook 09's BC-against-DAgger comparison (:func:`labkit.dagger.compare`), run once, then read.

    ``loop``: what runs DAgger's rounds (:func:`labkit.dagger.dagger_loop`, or the notebook's answer
    to its exercise; a loop that breaks DAgger's rules is refused before it writes anything, so a
    wrong answer never leaves wrong data in the cache). ``scale``: :data:`labkit.dagger.NOTEBOOK_SCALE`
    unless given. ``trainings``: train at most this many new policies in this call (notebook 09 trains
    one a cell); the results are None while there are more to train. Returns the folder (relative
    to the working directory) and the results.
    """
    from labkit import dagger  # torch only when a notebook runs DAgger
    from labkit.course.checks.dagger import guarded_loop

    scale = dagger.NOTEBOOK_SCALE if scale is None else scale
    folder = dagger_folder(scale, device)
    with folder_lock(shown(folder), "DAgger run"):  # held from here, so that the note says what this run finds
        note(f"{'going on with' if (folder / dagger.STATE_FILE).exists() else 'starting'} {shown(folder)}")
        results = dagger.compare(shown(folder), scale, workers=NOTEBOOK_WORKERS, device=device,
                                 loop=guarded_loop(dagger.dagger_loop if loop is None else loop), trainings=trainings)
    return shown(folder), results
