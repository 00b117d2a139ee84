"""Stage 8: does the language grounding hold up? Crowded tables, look-alikes, other words, new pairs.

The paper trains and tests on one sentence template with one random distractor. Telling the red
star from the blue star is the point of language conditioning, so this stage asks more
(:mod:`labkit.tasks`): ``python -m labkit experiment generalization`` collects demonstrations
that cover what is tested — 0 to 4 distractors per scene, half the scenes with look-alikes, the
24 seen wordings — trains labkit's ``ours`` on them with the fast recipe, and tests the checkpoint
validation selected on 100 held-out episodes per row of :data:`ROWS`. Two more runs are trained
on splits that never ask for a fixed set of combinations (:data:`labkit.tasks.SPLITS`) and are
tested on those alone: object × container pairs, and color × shape items (CLIPort's unseen
split). It writes ``data/results/generalization.json``; notebook 08 and the README read it.
Like Table 2 it resumes: the demonstrations, the runs and the rows already in the file.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from labkit.atomic import UnreadableFileError, read_json, write_text
from labkit.checkpoints import load_policy, save_policy
from labkit.dataset import DemoDataset
from labkit.demos import collect
from labkit.devices import resolve_device
from labkit.evaluation import evaluate
from labkit.experiment import TEST_SEED
from labkit.failures import keep_failures  # a row's kept failures are stored and read as Table 2's are
from labkit.stats import success_interval
from labkit.tasks import TASK_DEFAULTS, Task
from labkit.training import DEFAULT_RECIPE, get_recipe, train

#: Base seed of the rows' held-out test episodes (validation uses VALIDATION_SEED, Table 2 2,000,000+).
GENERALIZATION_SEED = 3_000_000
#: What the training demonstrations ask, in every run (the runs differ in their split).
TRAINING_TASK: dict[str, Any] = {"n_distractors": (0, 4), "distractor_sampler": "mixed", "wording": "seen"}
#: The training runs: their split and the seed of their demonstrations.
TRAININGS: dict[str, dict[str, Any]] = {
    "robust": {"split": "all", "demo_seed": 100},
    "pairs": {"split": "pairs-train", "demo_seed": 101},
    "items": {"split": "items-train", "demo_seed": 102},
}
#: Demonstrations per training run (CLIPort's anchor: 1000 for its put-blocks-in-bowls scenes).
GENERALIZATION_DEMOS = 1000
RESULTS_FORMAT = 1
#: Scenes notebook 08 draws to count the training task's wordings (a reset each, no rollout: seconds).
NOTEBOOK_SCENES = 200
#: Episodes per wording in notebook 08's homework (about a second each at 64x128).
HOMEWORK_EPISODES = 10


@dataclass(frozen=True)
class Row:
    """One row of the table: which run is tested, on which episodes."""

    name: str
    label: str
    training: str
    n_distractors: int
    distractor_sampler: str = TASK_DEFAULTS["distractor_sampler"]
    wording: str = TASK_DEFAULTS["wording"]
    split: str = TASK_DEFAULTS["split"]
    seed: int = GENERALIZATION_SEED
    target: float | None = None  # the success the robustness issue asks for

    @functools.cached_property
    def test_task(self) -> Task:
        """The test episodes' :class:`labkit.tasks.Task` (made, and checked, once)."""
        return Task(self.n_distractors, self.distractor_sampler, self.wording, self.split)

    @property
    def task(self) -> dict[str, Any]:
        """The test episodes' settings as JSON: keyword arguments of :func:`labkit.evaluate` (notebook 08's ``**``)."""
        return self.test_task.to_json()


ROWS: tuple[Row, ...] = (
    Row("one_distractor", "1 random distractor", "robust", 1, target=0.98),
    Row("four_distractors", "4 random distractors", "robust", 4, target=0.90),
    Row("lookalikes", "3 look-alike distractors", "robust", 3, "lookalike", target=0.90),
    Row("seen_wordings", "seen wordings, 1 distractor", "robust", 1, wording="seen"),
    Row("held_out_wordings", "held-out wordings, 1 distractor", "robust", 1, wording="held-out", target=0.90),
    Row("unseen_pairs", "unseen object × container pairs", "pairs", 1, split="pairs-test", target=0.85),
    Row("unseen_items", "unseen color × shape items", "items", 1, split="items-test"),
    Row("table2_episodes", "Table 2's 100 test episodes", "robust", 1, seed=TEST_SEED, target=0.96),
)
ROW_NAMES = tuple(row.name for row in ROWS)


def training_task(training: str) -> Task:
    """What the demonstrations of a training run of :data:`TRAININGS` ask: :data:`TRAINING_TASK` on its split."""
    return Task(**TRAINING_TASK, split=TRAININGS[training]["split"])


def get_row(name: str) -> Row:
    """A row of :data:`ROWS` by name; a clear error for another."""
    for row in ROWS:
        if row.name == name:
            return row
    raise ValueError(f"unknown generalization row {name!r}; valid: {', '.join(ROW_NAMES)}")


def demos_folder(data: str | Path, training: str, observation_size: tuple[int, int]) -> Path:
    """``data/demos_<training>_HxW``: the demonstrations of one training run."""
    h, w = observation_size
    return Path(data) / f"demos_{training}_{h}x{w}"


def load_results(path: str | Path) -> dict[str, Any]:
    """A file written by :func:`run_generalization`; a clear error when it is missing or foreign."""
    path = Path(path)
    fix = "run `python -m labkit experiment generalization` to make them"
    table = read_json(path, "generalization results file", fix)
    if (not isinstance(table, dict) or table.get("format") != RESULTS_FORMAT or table.get("kind") != "generalization"
            or not isinstance(table.get("rows"), dict) or not all(isinstance(r, dict) for r in table["rows"].values())):
        raise UnreadableFileError(f"{path} is not a labkit generalization results file (format {RESULTS_FORMAT}): {fix}")
    return table


def run_generalization(data: str | Path = "data", results: str | Path = "data/results",
                       runs: str | Path = "runs/generalization", rows: tuple[str, ...] = ROW_NAMES,
                       n_demos: int = GENERALIZATION_DEMOS, test_episodes: int = 100, workers: int = 2,
                       baseline: str | Path | None = None, device: str | torch.device | None = "auto",
                       checkpoint: str | Path | None = "data/checkpoints/ours.pt", epochs: int | None = None,
                       eval_every: int | None = None, eval_episodes: int = 40) -> dict[str, Any]:
    """Collect, train and test what ``rows`` need; returns the table (also written to ``generalization.json``).

    Training is the fast recipe's (``epochs``, ``eval_every`` and ``eval_episodes`` as
    :func:`labkit.train` takes them; the defaults are the recipe's).

    ``baseline``: a checkpoint also tested on every row it can be (those of the ``robust`` run: a
    baseline saw every pair and item). ``checkpoint``: where the tested ``robust`` policy is also
    written in fp16 (the shipped one).
    """
    chosen = [get_row(name) for name in rows]
    recipe = get_recipe(DEFAULT_RECIPE)
    out_file = Path(results) / "generalization.json"
    table = load_results(out_file) if out_file.exists() else {
        "format": RESULTS_FORMAT, "kind": "generalization", "recipe": DEFAULT_RECIPE, "trainings": {}, "rows": {},
        "baseline": {}}
    dev = resolve_device(device)
    baseline_policy = None
    for training in dict.fromkeys(row.training for row in chosen):
        schedule = {"epochs": epochs, "eval_every": eval_every, "eval_episodes": eval_episodes}
        policy, record, demo_seeds = _train_run(training, data, Path(runs) / training, n_demos, workers,
                                                recipe.observation_size, dev, schedule)
        table["trainings"][training] = record
        for row in (r for r in chosen if r.training == training):
            key = {"task": row.task, "seed": row.seed, "episodes": test_episodes, "run": record["success_history"],
                   "baseline": None if baseline is None else Path(baseline).name}
            if table["rows"].get(row.name, {}).get("key") == json.loads(json.dumps(key)):
                continue  # tested already, by the same run on the same episodes
            table["rows"][row.name] = _test_row(policy, row, test_episodes, demo_seeds, Path(results), f"gen_{row.name}")
            if baseline is not None and training == "robust":
                if baseline_policy is None:  # loaded once, for every row it is tested on
                    baseline_policy = load_policy(baseline)
                table["baseline"]["checkpoint"] = Path(baseline).name
                table["baseline"][row.name] = _test_row(baseline_policy, row, test_episodes, demo_seeds,
                                                        Path(results), None)
            table["rows"][row.name]["key"] = key
            write_text(out_file, json.dumps(table, indent=1) + "\n")
        if checkpoint is not None and training == "robust":
            tested = {name: {k: table["rows"][name][k] for k in ("successes", "episodes", "seeds")}
                      for name in table["rows"] if get_row(name).training == "robust"}
            save_policy(policy, checkpoint, half=True, extra={"generalization": tested})
    return table


def _train_run(training: str, data: str | Path, run_dir: Path, n_demos: int, workers: int,
               observation_size: tuple[int, int], dev: torch.device, schedule: dict[str, Any]):
    """Collect (or reuse) one run's demonstrations and train ``ours`` on them (or reuse the run)."""
    spec = TRAININGS[training]
    folder = demos_folder(data, training, observation_size)
    task = training_task(training)
    collect(folder, n_demos, seed=spec["demo_seed"], workers=workers, image_size=observation_size, task=task)
    dataset = DemoDataset(folder)
    trained = train("ours", dataset, out=run_dir, device=str(dev), **schedule)
    selected = run_dir / "best.pt"
    policy = load_policy(selected if selected.exists() else run_dir / "last.pt")
    validation = [{"epoch": h["epoch"], "success_rate": h["success_rate"]} for h in trained.history
                  if "success_rate" in h]
    record = {
        "demos": str(folder.name), "n_demos": n_demos, "demo_seed": spec["demo_seed"], "split": spec["split"],
        "task": {key: value for key, value in task.to_json().items() if key in TRAINING_TASK},  # the split beside it
        "epochs": trained.history[-1]["epoch"] if trained.history else 0,
        "selected_epoch": max(validation, key=lambda v: (v["success_rate"], v["epoch"]))["epoch"] if validation else None,
        "success_history": validation,
        "train_s": round(sum(h.get("train_s", 0.0) for h in trained.history), 1),
        "config": json.loads(json.dumps(dataclasses.asdict(policy.config))),
    }
    return policy, record, {int(s) for s in dataset.seeds}


def _test_row(policy, row: Row, episodes: int, exclude: set[int], results: Path, keep_as: str | None) -> dict[str, Any]:
    """One row: the policy on ``episodes`` held-out episodes of the row's task; its failures kept."""
    started = time.perf_counter()
    test = evaluate(policy, episodes=episodes, seed=row.seed, task=row.test_task, exclude_seeds=exclude)
    out = {"label": row.label, "training": row.training, "task": {k: v for k, v in test.items() if k in row.task},
           "successes": test["successes"], "episodes": test["episodes"], "seeds": [test["seeds"][0], test["seeds"][-1]],
           "interval": list(success_interval(test["successes"], test["episodes"])), "target": row.target,
           "test_s": round(time.perf_counter() - started, 1)}
    if keep_as is not None:
        out["failures"] = keep_failures(test["rollouts"], results / "failures", keep_as, policy)
    return out


def generalization_rows(table: dict[str, Any]) -> list[dict[str, Any]]:
    """The table's rows in :data:`ROWS` order, with the baseline's result beside each where it has one."""
    out = []
    for row in ROWS:
        done = table["rows"].get(row.name)
        if done is None:
            continue
        base = table.get("baseline", {}).get(row.name)
        out.append({**done, "name": row.name, "baseline": base,
                    "met": None if row.target is None else done["successes"] / done["episodes"] >= row.target})
    return out


def _cell(result: dict[str, Any] | None) -> str:
    if result is None:
        return "—"
    low, high = result["interval"]
    return f"{result['successes']}/{result['episodes']} ({low:.0%}–{high:.0%})"


def format_results(table: dict[str, Any]) -> str:
    """The generalization table as Markdown (what the README and notebook 08 show)."""
    lines = ["| test episodes | trained on | labkit `ours`, robust (95 % interval) | baseline | target |",
             "|---|---|---|---|---|"]
    for r in generalization_rows(table):
        split = TRAININGS[r["training"]]["split"]
        trained = "every pair" if split == "all" else f"`{split}`"
        target = "—" if r["target"] is None else f"≥ {r['target']:.0%}" + (" ✓" if r["met"] else " ✗")
        lines.append(f"| {r['label']} | {trained} | {_cell(r)} | {_cell(r['baseline'])} | {target} |")
    return "\n".join(lines)
