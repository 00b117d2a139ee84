"""Stage 7: the full experiment — the paper's Table 2 and Figure 3, made by one command.

``python -m labkit experiment table2`` collects (or reuses) the 1000 demonstrations, trains the
three Table 2 configurations with one recipe, validates each every k epochs on 40 episodes
(validation seeds), tests the checkpoint validation selected on 100 held-out episodes (test
seeds, never used for training or selection) and writes ``data/results/table2.json``. Every
stage resumes: the demonstrations (collection is deterministic), the training runs (``last.pt``)
and the rows already in the results file, so an interrupted experiment loses at most an epoch.
The file is written by the run only; notebook 07 and the README read it. What notebook 07 asks
of the failures a row kept is :mod:`labkit.failures`; its statistics are :mod:`labkit.stats`.
"""

from __future__ import annotations

import dataclasses
import json
import platform
import time
from pathlib import Path
from typing import Any

import torch

from labkit.atomic import UnreadableFileError, read_json, write_text
from labkit.checkpoints import load_policy, save_policy
from labkit.dataset import DemoDataset, collect_demos
from labkit.devices import resolve_device
from labkit.env import DEFAULT_IMAGE_SIZE_PX
from labkit.evaluation import VALIDATION_SEED, evaluate
from labkit.failures import keep_failures
from labkit.policy import CONFIGS, PAPER_CONFIGS, config_from_dict
from labkit.stats import success_interval
from labkit.training import DEFAULT_RECIPE, get_recipe, train, trained_config

#: The rows of Table 2: the paper's network and its two ablations, then labkit's keypoint rows.
TABLE2_ROWS = ("paper", "no_embedding", "paper_no_stacking", "ours", "no_stacking")
#: Base seed of the held-out test episodes (validation uses VALIDATION_SEED, demos their own seeds).
TEST_SEED = 2_000_000
#: The paper's Table 2 (RTX 2080 Ti, 450 epochs, 128x256, ~8 hours per row): best validation success, by
#: the labkit row that is the same network. labkit's keypoint rows have no counterpart in the paper.
PAPER_TABLE2 = {"paper": 0.85, "no_embedding": 0.03, "paper_no_stacking": 0.825}
#: The paper's note on `ours`: about 70 % on average after epoch 200.
PAPER_OURS_AVERAGE = 0.70
RESULTS_FORMAT = 1
#: Held-out episodes notebook 07 rolls out live, and its homework's sweep (about 10 s at 64x128).
NOTEBOOK_LIVE_EPISODES = 3
HOMEWORK_DISTRACTORS = (1, 4)
HOMEWORK_EPISODES = 20


def device_name(device: torch.device) -> str:
    """What a row ran on, in words: the GPU's name, or the CPU model and the threads torch used."""
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    model = platform.processor() or "CPU"
    try:
        for line in Path("/proc/cpuinfo").read_text(encoding="ascii", errors="replace").splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    if device.type == "mps":
        return f"Apple MPS ({model})"
    return f"{model}, {torch.get_num_threads()} torch threads"


def results_path(results: str | Path, recipe: str) -> Path:
    """``table2.json`` for the default recipe, ``table2_<recipe>.json`` for another (e.g. the GPU paper run)."""
    return Path(results) / ("table2.json" if recipe == DEFAULT_RECIPE else f"table2_{recipe}.json")


def demos_path(data: str | Path, observation_size: tuple[int, int]) -> Path:
    """Where the experiment keeps its 1000 demonstrations: ``data/demos`` at 128x256, else ``data/demos_HxW``."""
    h, w = observation_size
    return Path(data) / ("demos" if (h, w) == DEFAULT_IMAGE_SIZE_PX else f"demos_{h}x{w}")


def load_table(path: str | Path) -> dict[str, Any]:
    """A results file written by :func:`run_table2`; a clear error when it is missing or foreign."""
    path = Path(path)
    fix = "run `python -m labkit experiment table2` to make them"
    table = read_json(path, "Table 2 results file", fix)
    if (not isinstance(table, dict) or table.get("format") != RESULTS_FORMAT or not isinstance(table.get("rows"), dict)
            or not all(isinstance(row, dict) for row in table["rows"].values())):
        raise UnreadableFileError(f"{path} is not a labkit Table 2 results file (format {RESULTS_FORMAT}): {fix}")
    return table


def run_table2(demos: str | Path | None = None, results: str | Path = "data/results",
               runs: str | Path = "runs/table2", recipe: str | None = None, epochs: int | None = None,
               eval_every: int | None = None, eval_episodes: int = 40, test_episodes: int = 100,
               test_seed: int = TEST_SEED, n_demos: int = 1000, workers: int = 2, seed: int = 0,
               rows: tuple[str, ...] = TABLE2_ROWS, device: str | torch.device | None = "auto",
               checkpoint: str | Path | None = None) -> dict[str, Any]:
    """Collect, train, validate and test every row of Table 2 with one recipe; returns the results table.

    ``demos``: the demonstration folder (default: :func:`demos_path` of ``data/`` at the recipe's
    observation size). Rows already in the results file with the same settings are kept, not
    retrained. With ``checkpoint`` set, the tested ``ours`` policy of the default recipe is also
    written there in fp16 (labkit 0.4 shipped it; the shipped policy is now the robust one that
    ``experiment generalization`` writes).
    """
    recipe = recipe or DEFAULT_RECIPE
    unknown = [r for r in rows if r not in CONFIGS]
    if unknown:
        raise ValueError(f"unknown Table 2 row(s) {unknown}; valid: {', '.join(CONFIGS)}")
    chosen = get_recipe(recipe)
    demos = demos_path("data", chosen.observation_size) if demos is None else Path(demos)
    out_file = results_path(results, recipe)
    collect_demos(demos, n_demos, seed=seed, workers=workers, image_size=chosen.observation_size)
    dataset = DemoDataset(demos)
    dev = resolve_device(device)
    table = load_table(out_file) if out_file.exists() else {"format": RESULTS_FORMAT, "recipe": recipe, "rows": {}}
    # everything that decides a row, the recipe's own values included (a recipe can change between versions)
    settings = {"recipe": recipe, "recipe_values": json.loads(json.dumps(dataclasses.asdict(chosen))),
                "epochs": epochs, "eval_every": eval_every, "eval_episodes": eval_episodes,
                "test_episodes": test_episodes, "test_seed": test_seed, "n_demos": n_demos, "seed": seed}
    for name in rows:
        done = table["rows"].get(name)
        wanted = trained_config(name, chosen, dataset.image_size)
        if done and done.get("settings") == settings and same_config(done.get("config", {}), wanted):
            continue
        row, policy = _row(name, dataset, settings, Path(runs) / (name if recipe == DEFAULT_RECIPE else f"{name}_{recipe}"),
                           Path(results), dev)
        if out_file.exists():  # another process may have finished other rows meanwhile: keep them
            table["rows"] = load_table(out_file)["rows"]
        table["rows"][name] = row
        write_text(out_file, json.dumps(table, indent=1) + "\n")
        if checkpoint is not None and name == "ours" and recipe == DEFAULT_RECIPE:
            save_policy(policy, checkpoint, half=True, extra={"test": {k: row[k] for k in
                                                                       ("success_final", "test_episodes", "test_seeds")}})
    return table


def network_of(name: str) -> str:
    """"paper" for the paper's network (no keypoints), "keypoints" for labkit's rows."""
    return "paper" if name in PAPER_CONFIGS else "keypoints"


def _row(name: str, dataset, settings: dict[str, Any], run_dir: Path, results: Path, dev: torch.device):
    """Train, validate and test one configuration; its results row (JSON) and the tested policy."""
    trained = train(name, dataset, epochs=settings["epochs"], eval_every=settings["eval_every"],
                    eval_episodes=settings["eval_episodes"], seed=settings["seed"], out=run_dir,
                    recipe=settings["recipe"], device=str(dev))
    selected = run_dir / "best.pt"
    policy = load_policy(selected if selected.exists() else run_dir / "last.pt")
    started = time.perf_counter()
    test = evaluate(policy, episodes=settings["test_episodes"], seed=settings["test_seed"],
                    exclude_seeds={int(s) for s in dataset.seeds})
    test_s = time.perf_counter() - started
    history = trained.history
    validation = [{"epoch": h["epoch"], "success_rate": h["success_rate"]} for h in history if "success_rate" in h]
    row = {
        "config": json.loads(json.dumps(policy.config.__dict__)),
        "network": network_of(name),
        "settings": settings,
        "success_best": trained.best_success,  # best validation success (what the paper's Table 2 reports)
        "success_final": test["success_rate"],  # the selected checkpoint on the held-out test episodes
        "test_successes": test["successes"],
        "test_episodes": settings["test_episodes"],
        "test_seeds": [test["seeds"][0], test["seeds"][-1]],
        "eval_episodes": settings["eval_episodes"],
        "validation_seed": VALIDATION_SEED,
        # the checkpoint train() kept: the best validation, the later one on a tie
        "selected_epoch": max(validation, key=lambda v: (v["success_rate"], v["epoch"]))["epoch"] if validation else None,
        "epochs": history[-1]["epoch"] if history else 0,
        "success_history": validation,
        "loss_history": [{"epoch": h["epoch"], "loss": h["loss"]} for h in history],
        # compute time of the run (train + validation, summed over its epochs, resumed or not) and the test
        "train_s": round(sum(h.get("train_s", 0.0) for h in history), 1),
        "wall_s": round(sum(h.get("train_s", 0.0) + h.get("eval_s", 0.0) for h in history) + test_s, 1),
        "device": device_name(dev),
        "demo_seed": settings["seed"],
        "failures": keep_failures(test["rollouts"], results / "failures", name, policy),
    }
    return row, policy


def same_config(stored: dict[str, Any], config) -> bool:
    """Whether a row's stored config (JSON) is ``config``; fields it predates count as their defaults."""
    try:
        return config_from_dict(stored) == config
    except TypeError:  # a field this labkit does not know, or none at all
        return False


def table2_rows(table: dict[str, Any]) -> list[dict[str, Any]]:
    """Table 2 as printable rows, the paper's network first, each beside the paper's number where it has one."""
    out = []
    for name in TABLE2_ROWS:
        row = table["rows"].get(name)
        if row is None:
            continue
        low, high = success_interval(row["test_successes"], row["test_episodes"])
        out.append({"config": name, "network": row.get("network", network_of(name)),
                    "paper_best": PAPER_TABLE2.get(name), "success_best": row["success_best"],
                    "success_final": row["success_final"], "test": f"{row['test_successes']}/{row['test_episodes']}",
                    "interval": (low, high), "epochs": row["epochs"], "wall_min": round(row["wall_s"] / 60.0, 1),
                    "device": row["device"]})
    return out


def format_table(table: dict[str, Any]) -> str:
    """Table 2 as Markdown (what the README and notebook 07 show)."""
    lines = ["| configuration | network | paper: best validation | labkit: best validation | labkit: held-out test "
             "(95 % interval) | epochs | compute |", "|---|---|---|---|---|---|---|"]
    for r in table2_rows(table):
        paper = "—" if r["paper_best"] is None else f"{r['paper_best']:.1%}"
        low, high = r["interval"]
        lines.append(f"| {r['config']} | {r['network']} | {paper} | {r['success_best']:.1%} | "
                     f"{r['success_final']:.0%} ({r['test']}; {low:.0%}–{high:.0%}) | {r['epochs']} | "
                     f"{r['wall_min']} min |")
    return "\n".join(lines)


