"""Behavioural cloning (§3.3.4, §5.2): fit the policy to the oracle's actions, judge it by rollouts.

The paper's recipe: Adam, learning rate 5e-4 decayed to 1e-5 by cosine
annealing, mini-batches of 20, 450 epochs at 128×256 on a GPU, evaluation by 40
rollouts every 10 epochs. That is ~18 hours on a 2-core CPU, so labkit also has
a ``cpu`` recipe (smaller network input, bf16 autocast where the CPU has it).
Both are listed in :data:`RECIPES`; ``train`` takes either.

A run writes into ``out``: ``last.pt`` (weights and optimizer, every epoch,
atomically), ``best.pt`` (the best validation success so far) and
``history.json``. Started again on the same folder it resumes after the last
finished epoch.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from labkit.atomic import write_text
from labkit.evaluation import VALIDATION_SEED, evaluate
from labkit.oracle import ACTIONS_PER_EPISODE
from labkit.policy import CheckpointError, Policy, PolicyConfig, bc_loss, get_config, load_policy, normalize_pos
from labkit.progress import progress


@dataclass(frozen=True)
class Recipe:
    """How a policy is trained (the paper's §5.2 values by default)."""

    name: str
    epochs: int
    image_size: tuple[int, int]  # what the network sees
    eval_every: int
    batch_size: int = 20
    lr: float = 5e-4
    lr_min: float = 1e-5
    precision: str = "auto"  # "auto": bf16 autocast where the CPU/GPU supports it, else fp32
    keypoint_lr: float = 1e-2  # the language keypoints (labkit's addition) learn faster than the rest


RECIPES: dict[str, Recipe] = {
    "paper": Recipe("paper", epochs=450, image_size=(128, 256), eval_every=10),
    "cpu": Recipe("cpu", epochs=20, image_size=(64, 128), eval_every=5),
    # notebooks 04-06: a minute on 2 cores (small demos at 64x128, the network sees 32x64)
    "notebook": Recipe("notebook", epochs=10, image_size=(32, 64), eval_every=10),
}


def bf16_available(device: torch.device) -> bool:
    """bf16 autocast pays off on CPUs with AMX/AVX-512-BF16 and on recent GPUs."""
    if device.type == "cuda":
        return torch.cuda.is_bf16_supported()
    try:
        flags = Path("/proc/cpuinfo").read_text()
    except OSError:
        return False
    return "amx_bf16" in flags or "avx512_bf16" in flags


@dataclass
class TrainResult:
    """What ``train`` returns: the final policy and the run's history."""

    policy: Policy
    history: list[dict[str, Any]] = field(default_factory=list)
    best_success: float | None = None
    out: Path | None = None

    @property
    def success_history(self) -> list[tuple[int, float]]:
        """(epoch, validation success rate) for every evaluation."""
        return [(h["epoch"], h["success_rate"]) for h in self.history if "success_rate" in h]


def _dataset(data, frames: int):
    from labkit.demos import DemoDataset

    if isinstance(data, DemoDataset):
        if data.frames != frames:
            return DemoDataset(data.path, frames=frames)
        return data
    return DemoDataset(data, frames=frames)


def _batch(ds, index: np.ndarray, language: torch.Tensor, episode_of: np.ndarray) -> dict[str, torch.Tensor]:
    """Gather transitions ``index`` straight from the dataset's uint8 arrays (no per-item Python)."""
    frames = ds.frame_index[index]  # (B, n) observation ids, the last one the action was taken in
    steps = frames[:, -1]
    batch = {key: torch.from_numpy(ds.obs[key][frames]) for key in ("rgb_top", "rgb_front", "seg_top", "seg_front")}
    batch["ee_state"] = torch.from_numpy(ds.obs["ee_state"][steps])
    batch["language"] = language[episode_of[index]]
    batch["pos"] = normalize_pos(torch.from_numpy(ds.actions["action_pos"][index]))
    batch["rot"] = torch.from_numpy(ds.actions["action_rot"][index])
    batch["release"] = torch.from_numpy(ds.actions["action_release"][index].astype(np.float32))
    return batch


def _parameter_groups(policy: Policy, recipe: Recipe) -> list[dict[str, Any]]:
    """Adam's groups: the keypoints at ``recipe.keypoint_lr``, everything else at ``recipe.lr``.

    The keypoints are the queries and the linear map from keypoints to position, a small
    regression that fits slowly at the ResNet's 5e-4. Trained alone on the 1000 demos for
    20 epochs, the two reach a median position error of 11 mm at 5e-4 and 5 mm at 1e-2.
    """
    fast = []
    if policy.keypoints is not None:
        fast = [*policy.keypoints.parameters(), *policy.keypoint_pos.parameters()]
    ids = {id(p) for p in fast}
    groups = [{"params": [p for p in policy.parameters() if id(p) not in ids]}]
    if fast:
        groups.append({"params": fast, "lr": recipe.keypoint_lr})
    return groups


def _fingerprint(ds) -> dict[str, Any]:
    return {"settings": ds.meta.get("settings"), "episodes": ds.episodes}  # the settings hold the seed


def trained_config(config: str | PolicyConfig, recipe: Recipe, observation_size: tuple[int, int]) -> PolicyConfig:
    """The config ``train`` builds: a named one at the recipe's image size, and the data's observation size."""
    base = config if isinstance(config, PolicyConfig) else get_config(config, image_size=recipe.image_size)
    return dataclasses.replace(base, observation_size=tuple(observation_size))


def train(config: str | PolicyConfig, data, *, epochs: int | None = None, eval_every: int | None = None,
          eval_episodes: int = 40, seed: int = 0, out: str | Path | None = None, recipe: str | Recipe = "cpu",
          device: str | None = None, n_distractors: int = 1, quiet: bool = False) -> TrainResult:
    """Behavioural cloning of ``config`` ("ours", "no_embedding", "no_stacking") on demonstrations ``data``.

    ``data``: a :class:`~labkit.demos.DemoDataset` or its folder. ``eval_every=0``: no rollouts.
    ``out``: a folder for checkpoints and history (resumes if it holds a run of the same settings).
    """
    recipe = RECIPES[recipe] if isinstance(recipe, str) else recipe
    epochs = recipe.epochs if epochs is None else int(epochs)
    eval_every = recipe.eval_every if eval_every is None else int(eval_every)
    ds = _dataset(data, (config if isinstance(config, PolicyConfig) else get_config(config)).frames)
    config = trained_config(config, recipe, ds.image_size)
    dev = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
    use_bf16 = recipe.precision == "bf16" or (recipe.precision == "auto" and bf16_available(dev))
    torch.manual_seed(seed)
    policy = Policy(config).to(dev)  # channels_last measured slower with bf16 autocast on this CPU
    optimizer = torch.optim.Adam(_parameter_groups(policy, recipe), lr=recipe.lr)
    steps_per_epoch = math.ceil(len(ds) / recipe.batch_size)
    total_steps = max(1, epochs * steps_per_epoch)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, T_max=total_steps, eta_min=recipe.lr_min)
    settings = {"config": dataclasses.asdict(config), "recipe": dataclasses.asdict(recipe), "epochs": epochs,
                "eval_every": eval_every, "eval_episodes": eval_episodes, "seed": seed,
                "n_distractors": n_distractors, "data": _fingerprint(ds)}
    history: list[dict[str, Any]] = []
    best: float | None = None
    start_epoch = 0
    out_dir = Path(out) if out is not None else None
    if out_dir is not None:
        out_dir.mkdir(parents=True, exist_ok=True)
        last = out_dir / "last.pt"
        if last.exists():
            start_epoch, history, best = _resume(last, settings, policy, optimizer, schedule)
    language = policy.language.encode(ds.instructions).to(dev)  # frozen: every instruction encoded once
    episode_of = np.repeat(np.arange(ds.episodes), ACTIONS_PER_EPISODE)
    exclude = {int(s) for s in ds.seeds}
    bar = progress(total=epochs, desc=f"train {config.name}", initial=start_epoch, unit="epoch")
    for epoch in range(start_epoch + 1, epochs + 1):
        started = time.perf_counter()
        policy.train()
        order = np.random.default_rng([seed, epoch]).permutation(len(ds))
        sums = {"loss": 0.0, "pos": 0.0, "rot": 0.0, "release": 0.0}
        for first in range(0, len(ds), recipe.batch_size):
            batch = {k: v.to(dev) for k, v in _batch(ds, order[first:first + recipe.batch_size], language,
                                                     episode_of).items()}
            with torch.autocast(dev.type, dtype=torch.bfloat16, enabled=use_bf16):
                pred = policy(batch)
            pred = {k: v.float() for k, v in pred.items()}
            loss, terms = bc_loss(pred, batch, config.loss_weights)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            schedule.step()
            share = len(batch["pos"]) / len(ds)
            sums["loss"] += loss.item() * share
            for k, v in terms.items():
                sums[k] += v.item() * share
        record: dict[str, Any] = {"epoch": epoch, **{k: round(v, 6) for k, v in sums.items()},
                                  "lr": schedule.get_last_lr()[0], "train_s": round(time.perf_counter() - started, 2)}
        if eval_every and (epoch % eval_every == 0 or epoch == epochs):
            t = time.perf_counter()
            policy.cpu()
            result = evaluate(policy, episodes=eval_episodes, seed=VALIDATION_SEED, n_distractors=n_distractors,
                              exclude_seeds=exclude, keep_rollouts=False)
            policy.to(dev)
            record.update(success_rate=result["success_rate"], eval_s=round(time.perf_counter() - t, 2))
            if best is None or result["success_rate"] > best:
                best = result["success_rate"]
                if out_dir is not None:
                    policy.save(out_dir / "best.pt", extra={"epoch": epoch, "success_rate": best, "settings": settings})
        history.append(record)
        if out_dir is not None:
            state = {"epoch": epoch, "history": history, "best": best, "settings": settings,
                     "optimizer": optimizer.state_dict(), "schedule": schedule.state_dict()}
            policy.save(out_dir / "last.pt", extra=state)
            write_text(out_dir / "history.json",
                       json.dumps({"settings": settings, "history": history, "best_success": best}, indent=1) + "\n")
        bar.update(1)
        bar.set_postfix(loss=f"{sums['loss']:.4f}", **({"success": record["success_rate"]} if "success_rate" in record else {}))
    bar.close()
    policy.cpu().eval()
    return TrainResult(policy=policy, history=history, best_success=best, out=out_dir)


def _resume(last: Path, settings: dict[str, Any], policy: Policy, optimizer, schedule):
    """Load the state of an interrupted run; refuse one trained with other settings."""
    payload = torch.load(last, map_location="cpu", weights_only=True)
    extra = payload.get("extra", {})
    stored = json.loads(json.dumps(extra.get("settings") or {}))
    wanted = json.loads(json.dumps(settings))
    if stored != wanted:
        differs = sorted(k for k in wanted if wanted[k] != stored.get(k))
        raise CheckpointError(f"{last} is a run with other settings ({', '.join(differs)} differ); "
                              f"use another --out folder, or delete it to start over")
    resumed = load_policy(last)
    policy.load_state_dict(resumed.state_dict())
    optimizer.load_state_dict(extra["optimizer"])
    schedule.load_state_dict(extra["schedule"])
    return int(extra["epoch"]), list(extra["history"]), extra["best"]
