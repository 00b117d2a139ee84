"""What the course taught, notebook by notebook, each lesson beside the number the student's own run gave.

Why: notebook 09, the last, closes the course with that table, and its numbers must come from the
student's runs, not from prose. They are already on disk: the notebooks' cache
(:mod:`labkit.course.cache`: notebook 04's demonstrations, the runs of notebooks 04 and 05, notebook
09's comparison) and the experiments' results (``data/results/``, which notebooks 07 and 08 read). This module only reads them, for the
notebooks' own settings; it never collects or trains, and a lesson whose result is not on disk
says :data:`NOT_RUN`.
"""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace
from typing import Any

from labkit import catalog
from labkit.course import cache
from labkit.demofolder import read_folder
from labkit.rollouts import ACTIONS_PER_EPISODE
from labkit.stats import success_interval

#: What a lesson's result says when its run is not on disk yet.
NOT_RUN = "not run yet"


def _history(folder: Path) -> dict[str, Any] | None:
    """A finished, validated cached run's history.json (None: not in the cache, unfinished or never validated)."""
    try:
        run = json.loads((folder / "history.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    history = run.get("history") or []
    done = history and history[-1].get("epoch") == run["settings"]["epochs"] and "success_rate" in history[-1]
    return run if done else None


def _wins(run: dict[str, Any]) -> str:
    episodes = run["settings"]["eval_episodes"]
    return f"{round(run['history'][-1]['success_rate'] * episodes)}/{episodes}"


def course_summary(n_demos: int = cache.NOTEBOOK_DEMOS,
                   image_size: tuple[int, int] = cache.NOTEBOOK_OBSERVATION_SIZE) -> list[tuple[str, str, str]]:
    """Each notebook's lesson as ``(notebook, lesson, result)``; ``result`` is this student's, or :data:`NOT_RUN`.

    Read, never computed: notebook 04's cached demonstrations (``cached_demos(n_demos,
    image_size=image_size)``), the cached runs ``cached_train(name, demos)`` of notebooks 04 and 05
    with the notebooks' defaults, ``data/results/table2.json`` and ``generalization.json``, and
    notebook 09's comparison (``cached_dagger``'s ``state.json``).
    """
    demos = _cached_demos(n_demos, image_size)
    runs = _cached_runs(demos)
    ours = runs["ours"]
    kept, failed = (len(demos.episodes), len(demos.failed)) if demos is not None else (0, 0)
    results = cache.data_dir() / "results"
    config = ours["settings"]["config"] if ours is not None else None
    return [
        ("01", "a seeded scene, a suction tip to move, and the success test f_eval",
         f"{len(catalog.ITEMS)} catalog items, each with its own semantic id"),
        ("02", f"the oracle: a scripted expert of {ACTIONS_PER_EPISODE} waypoints, with a little noise",
         f"succeeded in {kept} of {kept + failed} attempts of notebook 04's collection"
         if demos is not None else NOT_RUN),
        ("03", "Algorithm 1: keep only the attempts f_eval accepts",
         f"{kept} demonstrations, {kept * ACTIONS_PER_EPISODE} transitions, {failed} failed attempts dropped"
         if demos is not None else NOT_RUN),
        ("04", "the masks' ids as learned channels beside the image (the aligned input)",
         _versus(runs, "no_embedding")),
        ("05", "frame stacking: older frames show what the arm hides now", _versus(runs, "no_stacking")),
        ("06", "a frozen language model reads the instruction; keypoints find the items it names",
         f"{config['language_dim']} numbers per instruction, {config['keypoints']} keypoints per view"
         if config else NOT_RUN),
        ("07", "a success rate needs its interval, and a chosen checkpoint needs fresh test episodes",
         _experiment(results)),
        ("08", "training data with crowds, look-alikes and other words; tests on what training never asked",
         _generalization(results)),
        ("09", "DAgger: the learner's own states labelled by an expert that reads the state, against BC at equal labels",
         _dagger()),
    ]


def _cached_demos(n_demos: int, image_size: tuple[int, int]) -> Any:
    """Notebook 04's cached demonstrations (a read folder), or None while the collection is missing or unfinished."""
    folder = cache.demos_folder(n_demos, image_size=image_size)
    demos = read_folder(folder, identities=False) if (folder / "meta.json").exists() else None
    return demos if demos is not None and demos.meta["complete"] else None


def _cached_runs(demos: Any) -> dict[str, dict[str, Any] | None]:
    """The cached runs of notebooks 04 and 05 on ``demos``, by name (None: not run, or no demonstrations)."""
    runs: dict[str, dict[str, Any] | None] = dict.fromkeys(("ours", "no_embedding", "no_stacking"))
    if demos is None:
        return runs
    dataset = SimpleNamespace(meta=demos.meta, episodes=len(demos.episodes))  # what the run's hash reads
    return {name: _history(cache.train_folder(name, dataset)) for name in runs}


def _versus(runs: dict[str, dict[str, Any] | None], other: str) -> str:
    """Our policy's wins beside the ablation ``other``'s, on the same fresh episodes."""
    ours = runs["ours"]
    if ours is None or runs[other] is None:
        return NOT_RUN
    return f"ours {_wins(ours)} fresh episodes, {other} {_wins(runs[other])}"


def _experiment(results: Path) -> str:
    """Notebook 07's held-out test of our policy and the paper's network (``table2.json``)."""
    # torch only when the table is asked for: labkit.experiment and labkit.training import it
    from labkit.experiment import load_table, results_path
    from labkit.training import DEFAULT_RECIPE

    table2 = results_path(results, DEFAULT_RECIPE)
    rows = load_table(table2)["rows"] if table2.exists() else {}
    if not {"ours", "paper"} <= set(rows):
        return NOT_RUN
    row, paper = rows["ours"], rows["paper"]
    low, high = success_interval(row["test_successes"], row["test_episodes"])
    return (f"ours {row['test_successes']}/{row['test_episodes']} held-out test episodes "
            f"({low:.0%}-{high:.0%}), the paper's network {paper['test_successes']}/{paper['test_episodes']}")


def _generalization(results: Path) -> str:
    """Notebook 08's lowest row of the robust policy (``generalization.json``), ties named together."""
    # torch only when the table is asked for: labkit.generalization imports it
    from labkit.generalization import generalization_rows, load_results

    robust = results / "generalization.json"
    rows = generalization_rows(load_results(robust)) if robust.exists() else []
    if not rows:
        return NOT_RUN
    robust_rows = [r for r in rows if r["training"] == "robust"] or rows  # the pairs and items runs are other policies
    lowest = min(r["successes"] / r["episodes"] for r in robust_rows)
    worst = [r for r in robust_rows if r["successes"] / r["episodes"] == lowest]  # ties named together
    return (f"the robust policy's lowest {'row' if len(worst) == 1 else 'rows'}, "
            f"{' and '.join(r['label'] for r in worst)}: {worst[0]['successes']}/{worst[0]['episodes']}")


def _dagger() -> str:
    """Notebook 09's comparison at its budget, from its cached ``state.json``: BC's and DAgger's last round's
    held-out successes (:data:`NOT_RUN` until both are there)."""
    # torch only when the table is asked for: labkit.dagger imports it
    from labkit import dagger

    try:
        state = json.loads((cache.dagger_folder() / dagger.STATE_FILE).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return NOT_RUN
    scale = dagger.NOTEBOOK_SCALE
    budget = max(scale.budgets)
    bc = state.get("bc", {}).get(str(budget // ACTIONS_PER_EPISODE))
    rounds = state.get("dagger", {}).get(str(budget), {}).get("rounds", [])
    if bc is None or len(rounds) < scale.rounds:
        return NOT_RUN
    last = rounds[scale.rounds - 1]
    return (f"at {budget} labels: BC {bc['successes']}/{bc['episodes']} held-out episodes, "
            f"DAgger's last round {last['successes']}/{last['episodes']}")
