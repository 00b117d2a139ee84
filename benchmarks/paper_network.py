"""Does the paper's network (embedding + stacking, no keypoints) need more compute, or does it not fit?

Table 2's `paper` row scores 3-4 % held-out at the fast recipe while `ours` scores 98 %. This study
backs the README's reading with data: for `paper` and `ours` at the fast recipe, and one longer
`paper` run, it records the training and validation loss of every epoch (validation: the same BC
loss on 100 held-out demonstrations, ``train --val-data``), the validation success history, the
held-out test success on Table 2's test seeds (demo seeds excluded, as ``run_table2`` does) with its
95 % Wilson interval, the success on 100 of the run's own training scenes (the demonstrations'
seeds), the loss on the training demonstrations in eval mode (what ``act`` computes: BatchNorm's
running statistics, not the batch's), how far each of the four moves lands from the oracle's on the
demonstrations' own observations (open loop, in mm on the table) and the compute time. Every run
trains through the CLI (``python -m labkit train``) into ``runs/paper_network/<run>``, so an
interrupted study resumes from ``last.pt``; runs already in the results file with the same settings are kept. It writes
``data/results/paper_network.json`` (atomically) and prints a table:

    python benchmarks/paper_network.py                       # every run
    python benchmarks/paper_network.py --runs paper_long --long-epochs 80

An hour or more on 2 shared cores (most of it the long run: about 40 s an epoch on an idle pair).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from labkit.atomic import read_json, write_text
from labkit.checkpoints import load_policy
from labkit.dataset import DemoDataset, collect_demos
from labkit.devices import resolve_device
from labkit.evaluation import evaluate
from labkit.experiment import TEST_SEED, device_name
from labkit.policy import Policy, denormalize_pos
from labkit.stats import success_interval
from labkit.training import autocast_dtype, data_task, get_recipe, validation_loss

RESULTS_FORMAT = 1
RESULTS = Path("data/results/paper_network.json")
RUNS = Path("runs/paper_network")
#: The training demonstrations exactly as ``experiment table2`` collects them, and 100 held-out ones.
DEMOS, N_DEMOS, DEMO_SEED = Path("data/demos_64x128"), 1000, 0
VAL_DEMOS, N_VAL_DEMOS, VAL_DEMO_SEED = Path("data/demos_val_64x128"), 100, 5_000_000
OBSERVATION_SIZE_PX = (64, 128)
COLLECT_WORKERS = 2
TEST_EPISODES = 100
TRAIN_SCENE_EPISODES = 100
EVAL_EPISODES = 40
#: Epochs of the long run: 10x the fast recipe's 8 would be 80; 4x is what fit an hour of 2 shared cores.
DEFAULT_LONG_EPOCHS = 32
LONG_EVAL_EVERY = 8
S_PER_MIN = 60.0
MM_PER_M = 1000.0
#: Demonstrations the open-loop errors are measured on (each set's first ones), and their batch.
OPEN_LOOP_EPISODES = 100
OPEN_LOOP_BATCH = 20


def run_plan(long_epochs: int) -> dict[str, dict[str, Any]]:
    """The study's runs: name -> config, recipe, epochs, validation schedule."""
    return {
        "paper_fast": {"config": "paper", "recipe": "fast", "epochs": 8, "eval_every": 2},
        "ours_fast": {"config": "ours", "recipe": "fast", "epochs": 8, "eval_every": 0},
        "paper_long": {"config": "paper", "recipe": "fast", "epochs": long_epochs, "eval_every": LONG_EVAL_EVERY},
    }


def train_command(name: str, plan: dict[str, Any]) -> list[str]:
    """The CLI call that trains (or resumes, or just reloads) one run."""
    return [sys.executable, "-m", "labkit", "train", "--data", str(DEMOS), "--val-data", str(VAL_DEMOS),
            "--config", plan["config"], "--recipe", plan["recipe"], "--epochs", str(plan["epochs"]),
            "--eval-every", str(plan["eval_every"]), "--eval-episodes", str(EVAL_EPISODES),
            "--device", "cpu", "--out", str(RUNS / name)]


def success(result: dict[str, Any]) -> dict[str, Any]:
    """A success count with its 95 % Wilson interval and the seeds it was measured on."""
    low, high = success_interval(result["successes"], result["episodes"])
    return {"successes": result["successes"], "episodes": result["episodes"], "rate": result["success_rate"],
            "interval_95": [round(low, 4), round(high, 4)], "seeds": [result["seeds"][0], result["seeds"][-1]]}


def study_run(name: str, plan: dict[str, Any], train_ds: DemoDataset) -> dict[str, Any]:
    """Train one run through the CLI, then measure its selected checkpoint; its results entry."""
    command = train_command(name, plan)
    print("$", " ".join(command[1:]), flush=True)
    subprocess.run(command, check=True)
    run_dir = RUNS / name
    history = json.loads((run_dir / "history.json").read_text())["history"]
    chosen = run_dir / "best.pt" if (run_dir / "best.pt").exists() else run_dir / "last.pt"
    policy = load_policy(chosen)
    started = time.perf_counter()
    test = evaluate(policy, episodes=TEST_EPISODES, seed=TEST_SEED, exclude_seeds={int(s) for s in train_ds.seeds},
                    keep_rollouts=False)
    own = evaluate(policy, seeds=[int(s) for s in train_ds.seeds[:TRAIN_SCENE_EPISODES]], task=data_task(train_ds),
                   keep_rollouts=False)
    evals_s = time.perf_counter() - started
    cpu = resolve_device("cpu")
    frames = train_ds.with_frames(policy.config.frames)
    eval_mode = validation_loss(policy, frames, get_recipe(plan["recipe"]).batch_size, cpu,
                                autocast_dtype(get_recipe(plan["recipe"]), cpu))
    validation = [{"epoch": h["epoch"], "success_rate": h["success_rate"]} for h in history if "success_rate" in h]
    train_s = sum(h.get("train_s", 0.0) for h in history)
    rollouts_s = sum(h.get("eval_s", 0.0) for h in history)
    return {
        **plan, "command": " ".join(["python", *command[1:]]), "checkpoint": chosen.name,
        "selected_epoch": max(validation, key=lambda v: (v["success_rate"], v["epoch"]))["epoch"] if validation else None,
        "losses": [{k: h.get(k) for k in ("epoch", "loss", "pos", "rot", "release", "val_loss", "val_pos", "val_rot",
                                          "val_release")} for h in history],
        "final_train_loss": history[-1]["loss"], "final_val_loss": history[-1].get("val_loss"),
        # the selected checkpoint's loss on its own training demonstrations in eval mode (as it acts)
        "train_loss_eval_mode": {k.replace("val_", "train_eval_"): v for k, v in eval_mode.items()},
        "success_history": validation, "test": success(test), "train_scenes": success(own),
        "train_s": round(train_s, 1), "validation_rollouts_s": round(rollouts_s, 1), "measure_s": round(evals_s, 1),
        "compute_min": round((train_s + rollouts_s + evals_s) / S_PER_MIN, 1), "device": device_name(cpu),
    }


def open_loop_errors_mm(policy: Policy, ds: DemoDataset, episodes: int = OPEN_LOOP_EPISODES) -> dict[str, Any]:
    """Median and 90th-percentile x-y distance (mm) of each move from the oracle's, on the demos' own observations.

    In eval mode and fp32, as ``act`` runs: move 0 goes above the object, 1 onto it, 2 above the
    container, 3 into it. Moves 0 and 2 must find an item in the images; 1 and 3 can follow the arm.
    """
    ds = ds.with_frames(policy.config.frames)
    policy.eval()
    language = policy.language.encode(ds.instructions)
    index = np.arange(min(episodes, ds.episodes) * 4)
    predicted = []
    with torch.no_grad():
        for first in range(0, len(index), OPEN_LOOP_BATCH):
            batch = ds.batch(index[first:first + OPEN_LOOP_BATCH], image_size=policy.config.image_size)
            batch["language"] = language[batch["episode"]]
            predicted.append(denormalize_pos(policy(batch)["pos"]).numpy())
    error = MM_PER_M * np.linalg.norm((np.concatenate(predicted) - ds.actions["action_pos"][index])[:, :2], axis=1)
    by_move = error.reshape(-1, 4).astype(np.float64)  # rounded as float64: 34.9, not 34.900001525878906
    return {"median": np.median(by_move, axis=0).round(1).tolist(),
            "p90": np.percentile(by_move, 90, axis=0).round(1).tolist(), "episodes": len(by_move)}


def load_results() -> dict[str, Any]:
    """The results file so far, or an empty one."""
    if not RESULTS.exists():
        return {"format": RESULTS_FORMAT, "runs": {}}
    table = read_json(RESULTS, "paper-network results", "delete it to start over")
    if not isinstance(table, dict) or table.get("format") != RESULTS_FORMAT:
        raise SystemExit(f"{RESULTS} is not a results file of this study (format {RESULTS_FORMAT}); delete it")
    return table


def print_table(table: dict[str, Any]) -> None:
    """Run, epochs, final losses, train-scene and held-out success, compute."""
    print(f"{'run':<11} {'epochs':>6} {'train loss':>10} {'val loss':>9} {'eval-mode':>9} {'own scenes':>14} "
          f"{'held-out (95 %)':>22} {'min':>5}  move 0 mm: train/val demos")
    for name, run in table["runs"].items():
        own, test = run["train_scenes"], run["test"]
        low, high = test["interval_95"]
        print(f"{name:<11} {run['epochs']:>6} {run['final_train_loss']:>10.4f} {run['final_val_loss']:>9.4f} "
              f"{run['train_loss_eval_mode']['train_eval_loss']:>9.4f} "
              f"{own['successes']:>4}/{own['episodes']:<3} ({own['interval_95'][0]:.0%}-{own['interval_95'][1]:.0%}) "
              f"{test['successes']:>4}/{test['episodes']:<3} {test['rate']:>4.0%} ({low:.0%}-{high:.0%}) "
              f"{run['compute_min']:>5}  {_move0(run, 'train_demos')}/{_move0(run, 'val_demos')}")


def _move0(run: dict[str, Any], demos: str) -> str:
    """The median open-loop error of the first move on ``demos`` (mm), or "-" before it is measured."""
    errors = run.get("open_loop_xy_error_mm", {}).get(demos)
    return "-" if errors is None else f"{errors['median'][0]:.0f}"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", nargs="+", choices=list(run_plan(DEFAULT_LONG_EPOCHS)),
                        default=list(run_plan(DEFAULT_LONG_EPOCHS)))
    parser.add_argument("--long-epochs", type=int, default=DEFAULT_LONG_EPOCHS)
    args = parser.parse_args(argv)
    collect_demos(DEMOS, N_DEMOS, seed=DEMO_SEED, workers=COLLECT_WORKERS, image_size=OBSERVATION_SIZE_PX)
    collect_demos(VAL_DEMOS, N_VAL_DEMOS, seed=VAL_DEMO_SEED, workers=COLLECT_WORKERS, image_size=OBSERVATION_SIZE_PX)
    train_ds, val_ds = DemoDataset(DEMOS), DemoDataset(VAL_DEMOS)
    if np.intersect1d(train_ds.seeds, val_ds.seeds).size:
        raise SystemExit("the validation demonstrations share seeds with the training ones")
    table = load_results()
    table.update(demos=str(DEMOS), val_demos=str(VAL_DEMOS), val_demo_seed=VAL_DEMO_SEED, test_seed=TEST_SEED)
    plans = run_plan(args.long_epochs)
    for name in args.runs:
        done = table["runs"].get(name)
        if done and all(done.get(k) == v for k, v in plans[name].items()):
            continue
        table["runs"][name] = study_run(name, plans[name], train_ds)
        write_text(RESULTS, json.dumps(table, indent=1) + "\n")
    for name, run in table["runs"].items():  # cheap (forward passes only): filled in where a run lacks it
        if "open_loop_xy_error_mm" not in run:
            policy = load_policy(RUNS / name / run["checkpoint"])
            run["open_loop_xy_error_mm"] = {"train_demos": open_loop_errors_mm(policy, train_ds),
                                            "val_demos": open_loop_errors_mm(policy, val_ds)}
            write_text(RESULTS, json.dumps(table, indent=1) + "\n")
    print_table(table)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
