"""Stage 7: the full experiment — the paper's Table 2 and Figure 3, made by one command.

``python -m labkit experiment table2`` collects (or reuses) the 1000 demonstrations, trains the
three Table 2 configurations with one recipe, validates each every k epochs on 40 episodes
(validation seeds), tests the checkpoint validation selected on 100 held-out episodes (test
seeds, never used for training or selection) and writes ``data/results/table2.json``. Every
stage resumes: the demonstrations (collection is deterministic), the training runs (``last.pt``)
and the rows already in the results file, so an interrupted experiment loses at most an epoch.
The file is written by the run only; notebook 07 and the README read it.
"""

from __future__ import annotations

import dataclasses
import json
import platform
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from labkit.atomic import write_text
from labkit.devices import resolve_device
from labkit.evaluation import VALIDATION_SEED, evaluate

#: The rows of Table 2: the paper's network and its two ablations, then labkit's keypoint rows.
TABLE2_ROWS = ("paper", "no_embedding", "paper_no_stacking", "ours", "no_stacking")
#: Base seed of the held-out test episodes (validation uses VALIDATION_SEED, demos their own seeds).
TEST_SEED = 2_000_000
#: The paper's Table 2 (RTX 2080 Ti, 450 epochs, 128x256, ~8 hours per row): best validation success, by
#: the labkit row that is the same network. labkit's keypoint rows have no counterpart in the paper.
PAPER_TABLE2 = {"paper": 0.85, "no_embedding": 0.03, "paper_no_stacking": 0.825}
#: The paper's note on `ours`: about 70 % on average after epoch 200.
PAPER_OURS_AVERAGE = 0.70
PAPER_HARDWARE = "NVIDIA RTX 2080 Ti, 450 epochs per row (about 8 hours)"
#: Failed test rollouts kept per row for Figure 4-style pictures.
FAILURES_KEPT = 3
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
    from labkit.training import DEFAULT_RECIPE

    return Path(results) / ("table2.json" if recipe == DEFAULT_RECIPE else f"table2_{recipe}.json")


def demos_path(data: str | Path, observation_size: tuple[int, int]) -> Path:
    """Where the experiment keeps its 1000 demonstrations: ``data/demos`` at 128x256, else ``data/demos_HxW``."""
    h, w = observation_size
    return Path(data) / ("demos" if (h, w) == (128, 256) else f"demos_{h}x{w}")


def load_table(path: str | Path) -> dict[str, Any]:
    """A results file written by :func:`run_table2`; a clear error when it is missing or foreign."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no results at {path}: run `python -m labkit experiment table2` to make them")
    table = json.loads(path.read_text(encoding="utf-8"))
    if table.get("format") != RESULTS_FORMAT or "rows" not in table:
        raise ValueError(f"{path} is not a labkit Table 2 results file (format {RESULTS_FORMAT})")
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
    from labkit.demos import DemoDataset, collect_demos
    from labkit.policy import CONFIGS
    from labkit.training import DEFAULT_RECIPE, get_recipe, trained_config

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
            policy.save(checkpoint, half=True, extra={"test": {k: row[k] for k in
                                                               ("success_final", "test_episodes", "test_seeds")}})
    return table


def network_of(name: str) -> str:
    """"paper" for the paper's network (no keypoints), "keypoints" for labkit's rows."""
    from labkit.policy import PAPER_CONFIGS

    return "paper" if name in PAPER_CONFIGS else "keypoints"


def _row(name: str, dataset, settings: dict[str, Any], run_dir: Path, results: Path, dev: torch.device):
    """Train, validate and test one configuration; its results row (JSON) and the tested policy."""
    from labkit.policy import load_policy
    from labkit.training import train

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
    from labkit.policy import config_from_dict

    try:
        return config_from_dict(stored) == config
    except TypeError:  # a field this labkit does not know, or none at all
        return False


def keep_failures(rollouts, folder: Path, name: str, policy=None) -> list[str]:
    """Save the first few failed test rollouts (for the failure-case pictures); their file names.

    With a keypoint ``policy``, each file gets its :func:`explain_rollout` beside it
    (``<file>.explain.json``), so the pictures can be drawn without the run's checkpoint. The
    row's files from an earlier run are removed first, so the folder holds this run's only.
    """
    folder.mkdir(parents=True, exist_ok=True)
    for stale in [*folder.glob(f"{name}_seed*.npz"), *folder.glob(f"{name}_seed*.explain.json")]:
        stale.unlink()
    kept = []
    for r in [r for r in rollouts if not r.success][:FAILURES_KEPT]:
        path = folder / f"{name}_seed{r.seed}.npz"
        r.save(path)
        if policy is not None and policy.keypoints is not None:
            save_explanation(explain_rollout(policy, r), explanation_path(path))
        kept.append(path.name)
    return kept


def explanation_path(failure: str | Path) -> Path:
    """Where the explanation of a kept failure is stored: beside it, ``<name>.explain.json``."""
    failure = Path(failure)
    return failure.with_name(failure.stem + ".explain.json")


def save_explanation(explanations: list[dict[str, Any]], path: str | Path) -> Path:
    """:func:`explain_rollout`'s output as JSON (atomic): keypoints and weights per view, per action."""
    plain = [{"keypoints": {v: np.asarray(k).round(5).tolist() for v, k in e["keypoints"].items()},
              "weights": {v: np.asarray(w).round(5).tolist() for v, w in e["weights"].items()},
              "image_size": list(e["image_size"])} for e in explanations]
    write_text(path, json.dumps(plain) + "\n")
    return Path(path)


def load_explanation(path: str | Path) -> list[dict[str, Any]]:
    """An explanation written by :func:`save_explanation`, as :func:`labkit.viz.explained_rollout` takes it."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no explanation at {path}: it is written when the experiment keeps the failure")
    return [{"keypoints": {v: np.asarray(k) for v, k in e["keypoints"].items()},
             "weights": {v: np.asarray(w) for v, w in e["weights"].items()},
             "image_size": tuple(e["image_size"])} for e in json.loads(path.read_text(encoding="utf-8"))]


def table_rows(table: dict[str, Any]) -> list[dict[str, Any]]:
    """Table 2 as printable rows, the paper's network first, each beside the paper's number where it has one."""
    from labkit.evaluation import success_interval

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
    for r in table_rows(table):
        paper = "—" if r["paper_best"] is None else f"{r['paper_best']:.1%}"
        low, high = r["interval"]
        lines.append(f"| {r['config']} | {r['network']} | {paper} | {r['success_best']:.1%} | "
                     f"{r['success_final']:.0%} ({r['test']}; {low:.0%}–{high:.0%}) | {r['epochs']} | "
                     f"{r['wall_min']} min |")
    return "\n".join(lines)


def failure_kind(rollout) -> str:
    """Why a rollout failed, in the paper's Figure 4 terms, read from what the cup held at each step."""
    from labkit.catalog import parse_instruction

    if rollout.success:
        return "success"
    named = " ".join(parse_instruction(rollout.instruction).pick)
    held = [info.get("holding") for info in rollout.infos if info.get("holding")]
    if not held:
        return "never gripped anything (missed the object)"
    if named not in held:
        return "gripped the wrong item"
    if rollout.failure:
        return f"held the named object, then: {rollout.failure}"
    return "held the named object but did not leave it in the container"


#: A move farther than this from where the oracle would go (on the table, x and y) counts as wrong:
#: the oracle's own noise is 3 mm, and a grasp 20 mm off still grips 98 % of the time.
WRONG_MOVE_TOLERANCE_M = 0.02


def lookalikes(item: tuple[str, str], items) -> list[tuple[str, str]]:
    """The items of a scene that share a color or a shape with ``item`` (and are not it)."""
    from labkit.tasks import looks_like

    return [other for other in items if looks_like(other, item)]


def first_wrong_move(rollout, n_distractors: int = 1, **task: Any) -> dict[str, Any] | None:
    """The first move of a rollout that lands more than WRONG_MOVE_TOLERANCE_M from the oracle's target.

    The rollout is replayed in its scene (same seed, same actions: the simulator is deterministic)
    and, before each move, the oracle's noiseless waypoint is read. Returns ``None`` if no move
    was wrong, else the step (0-based), the item the move was for, the error, the scene item nearest
    to where the tip went, and the look-alikes of the target (same color or shape) with the distance
    from the move to the midpoint between each and the target, the mark of a choice split between
    them. ``task``: the env's other task settings the rollout was made with (:mod:`labkit.tasks`:
    ``distractor_sampler``, ``wording``, ``split``).
    """
    from labkit.catalog import parse_instruction
    from labkit.env import PutInEnv
    from labkit.oracle import ACTIONS_PER_EPISODE, waypoint

    size = tuple(np.asarray(rollout.observations[0]["rgb_top"]).shape[:2])
    env = PutInEnv(n_distractors=n_distractors, image_size=size, **task)
    _, info = env.reset(seed=rollout.seed)
    named = parse_instruction(rollout.instruction)
    try:
        if info["instruction"] != rollout.instruction:
            raise ValueError(f"seed {rollout.seed} with {n_distractors} distractor(s) {task or ''} is not this rollout's scene "
                             f"({info['instruction']!r}, not {rollout.instruction!r}); replay needs an episode of "
                             "labkit.evaluate (seeded scene, sampled instruction)")
        for t, action in enumerate(rollout.actions):
            target, _ = waypoint(env, min(t, ACTIONS_PER_EPISODE - 1))
            went = np.asarray(action["pos"], dtype=float)[:2]
            error_m = float(np.linalg.norm(went - target[:2]))
            if error_m > WRONG_MOVE_TOLERANCE_M:
                aim = named.pick if env.holding is None else named.place
                centre = {item: env.item_pose(item)[0][:2] for item in env.items}
                candidates = [item for item in env.items if item != env.holding]  # not what hangs from the cup
                nearest = min(candidates, key=lambda item: np.linalg.norm(went - centre[item]))
                split = {" ".join(other): 1000 * float(np.linalg.norm(went - (centre[aim] + centre[other]) / 2))
                         for other in lookalikes(aim, env.items)}
                return {"step": t, "for": " ".join(aim), "error_mm": 1000 * error_m, "nearest": " ".join(nearest),
                        "nearest_mm": 1000 * float(np.linalg.norm(went - centre[nearest])),
                        "midpoint_mm": split}
            env.step(action)
    finally:
        env.close()
    return None


#: How close to an item's centre a move must land to count as going for that item.
ITEM_REACH_M = 0.04


def wrong_move_cause(move: dict[str, Any] | None) -> str:
    """What a :func:`first_wrong_move` says went wrong, in a few words (grounding or precision)."""
    if move is None:
        return "no wrong move (it went where the oracle would, and the physics failed)"
    split = min(move["midpoint_mm"].values(), default=float("inf"))
    if split < move["error_mm"] / 2:
        return "split between look-alikes (the move landed near their midpoint)"
    if move["nearest_mm"] > 1000 * ITEM_REACH_M:
        return "went to no item (lost)"
    if move["nearest"] != move["for"]:
        alike = move["nearest"] in move["midpoint_mm"]
        return "went for a look-alike" if alike else "went for another item"
    return "imprecise (near the right item, too far to succeed)"


def explain_rollout(policy, rollout) -> list[dict[str, Any]]:
    """:meth:`labkit.Policy.explain` at every action of a rollout, for :func:`labkit.viz.explained_rollout`."""
    return [policy.explain(rollout.observations[:t + 1], rollout.instruction) for t in range(len(rollout.actions))]


def load_failures(table: dict[str, Any], results: str | Path, row: str) -> list:
    """The failed test rollouts a row kept (files under ``results/failures``)."""
    from labkit.evaluation import Rollout

    return [Rollout.load(Path(results) / "failures" / name) for name in table["rows"][row]["failures"]]


def load_explanations(table: dict[str, Any], results: str | Path, row: str) -> list[list[dict[str, Any]]]:
    """The stored explanations of a row's kept failures, in :func:`load_failures` order (keypoint rows only)."""
    return [load_explanation(explanation_path(Path(results) / "failures" / name)) for name in table["rows"][row]["failures"]]


def expected_best(p: float, evaluations: int, episodes: int, trials: int = 20_000, seed: int = 0) -> float:
    """The mean of the best of ``evaluations`` success rates, each measured on ``episodes`` episodes,
    of a policy whose true success rate is ``p`` and never changes (simulated, ``trials`` times).

    What reporting the best validation figure adds to a policy that does not improve at all.
    """
    if not 0.0 <= p <= 1.0 or evaluations < 1 or episodes < 1:
        raise ValueError(f"need 0 <= p <= 1 and at least one evaluation and episode, got p={p}, "
                         f"evaluations={evaluations}, episodes={episodes}")
    rates = np.random.default_rng(seed).binomial(episodes, p, size=(trials, evaluations)) / episodes
    return float(rates.max(axis=1).mean())


def average_success(history: list[dict[str, Any]], from_epoch: int) -> float:
    """Mean validation success of the evaluations at epochs >= ``from_epoch`` (the paper's "average after 200")."""
    rates = [h["success_rate"] for h in history if "success_rate" in h and h["epoch"] >= from_epoch]
    if not rates:
        raise ValueError(f"no evaluation at or after epoch {from_epoch}")
    return sum(rates) / len(rates)
