"""Stage 6: behavioural cloning (§3.3.4, §5.2): fit the policy to the oracle's actions, judge it by rollouts.

A module of notebook 06 (``06_language_conditioning``), with :mod:`labkit.policy` and
:mod:`labkit.evaluation`; notebooks 04–06 train their policies with its ``notebook`` recipe.

The paper's recipe: Adam, learning rate 5e-4 decayed to 1e-5 by cosine
annealing, mini-batches of 20, 450 epochs at 128×256 on a GPU, evaluation by 40
rollouts every 10 epochs. That is ~18 hours on a 2-core CPU. labkit's ``fast``
recipe (the default) trains the same network on demonstrations rendered at
64×128 that the network sees at 32×64, for a few epochs, in minutes; the
``notebook`` recipe is a smaller version of it for notebooks 04–06. All are
listed in :data:`RECIPES`; ``train`` takes any of them.

A run writes into ``out``: ``last.pt`` (weights and optimizer, every epoch,
atomically), ``best.pt`` (the best validation success so far) and
``history.json``. Started again on the same folder it resumes after the last
finished epoch. With ``val_data`` (held-out demonstrations) every epoch's history entry also
holds ``val_loss``: the same BC loss on them, in eval mode, without gradients
(:func:`validation_loss`), so that a run shows whether it fits or overfits its data.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from labkit import distributed
from labkit.argcheck import SettingError, existing_folder, non_negative_int, positive_int, seed_int
from labkit.atomic import write_text
from labkit.dataset import DemoDataset
from labkit.devices import PRECISION_NAMES, resolve_device
from labkit.distributed import Group
from labkit.env import DEFAULT_IMAGE_SIZE_PX
from labkit.evaluation import VALIDATION_SEED, evaluate
from labkit.folderlock import folder_lock
from labkit.checkpoints import CheckpointError, load_policy, save_policy
from labkit.policy import Policy, PolicyConfig, bc_loss, get_config, normalize_pos
from labkit.progress import progress
from labkit.rollouts import DemoFormatError
from labkit.tasks import Task, TaskError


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
    precision: str = "auto"  # "auto": bf16 or fp16 autocast where the device supports it, else fp32 (autocast_dtype)
    keypoint_lr: float = 1e-2  # the language keypoints (labkit's addition) learn faster than the rest
    observation_size: tuple[int, int] = DEFAULT_IMAGE_SIZE_PX  # what its demonstrations are rendered at (`experiment` collects it)


#: Epochs of the fast recipe (1000 demonstrations, validated every 2 epochs) and of the notebook
#: recipe (300 demonstrations, validated once, at the end). Measured on fresh episodes (seeds
#: 7,000,000+, neither validation nor test): the fast recipe's last checkpoint succeeds in 191 of
#: 200 after 5 epochs and 198 after 8. The notebook recipe's `ours`, trained in fp32 (no bf16) on
#: 2 cores: 87/100 after 6 epochs, 93/100 after 7 (105 s of training), 92/100 after 8 (126 s);
#: under bf16, 91/100 after 6 and 90/100 after 7. Seven keeps a student's fp32 training under two
#: minutes on an AVX-512 CPU.
FAST_EPOCHS = 8
NOTEBOOK_EPOCHS = 7


RECIPES: dict[str, Recipe] = {
    # §5.2 as the paper ran it: a GPU job (about 8 hours on an RTX 2080 Ti)
    "paper": Recipe("paper", epochs=450, image_size=DEFAULT_IMAGE_SIZE_PX, eval_every=10),
    # session 3's CPU recipe (Table 2 of labkit 0.3.0): an hour of one core per row
    "cpu": Recipe("cpu", epochs=20, image_size=(64, 128), eval_every=5),
    # the default: 1000 demonstrations at 64x128, the network sees 32x64; minutes on 2 cores
    "fast": Recipe("fast", epochs=FAST_EPOCHS, image_size=(32, 64), eval_every=2, observation_size=(64, 128)),
    # notebooks 04-06: the fast recipe on fewer demonstrations, about two minutes on 2 cores
    "notebook": Recipe("notebook", epochs=NOTEBOOK_EPOCHS, image_size=(32, 64), eval_every=NOTEBOOK_EPOCHS,
                       observation_size=(64, 128)),
}
#: The recipe ``train`` and ``python -m labkit train`` use unless told otherwise.
DEFAULT_RECIPE = "fast"


def get_recipe(recipe: str | Recipe) -> Recipe:
    """A recipe by name (or the recipe itself); a clear error for an unknown name."""
    if isinstance(recipe, Recipe):
        return recipe
    if recipe not in RECIPES:
        raise ValueError(f"unknown recipe {recipe!r}; valid: {', '.join(RECIPES)}")
    return RECIPES[recipe]


#: Environment variable that overrides every recipe's precision: ``fp32``, ``bf16`` or ``auto``.
#: ``LABKIT_PRECISION=fp32 pytest --nbval`` runs the course as a CPU without bf16 instructions would.
PRECISION_ENV = "LABKIT_PRECISION"
PRECISIONS = ("auto", "fp32", "bf16")


def precision_of(recipe: Recipe) -> str:
    """The precision asked for: ``$LABKIT_PRECISION`` when set, else the recipe's own."""
    asked = os.environ.get(PRECISION_ENV, "").strip().lower() or recipe.precision
    if asked not in PRECISIONS:
        raise ValueError(f"{PRECISION_ENV}={asked!r} is not a precision; valid: {', '.join(PRECISIONS)}")
    return asked


def autocast_dtype(recipe: Recipe, device: torch.device) -> torch.dtype | None:
    """The dtype a recipe's forward passes autocast to on ``device``; ``None``: no autocast, fp32 throughout.

    ``fp32`` (the recipe's or ``$LABKIT_PRECISION``'s) is fp32 on every device, ``bf16`` is bf16 on
    every device. ``auto`` picks per device:

    * CPU: bf16 where the CPU has AMX or AVX-512-BF16 (:func:`bf16_available`), else fp32;
    * CUDA: bf16 where ``torch.cuda.is_bf16_supported()``, else fp16;
    * MPS: fp16. torch 2.14 autocasts to fp16 on MPS and its ``torch.amp.GradScaler("mps")`` has
      MPS kernels (``_amp_foreach_non_finite_check_and_unscale_``, ``_amp_update_scale_``; the
      scaler takes the reciprocal of its scale in fp32 there, MPS has no fp64), so fp16 trains
      with gradient scaling as on CUDA rather than falling back to fp32. bf16 on MPS needs
      macOS 14, so ``auto`` does not pick it; ``LABKIT_PRECISION=bf16`` still can.

    fp16 trains with a ``torch.amp.GradScaler`` (:func:`needs_grad_scaler`): its 5 exponent bits
    would flush small gradients to zero unscaled; bf16 has fp32's range and needs none.
    """
    asked = precision_of(recipe)
    if asked == "fp32":
        return None
    if asked == "bf16":
        return torch.bfloat16
    if device.type == "cuda":
        return torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
    if device.type == "mps":
        return torch.float16
    return torch.bfloat16 if bf16_available(device) else None


def precision_name(recipe: Recipe, device: torch.device) -> str:
    """"fp32", "bf16" or "fp16": what a run of ``recipe`` trains at on ``device`` (part of its settings)."""
    return PRECISION_NAMES[autocast_dtype(recipe, device)]


#: The memory layout training keeps the network's weights in: oneDNN's CPU convolutions run
#: faster on channels-last tensors (``bench train``, the fast recipe: +14 % samples/s in fp32,
#: +3 % under bf16 autocast). The weights' values, and so the checkpoints, are the same either way.
MEMORY_FORMAT = torch.channels_last


def needs_grad_scaler(autocast: torch.dtype | None) -> bool:
    """Whether training at ``autocast`` scales its loss (fp16 only)."""
    return autocast == torch.float16


def uses_bf16(recipe: Recipe, device: torch.device) -> bool:
    """Whether a recipe trains under bf16 autocast on ``device`` ("auto": where it pays off)."""
    return autocast_dtype(recipe, device) == torch.bfloat16


def bf16_available(device: torch.device) -> bool:
    """bf16 autocast pays off on CPUs with AMX/AVX-512-BF16 and on recent GPUs."""
    if device.type == "cuda":
        return torch.cuda.is_bf16_supported()
    try:
        flags = Path("/proc/cpuinfo").read_text(encoding="ascii", errors="replace")  # Linux only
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
    if isinstance(data, DemoDataset):
        return data if data.frames == frames else data.with_frames(frames)
    return DemoDataset(data, frames=frames)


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
          eval_episodes: int = 40, seed: int = 0, out: str | Path | None = None, recipe: str | Recipe = DEFAULT_RECIPE,
          device: str | torch.device | None = "auto",
          n_distractors: int | tuple[int, int] | None = None, val_data=None) -> TrainResult:
    """Behavioural cloning of ``config`` ("ours", "no_embedding", "no_stacking", …) on demonstrations ``data``.

    ``data``: a :class:`~labkit.dataset.DemoDataset` or its folder. ``epochs`` at least 1;
    ``eval_every=0``: no rollouts (and no ``best.pt``).
    ``device``: "auto" (CUDA, else MPS, else the CPU), "cpu", "cuda", "cuda:N" or "mps"
    (:func:`labkit.devices.resolve_device`); it trains at :func:`autocast_dtype`'s precision there.
    ``out``: a folder for checkpoints and history (resumes if it holds a run of the same settings;
    while another process trains into it, waits for that one, saying so, then resumes).
    Validation rollouts ask what the data's episodes asked (:func:`data_task`); ``n_distractors``
    overrides their distractor count. ``val_data``: held-out demonstrations (a DemoDataset or its
    folder, at the data's observation size, no episode seed shared with ``data``); each epoch's
    history entry then holds their loss, ``val_loss`` (and ``val_pos``, ``val_rot``, ``val_release``).

    Every setting is checked before any training (:class:`labkit.argcheck.SettingError`,
    :class:`labkit.tasks.TaskError`, and :class:`CheckpointError` for an ``out`` that holds a run
    of other settings); nothing is written for a refused one.
    """
    eval_episodes, seed = positive_int(eval_episodes, "eval_episodes"), seed_int(seed)
    run = _start(config, data, *resolve_schedule(recipe, epochs, eval_every), eval_episodes, seed, device, n_distractors,
                 val_data)
    out_dir = Path(out) if out is not None else None
    with _run_folder(out_dir, run.group):
        return _fit(run, out_dir, eval_episodes, seed)


@contextlib.contextmanager
def _run_folder(out_dir: Path | None, group: Group) -> Iterator[None]:
    """A run's folder held by one run at a time: another ``train`` into it waits, then resumes (and finds it done).

    Rank 0 (the process that writes) takes the folder's lock (:func:`labkit.folderlock.folder_lock`, which
    removes a killed run's temporaries); under torchrun the others wait for it, so that all resume from one state.
    """
    if out_dir is None:
        yield
        return
    with folder_lock(out_dir, "training run") if group.main else contextlib.nullcontext():
        group.barrier()
        yield


def _fit(run: _Run, out_dir: Path | None, eval_episodes: int, seed: int) -> TrainResult:
    """The run ``train`` set up, resumed from ``out_dir`` where it holds one, trained to its last epoch."""
    policy, group = run.policy, run.group
    start_epoch, history, best = 0, [], None
    if out_dir is not None and (out_dir / "last.pt").exists():
        start_epoch, history, best = _resume(out_dir / "last.pt", run.settings, policy, run.optimizer, run.schedule,
                                             run.scaler)
    language = policy.language.encode(run.ds.instructions).to(run.dev)  # frozen: every instruction encoded once
    val_language = policy.language.encode(run.val.instructions).to(run.dev) if run.val is not None else None
    model = policy if group.size == 1 else torch.nn.parallel.DistributedDataParallel(policy)
    bar = progress(total=run.epochs, desc=f"train {policy.config.name}", initial=start_epoch, unit="epoch",
                   shown=group.main)
    for epoch in range(start_epoch + 1, run.epochs + 1):
        record = _train_epoch(model, run.optimizer, run.schedule, run.ds, language, run.recipe, epoch, seed, run.dev,
                              run.autocast, group, run.scaler)
        if run.val is not None and group.main:
            record.update(validation_loss(policy, run.val, run.recipe.batch_size, run.dev, run.autocast, val_language))
        if run.eval_every and (epoch % run.eval_every == 0 or epoch == run.epochs) and group.main:
            record.update(_validate(policy, eval_episodes, run.task, {int(s) for s in run.ds.seeds}, run.dev))
            if best is None or record["success_rate"] >= best:  # a tie goes to the later, more trained one
                best = record["success_rate"]
                if out_dir is not None:
                    save_policy(policy, out_dir / "best.pt", extra={"epoch": epoch, "success_rate": best, "settings": run.settings})
        history.append(record)
        if out_dir is not None and group.main:
            _save_run(out_dir, policy, run.optimizer, run.schedule, run.settings, history, best, epoch == run.epochs,
                      run.scaler)
        group.barrier()  # the others wait while rank 0 validates and saves
        bar.update(1)
        bar.set_postfix(loss=f"{record['loss']:.4f}", **({"val_loss": f"{record['val_loss']:.4f}"} if "val_loss" in record else {}),
                        **({"success": record["success_rate"]} if "success_rate" in record else {}))
    bar.close()
    distributed.leave(group)
    policy.cpu().eval()
    return TrainResult(policy=policy, history=history, best_success=best, out=out_dir)


@dataclass
class _Run:
    """What a training run is set up with: the network, its optimizer and schedule, the data, the settings."""

    recipe: Recipe
    epochs: int
    eval_every: int
    ds: Any
    dev: torch.device
    group: Group
    policy: Policy
    optimizer: torch.optim.Optimizer
    schedule: Any
    task: Task  # what the validation rollouts ask
    settings: dict[str, Any]  # everything that decides the run (a resumed run must match it)
    autocast: torch.dtype | None  # autocast_dtype: bf16, fp16 or None (fp32)
    scaler: torch.amp.GradScaler  # enabled for fp16 only; disabled, it passes the loss and step through
    val: Any = None  # the held-out demonstrations of val_loss, or None


def _start(config, data, recipe: Recipe, epochs: int, eval_every: int, eval_episodes: int, seed: int,
           device: str | torch.device | None, n_distractors, val_data=None) -> _Run:
    """Set a run up: the data with the config's frames, a seeded fresh policy, Adam and its cosine schedule."""
    ds = _dataset(data, (config if isinstance(config, PolicyConfig) else get_config(config)).frames)
    val = _val_dataset(val_data, ds) if val_data is not None else None
    config = trained_config(config, recipe, ds.image_size)
    dev = resolve_device(device)
    group, dev = distributed.join(dev, recipe.batch_size)  # under torchrun: this process's rank and device
    torch.manual_seed(seed)
    policy = Policy(config).to(dev, memory_format=MEMORY_FORMAT)
    optimizer = torch.optim.Adam(_parameter_groups(policy, recipe), lr=recipe.lr, **_adam_options(dev))
    total_steps = max(1, epochs * math.ceil(len(ds) / recipe.batch_size))
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, T_max=total_steps, eta_min=recipe.lr_min)
    task = data_task(ds, n_distractors)
    recorded = task.to_json(omit_defaults=True)  # the count, and the sampler, wording and split beyond labkit 0.4's
    settings = {"config": dataclasses.asdict(config), "recipe": dataclasses.asdict(recipe), "epochs": epochs,
                "eval_every": eval_every, "eval_episodes": eval_episodes, "seed": seed,
                "n_distractors": recorded["n_distractors"], "data": _fingerprint(ds)}
    if len(recorded) > 1:  # whole, as Task.from_json reads it; a run of labkit 0.4's task records the count alone
        settings["validation_task"] = task.to_json()
    if val is not None:  # only when given: a run without it keeps the settings (and resumes) as before
        settings["val_data"] = _fingerprint(val)
    autocast = autocast_dtype(recipe, dev)
    settings["precision"] = PRECISION_NAMES[autocast]  # fp32 and bf16 runs are different runs: never resumed as each other
    scaler = torch.amp.GradScaler(dev.type, enabled=needs_grad_scaler(autocast))
    return _Run(recipe, epochs, eval_every, ds, dev, group, policy, optimizer, schedule, task, settings,
                autocast, scaler, val)


def _val_dataset(val_data, ds) -> Any:
    """The held-out demonstrations of ``val_loss``: a demo folder at ``ds``'s observation size, no seed of ``ds``'s."""
    if not isinstance(val_data, DemoDataset):
        val_data = existing_folder(val_data, "val_data")  # a SettingError for a missing path or a file
    try:
        val = _dataset(val_data, ds.frames)
    except (FileNotFoundError, DemoFormatError) as error:  # a folder that is not demonstrations: say which argument
        raise type(error)(f"val_data: {error}") from None
    if tuple(val.image_size) != tuple(ds.image_size):
        raise SettingError(f"val_data must be demonstrations at the training data's observation size "
                           f"{ds.image_size[0]}x{ds.image_size[1]}, got {val.image_size[0]}x{val.image_size[1]} "
                           f"in {val.path}")
    shared = np.intersect1d(val.seeds, ds.seeds)
    if len(shared):
        raise SettingError(f"val_data must be held-out demonstrations (no episode seed of the training data's), "
                           f"got {len(shared)} episode(s) that are also in the training data ({val.path}); "
                           f"collect them with another seed")
    return val


def _prepared(batch: dict[str, torch.Tensor], language: torch.Tensor, dev: torch.device) -> dict[str, torch.Tensor]:
    """A batch of ``DemoDataset.batch`` as the network and the loss take it: on ``dev``, positions in workspace units."""
    batch = {k: v.to(dev) for k, v in batch.items()}
    batch["language"] = language[batch["episode"]]
    batch["pos"] = normalize_pos(batch["pos"])  # the loss compares positions in workspace units
    return batch


def validation_loss(policy: Policy, ds, batch_size: int, dev: torch.device, autocast: torch.dtype | None,
                    language: torch.Tensor | None = None) -> dict[str, float]:
    """The BC loss of ``policy`` on every transition of ``ds``: eval mode, no gradient, training's precision.

    ``autocast``: the forward's dtype, as in training (None: fp32); ``language``: the encoded
    instructions of ``ds`` (encoded here if not given). Returns ``val_loss``, ``val_pos``,
    ``val_rot`` and ``val_release`` (means over the transitions). The policy is left in eval mode.
    """
    if language is None:
        language = policy.language.encode(ds.instructions).to(dev)
    policy.eval()
    sums = {"loss": 0.0, "pos": 0.0, "rot": 0.0, "release": 0.0}
    with torch.no_grad():
        for first in range(0, len(ds), batch_size):
            index = np.arange(first, min(first + batch_size, len(ds)))
            batch = _prepared(ds.batch(index, image_size=policy.config.image_size), language, dev)
            with torch.autocast(dev.type, dtype=autocast or torch.bfloat16, enabled=autocast is not None):
                pred = policy(batch)
            loss, terms = bc_loss({k: v.float() for k, v in pred.items()}, batch, policy.config.loss_weights)
            share = len(index) / len(ds)
            for k, v in zip(["loss", *terms], [loss, *terms.values()]):
                sums[k] += v.item() * share
    return {f"val_{k}": round(v, 6) for k, v in sums.items()}


def _adam_options(device: torch.device) -> dict[str, Any]:
    """Adam's fused kernel: one pass over all 11 M parameters instead of a dozen (~20 ms a step on a CPU)."""
    return {"fused": True} if device.type in ("cpu", "cuda") else {}


def _train_epoch(model, optimizer, schedule, ds, language: torch.Tensor, recipe: Recipe, epoch: int,
                 seed: int, dev: torch.device, autocast: torch.dtype | None, group: Group = Group(),
                 scaler: torch.amp.GradScaler | None = None) -> dict[str, Any]:
    """One pass over the transitions in a seeded order; the epoch's mean loss terms and its time.

    ``model``: the Policy, or the DistributedDataParallel around it; each of ``group``'s processes
    trains on its share of every batch (every process draws the same order). ``autocast``: the
    forward's dtype (None: fp32); ``scaler``: the fp16 GradScaler (none, or a disabled one: plain steps).
    """
    scaler = scaler if scaler is not None else torch.amp.GradScaler(dev.type, enabled=False)
    started = time.perf_counter()
    policy = getattr(model, "module", model)  # the Policy inside DistributedDataParallel
    model.train()
    order = np.random.default_rng([seed, epoch]).permutation(len(ds))
    sums = {"loss": 0.0, "pos": 0.0, "rot": 0.0, "release": 0.0}
    for first in range(0, len(ds), recipe.batch_size):
        whole = order[first:first + recipe.batch_size]
        if len(whole) < group.size:  # a last batch too small to give each process a transition
            continue
        batch = _prepared(ds.batch(group.share(whole), image_size=policy.config.image_size), language, dev)
        with torch.autocast(dev.type, dtype=autocast or torch.bfloat16, enabled=autocast is not None):
            pred = model(batch)
        loss, terms = bc_loss({k: v.float() for k, v in pred.items()}, batch, policy.config.loss_weights)
        optimizer.zero_grad(set_to_none=True)
        mine = len(batch["pos"])
        # DDP averages the processes' gradients: weighted so, they are the gradient of the batch's mean
        scaler.scale(loss if group.size == 1 else loss * (mine * group.size / len(whole))).backward()
        scaler.step(optimizer)  # fp16: unscaled first, and skipped where a gradient overflowed
        scaler.update()
        schedule.step()
        share = mine / len(ds)
        values = [loss.item() * share] + [v.item() * share for v in terms.values()]
        if group.size > 1:  # the batch's terms, summed over the processes' shares
            values = group.sum(torch.tensor(values, dtype=torch.float64)).tolist()
        for k, v in zip(["loss", *terms], values):
            sums[k] += v
    return {"epoch": epoch, **{k: round(v, 6) for k, v in sums.items()}, "lr": schedule.get_last_lr()[0],
            "train_s": round(time.perf_counter() - started, 2)}


def data_task(ds, n_distractors: int | tuple[int, int] | None = None) -> Task:
    """What a dataset's episodes asked (its meta.json), with ``n_distractors`` in place of its count if given.

    Validation asks the same, so a run trained for crowded tables is selected on crowded tables. A
    count no episode of the data's split can be drawn with is a :class:`TaskError`, before any training.
    """
    task = Task.from_json(ds.meta)  # a meta of labkit 0.4 (the count alone) asks the defaults beside it
    if n_distractors is None:
        return task
    try:
        return dataclasses.replace(task, n_distractors=n_distractors)
    except TaskError as error:
        raise TaskError(f"validation rollouts: {error}") from None


def _validate(policy: Policy, episodes: int, task: Task, exclude: set[int], dev: torch.device) -> dict[str, Any]:
    """Success rate over ``episodes`` validation rollouts (seeds from VALIDATION_SEED, never a demo's)."""
    started = time.perf_counter()
    policy.cpu()
    result = evaluate(policy, episodes=episodes, seed=VALIDATION_SEED, task=task, exclude_seeds=exclude,
                      keep_rollouts=False)
    policy.to(dev)
    return {"success_rate": result["success_rate"], "eval_s": round(time.perf_counter() - started, 2)}


def _save_run(out_dir: Path, policy: Policy, optimizer, schedule, settings: dict[str, Any],
              history: list[dict[str, Any]], best: float | None, finished: bool, scaler=None) -> None:
    """``last.pt`` (weights, optimizer, schedule: a resumable state) and ``history.json``, both atomic.

    A finished run keeps no optimizer state: nothing resumes it, and Adam's two moments would
    triple last.pt (about 50 MB to 150 for `ours`).
    """
    state = {"epoch": history[-1]["epoch"], "history": history, "best": best, "settings": settings}
    if not finished:
        state.update(optimizer=optimizer.state_dict(), schedule=schedule.state_dict())
        if scaler is not None and scaler.is_enabled():  # fp16: the loss scale it had found
            state["scaler"] = scaler.state_dict()
    save_policy(policy, out_dir / "last.pt", extra=state)
    write_text(out_dir / "history.json",
               json.dumps({"settings": settings, "history": history, "best_success": best}, indent=1) + "\n")


def _resume(last: Path, settings: dict[str, Any], policy: Policy, optimizer, schedule, scaler=None):
    """Load the state of an interrupted run; refuse one trained with other settings."""
    try:
        payload = torch.load(last, map_location="cpu", weights_only=True)
    except Exception as error:  # a truncated or foreign file where a run's last.pt should be
        raise CheckpointError(f"{last} is not a readable labkit checkpoint ({error.__class__.__name__}); "
                              f"use another --out folder, or delete it to start over") from None
    extra = payload.get("extra", {}) if isinstance(payload, dict) else {}
    stored = json.loads(json.dumps(extra.get("settings") or {}))
    wanted = json.loads(json.dumps(settings))
    if stored != wanted:
        differs = sorted(k for k in set(wanted) | set(stored) if wanted.get(k) != stored.get(k))
        raise CheckpointError(f"{last} is a run with other settings ({', '.join(differs)} differ); "
                              f"use another --out folder, or delete it to start over")
    resumed = load_policy(last)
    policy.load_state_dict(resumed.state_dict())
    if "optimizer" in extra:  # a finished run has none, and nothing left to train
        optimizer.load_state_dict(extra["optimizer"])
        schedule.load_state_dict(extra["schedule"])
        if scaler is not None and scaler.is_enabled() and "scaler" in extra:
            scaler.load_state_dict(extra["scaler"])
    return int(extra["epoch"]), list(extra["history"]), extra["best"]


def resolve_schedule(recipe: str | Recipe = DEFAULT_RECIPE, epochs: int | None = None,
                     eval_every: int | None = None) -> tuple[Recipe, int, int]:
    """``(recipe, epochs, eval_every)`` as :func:`train` runs them: the recipe's own for what is not given.

    For callers that must know a run's schedule before training, e.g. to name its folder
    (:func:`labkit.course.cache.cached_train`).
    """
    recipe = get_recipe(recipe)
    epochs = positive_int(recipe.epochs if epochs is None else epochs, "epochs")
    eval_every = non_negative_int(recipe.eval_every if eval_every is None else eval_every, "eval_every (0: no rollouts)")
    return recipe, epochs, eval_every
