"""Stage 9: DAgger, the learner's own states labelled by an expert that reads the simulator.

Why a stage of its own: behavioural cloning (stages 4–6) trains only on the oracle's states. A
learned policy errs a little, drifts into states no demonstration shows (a grip just missed, the
tip beside the object) and has no data there: covariate shift. DAgger (Ross, Gordon and Bagnell,
2011) rolls the *learner* out, asks the expert what it would do in every state the learner
visits, adds those labels to the data and retrains. The pieces are the shared layers': the
state-reading expert (:mod:`labkit.expert`), the episode loop that records its labels
(:func:`labkit.rollouts.rollout` with an ``expert``), the dataset that aggregates them
(:meth:`labkit.dataset.DemoDataset.aggregate`) and training (:func:`labkit.training.train`).
This module holds the comparison, its settings and its results.

Episodes leave room to try again (:data:`DAGGER_ACTION_BUDGET` actions, where the oracle's script
has four): a policy that misses a grip can press again.

The experiment (:func:`compare`) is fair by construction: at each budget of expert labels, BC
trains on that many labels of demonstrations (four per episode), DAgger on fewer demonstrations
plus its relabelled learner states, exactly as many labels in all; every training run starts
from scratch with the same recipe and sees the same number of samples (:data:`TRAIN_SAMPLES`);
every policy, BC's included, is judged on the same held-out seeds with the same eight-action
budget, so BC may retry too. Everything resumes from its output folder, whose one ledger is
``state.json`` (written atomically): the demonstrations, each learner episode, each policy; a
folder made with other settings is refused.

Seeds (disjoint from every other range labkit uses: demonstrations hash (seed, attempt),
validation 1,000,000+, Table 2's test 2,000,000+, generalization 3,000,000+): learner episodes
of round r use :data:`ROLLOUT_SEED` + r · :data:`ROUND_SEED_STRIDE` + k, the held-out test
:data:`TEST_SEED` + k; both skip any seed of the demonstrations.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from labkit import __version__
from labkit.argcheck import SettingError, int_in_range, is_int, number_in_interval, positive_int, seed_int, shown
from labkit.atomic import UnreadableFileError, read_json, write_text
from labkit.checkpoints import load_policy
from labkit.dataset import DemoDataset, collect_demos
from labkit.demofolder import read_meta
from labkit.demos import max_workers
from labkit.devices import resolve_device
from labkit.env import PutInEnv
from labkit.evaluation import evaluate
# the expert's names are the stage's too: notebook 09 reads them as dagger.<name>
from labkit.expert import (EXPERT_STEP_NAMES, GRASP_ACTION, HOVER_BAND_M, PUT_DOWN, PUT_DOWN_CLEARANCE_M, MissedGrip,
                           expert_action, expert_step, expert_waypoint, hovering_near, label, moves_by_step,
                           off_plan_share, oracle_moves_by_step)
from labkit.failures import first_grasp_missed, recovery
from labkit.folderlock import LOCK_FILE, folder_lock, is_bookkeeping, remove_stale_temporaries
from labkit.oracle import ACTIONS_PER_EPISODE
from labkit.policy import get_config
from labkit.progress import note
from labkit.rollouts import MOVE_NOT_RECORDED, DemoFormatError, Rollout, rollout
from labkit.stats import success_interval
from labkit.tasks import DEFAULT_DISTRACTORS, Task
from labkit.training import Recipe, TrainResult, get_recipe, precision_name, train, trained_config

__all__ = ["CLI_SCALE", "DAGGER_ACTION_BUDGET", "DaggerSettingsError", "EXPERT_STEP_NAMES", "GRASP_ACTION",
           "HOVER_BAND_M", "MOVE_NOT_RECORDED", "MissedGrip", "NOTEBOOK_SCALE", "PUT_DOWN", "PUT_DOWN_CLEARANCE_M",
           "SCALES", "Settings", "check_run", "compare", "conclusion", "dagger_env", "dagger_loop",
           "default_results", "expert_action", "expert_step", "expert_waypoint", "first_grasp_missed",
           "format_results", "hovering_near", "learner_rollout", "load_results", "moves_by_step", "off_plan_share",
           "oracle_moves_by_step", "policy_folder", "recovery", "round_episodes"]

# --------------------------------------------------------------------------- constants

#: Actions a DAgger episode (a learner rollout, and every evaluation of :func:`compare`) may take: the
#: oracle's four and four more, room to press again after a missed grip. It is the env's own default
#: (:data:`labkit.env.DEFAULT_ACTION_BUDGET`), named here because the comparison depends on it.
DAGGER_ACTION_BUDGET = 8
#: Base seed of the learner episodes; round r's episode k uses ROLLOUT_SEED + r * ROUND_SEED_STRIDE + k.
ROLLOUT_SEED = 4_000_000
#: Seeds per round: the most learner episodes (and so expert labels) one round may use.
ROUND_SEED_STRIDE = 10_000
#: Most DAgger rounds (their seeds stay below TEST_SEED).
MAX_ROUNDS = (1_000_000 // ROUND_SEED_STRIDE) - 1
#: Base seed of the held-out test episodes every policy of the comparison is judged on.
TEST_SEED = 5_000_000
#: Most test episodes (their seeds stay in their own million).
MAX_EVAL_EPISODES = 1_000_000
#: Largest label budget (a hundred thousand demonstrations' worth).
MAX_BUDGET_LABELS = 400_000
#: Samples each training run sees, whatever its data's size: the notebook recipe's own run (300
#: demonstrations, 4 labels each, 7 epochs). A smaller dataset is repeated within each epoch (the
#: dataset's ``repeat``), so that a small budget is not also an under-trained one, and BC and DAgger
#: at one budget train for the same epochs on the same number of samples.
TRAIN_SAMPLES = 300 * ACTIONS_PER_EPISODE * 7
#: Version of ``state.json`` and of the results file.
STATE_FORMAT = 1
RESULTS_FORMAT = 1
STATE_FILE = "state.json"
EPISODE_NAME = "episode_{:06d}.npz"


class DaggerSettingsError(ValueError):
    """A DAgger output folder made with other settings (or not made by :func:`compare` at all)."""


# --------------------------------------------------------------------------- a learner episode


def learner_rollout(env: PutInEnv, policy, seed: int, beta: float = 0.0, beta_seed: Any = None,
                    options: dict[str, Any] | None = None) -> Rollout:
    """One episode of ``policy`` (anything with ``act(history, instruction)``), every visited state labelled
    by the expert (:func:`labkit.expert.label`) and, with probability ``beta`` per step, acted by it:
    :func:`labkit.rollouts.rollout` with the expert. Make the env with :func:`dagger_env` to leave room to recover."""
    return rollout(env, policy.act, seed_int(seed), options, expert=label, beta=beta, beta_seed=beta_seed)


def dagger_env(task: Task, image_size: tuple[int, int]) -> PutInEnv:
    """The env of learner rollouts and of the comparison's evaluations: ``task``, :data:`DAGGER_ACTION_BUDGET` actions."""
    return PutInEnv(task=task, image_size=tuple(image_size), action_budget=DAGGER_ACTION_BUDGET)


# --------------------------------------------------------------------------- the comparison's settings


@dataclass(frozen=True)
class Settings:
    """The settings of a BC-versus-DAgger comparison; checked when made (a :class:`SettingError` says what is valid).

    ``name``: how the command line calls them (``--scale``). ``budgets``: expert labels per
    comparison, each a multiple of four (BC: ``budget / 4`` demonstrations). ``rounds``: DAgger's
    rounds after its round 0 (BC on ``demo_share`` of the budget's labels, in demonstrations); the
    rest of the labels are split evenly between the rounds, each round rolling its policy out on
    fresh seeds until its quota of labelled states is filled. ``beta``: p of Ross et al.'s mixture,
    the expert acting with probability ``beta ** round`` per step (0: the learner alone from round
    1). ``eval_episodes``: held-out test episodes per policy. ``train_samples``: samples per
    training run (:data:`TRAIN_SAMPLES`). ``config``, ``recipe``: the policy and how it trains (the
    recipe's epochs, image sizes, optimizer). ``seed``: the demonstrations' collection seed and
    every training's torch seed. ``distractors``: per scene.
    """

    name: str
    budgets: tuple[int, ...]
    rounds: int
    demo_share: float = 0.5
    beta: float = 0.0
    eval_episodes: int = 100
    train_samples: int = TRAIN_SAMPLES
    config: str = "ours"
    recipe: str | Recipe = "notebook"
    seed: int = 0
    distractors: int = DEFAULT_DISTRACTORS

    def __post_init__(self) -> None:
        if isinstance(self.budgets, (str, bytes)) or not isinstance(self.budgets, Sequence) or not self.budgets:
            raise SettingError(f"budgets must be a non-empty sequence of label counts, got {shown(self.budgets)}")
        object.__setattr__(self, "budgets", tuple(self.budgets))  # frozen: a list given is kept as a tuple
        if len(set(self.budgets)) != len(self.budgets):
            raise SettingError(f"budgets must be different label counts, got {shown(self.budgets)}")
        int_in_range(self.rounds, "rounds", 1, MAX_ROUNDS)
        number_in_interval(self.demo_share, "demo_share (the budget's share of demonstration labels)", open_low=True,
                           open_high=True)
        number_in_interval(self.beta, "beta (the chance per step that the expert acts, in round 1)")
        int_in_range(self.eval_episodes, "eval_episodes", 1, MAX_EVAL_EPISODES)
        positive_int(self.train_samples, "train_samples (samples per training run)")
        seed_int(self.seed)
        get_config(self.config)  # a ValueError naming the valid ones
        get_recipe(self.recipe)
        Task(n_distractors=self.distractors)  # a TaskError saying what is valid
        for budget in self.budgets:
            self.plan(budget)

    def plan(self, budget: int) -> tuple[int, list[int]]:
        """DAgger's part of ``budget`` labels: (demonstrations of round 0, each later round's label quota)."""
        if not is_int(budget) or not ACTIONS_PER_EPISODE <= budget <= MAX_BUDGET_LABELS or budget % ACTIONS_PER_EPISODE:
            raise SettingError(f"each budget must be a multiple of {ACTIONS_PER_EPISODE} (labels per demonstration) "
                               f"from {ACTIONS_PER_EPISODE} to {MAX_BUDGET_LABELS}, got {shown(budget)}")
        demos = max(1, round(budget // ACTIONS_PER_EPISODE * self.demo_share))
        rest = budget - ACTIONS_PER_EPISODE * demos
        if rest < self.rounds:
            least = ACTIONS_PER_EPISODE * (demos + 1) + self.rounds
            raise SettingError(f"budget {budget} leaves {rest} label(s) for {self.rounds} DAgger round(s) after "
                               f"{demos} demonstration(s) (demo_share {self.demo_share:g}); valid: at least one "
                               f"label per round, e.g. a budget of {least + (-least) % ACTIONS_PER_EPISODE} or more, "
                               f"fewer rounds, or a smaller demo_share")
        base, extra = divmod(rest, self.rounds)
        quotas = [base + (1 if r < extra else 0) for r in range(self.rounds)]
        if quotas[0] > ROUND_SEED_STRIDE:
            raise SettingError(f"budget {budget} asks {quotas[0]} labels of one round; valid: at most "
                               f"{ROUND_SEED_STRIDE} per round (more rounds, or a smaller budget)")
        return demos, quotas

    @property
    def task(self) -> Task:
        """What every episode asks."""
        return Task(n_distractors=self.distractors)

    def identity(self, device: str | torch.device | None = "auto") -> dict[str, Any]:
        """Everything that decides the results but the budgets (each budget's runs are their own): a
        folder continues only with the same. ``device`` matters through its precision only."""
        recipe = get_recipe(self.recipe)
        settings = {
            "format": STATE_FORMAT, "rounds": self.rounds, "demo_share": self.demo_share, "beta": self.beta,
            "eval_episodes": self.eval_episodes, "train_samples": self.train_samples,
            "config": dataclasses.asdict(trained_config(self.config, recipe, recipe.observation_size)),
            "recipe": dataclasses.asdict(recipe),
            "seed": self.seed, "task": self.task.to_json(), "action_budget": DAGGER_ACTION_BUDGET,
            "rollout_seed": ROLLOUT_SEED, "round_seed_stride": ROUND_SEED_STRIDE, "test_seed": TEST_SEED,
            "expert": {"put_down_clearance_m": PUT_DOWN_CLEARANCE_M, "hover_band_m": list(HOVER_BAND_M)},
            "precision": precision_name(recipe, resolve_device(device)),
        }
        return json.loads(json.dumps(settings))


#: The command line's default: three budgets, three rounds, 100 test episodes per policy (tens of minutes on 2 cores).
CLI_SCALE = Settings("cli", budgets=(80, 160, 320), rounds=3, eval_episodes=100)
#: Notebook 09's: one budget, two rounds, a third of the samples per training and 20 test episodes, as
#: notebooks 04-06 judge theirs (minutes on 2 cores).
NOTEBOOK_SCALE = Settings("notebook", budgets=(160,), rounds=2, eval_episodes=20, train_samples=TRAIN_SAMPLES // 3)
SCALES = {scale.name: scale for scale in (CLI_SCALE, NOTEBOOK_SCALE)}


def default_results(scale: str) -> Path:
    """``data/results/dagger.json`` for the command line's scale, ``dagger_<scale>.json`` for another."""
    return Path("data/results") / ("dagger.json" if scale == CLI_SCALE.name else f"dagger_{scale}.json")


# --------------------------------------------------------------------------- the comparison


@dataclass
class _Context:
    """What every step of one comparison shares."""

    out: Path
    scale: Settings
    device: str | torch.device | None
    demos: DemoDataset
    exclude: set[int]  # the demonstrations' seeds: no learner or test episode uses one
    state: dict[str, Any]
    trainings: int | None = None  # new policies this call may still train (None: all it needs)
    rolled: dict[tuple[int, int], list[Rollout]] = field(default_factory=dict)  # (budget, round): its episodes
    frames: int = field(init=False)

    def __post_init__(self) -> None:
        self.frames = get_config(self.scale.config).frames

    def may_train(self) -> None:
        """Count one new policy; :class:`_Paused` when this call has trained all it was allowed to."""
        if self.trainings is not None:
            if self.trainings <= 0:
                raise _Paused
            self.trainings -= 1

    def save(self) -> None:
        write_text(self.out / STATE_FILE, json.dumps(self.state, indent=1) + "\n")


class _Paused(BaseException):
    """A call of :func:`compare` with ``trainings=k`` has trained its k policies and there are more to train.

    A BaseException, so that it passes through a student's loop (an ``except Exception`` there
    would otherwise swallow it); :func:`compare` catches it and returns None.
    """


class _Saved:
    """A policy this run trained earlier, read from its checkpoint the first time it acts (a finished run reads none)."""

    def __init__(self, folder: Path) -> None:
        self.folder, self._policy = folder, None

    def act(self, history: Sequence[Any], instruction: str) -> dict[str, Any]:
        if self._policy is None:
            self._policy = load_policy(self.folder / "last.pt")
        return self._policy.act(history, instruction)

    def __repr__(self) -> str:
        return f"<the policy saved in {self.folder}>"


def _open_state(out: Path, identity: dict[str, Any], locked: bool = False) -> dict[str, Any] | None:
    """The folder's state if it continues these settings; None for a new or empty folder (but for its lock file
    and temporaries); else an error. Not ``locked`` (the lock not held here), a folder with a lock file but no
    state yet may be one another run is starting: it is judged once the lock is held."""
    path = out / STATE_FILE
    fix = "use the settings it was made with to continue it, or another --out folder for these"
    if path.exists():
        state = read_json(path, "DAgger state file", "delete the folder to start over")
        if not isinstance(state, dict) or not isinstance(state.get("settings"), dict):
            raise UnreadableFileError(f"{path} is not a labkit DAgger state file: delete the folder to start over")
        stored = state["settings"]
        differs = sorted(k for k in set(stored) | set(identity) if stored.get(k) != identity.get(k))
        if differs:
            raise DaggerSettingsError(f"{out} was made with other settings ({', '.join(differs)} differ); {fix}")
        return state
    if not locked and (out / LOCK_FILE).exists():
        return None
    if out.exists() and (not out.is_dir() or any(not is_bookkeeping(entry) for entry in out.iterdir())):
        raise FileExistsError(f"{out} is {'a file' if not out.is_dir() else 'not empty'} and has no {STATE_FILE}: "
                              "not a DAgger folder; give an empty or new folder")
    return None


def _demos(out: Path, scale: Settings, n: int, workers: int) -> tuple[DemoDataset, float]:
    """The folder's demonstrations (collected up to ``n``, or more if it holds more) and the seconds spent collecting."""
    folder = out / "demos"
    recipe = get_recipe(scale.recipe)
    if (folder / "meta.json").exists():
        n = max(n, int(read_meta(folder)["n"]))  # n may grow, never shrink
    data = collect_demos(folder, n, seed=scale.seed, workers=workers, task=scale.task,
                         image_size=recipe.observation_size)
    # a call that found every demonstration on disk collected nothing: it adds no seconds (and so a run
    # that reads a finished folder, or refuses a wrong loop, leaves state.json as it was)
    seconds = float(data.summary.seconds) if data.summary.new_attempts else 0.0
    return data.with_frames(get_config(scale.config).frames), seconds


def _repeat(scale: Settings, labels: int) -> int:
    """Passes over ``labels`` transitions per epoch so that a run sees about ``train_samples`` samples."""
    return max(1, math.ceil(scale.train_samples / (get_recipe(scale.recipe).epochs * labels)))


def _train(ctx: _Context, data: DemoDataset, folder: Path) -> TrainResult:
    """From scratch, with the recipe's epochs, no validation rollouts; resumes in ``folder``."""
    recipe = get_recipe(ctx.scale.recipe)
    return train(ctx.scale.config, data, epochs=recipe.epochs, eval_every=0, seed=ctx.scale.seed, out=folder,
                 recipe=recipe, device=ctx.device)


def _test(ctx: _Context, policy) -> dict[str, Any]:
    """Success (with its interval) and recovery on the held-out test seeds, with the larger action budget."""
    started = time.perf_counter()
    env = dagger_env(ctx.scale.task, tuple(policy.config.observation_size))
    try:
        result = evaluate(policy, episodes=ctx.scale.eval_episodes, seed=TEST_SEED, exclude_seeds=ctx.exclude, env=env)
    finally:
        env.close()
    rollouts = result["rollouts"]
    return {"success_rate": result["success_rate"], "successes": result["successes"], "episodes": result["episodes"],
            "interval": list(success_interval(result["successes"], result["episodes"])),
            "recovery": recovery(rollouts), "actions_mean": round(float(np.mean([len(r.actions) for r in rollouts])), 3),
            "test_seeds": [result["seeds"][0], result["seeds"][-1]], "eval_s": round(time.perf_counter() - started, 2)}


def _bc_folder(out: Path, n: int) -> Path:
    return out / "bc" / f"demos_{n:05d}"


def _round_folder(out: Path, budget: int, r: int) -> Path:
    return Path(out) / "dagger" / f"budget_{budget:05d}" / f"round_{r:02d}"


def policy_folder(out: str | Path, scale: Settings, budget: int, method: str = "dagger",
                  round_number: int | None = None) -> Path:
    """The checkpoint folder (``last.pt`` in it) of one policy of a comparison in ``out``.

    ``method`` "bc": BC at ``budget`` labels; "dagger": DAgger's policy of ``round_number`` (0: its BC
    start; None: its last round).
    """
    n0, quotas = scale.plan(budget)
    if method == "bc":
        return _bc_folder(Path(out), budget // ACTIONS_PER_EPISODE)
    if method != "dagger":
        raise SettingError(f"method must be 'bc' or 'dagger', got {shown(method)}")
    r = len(quotas) if round_number is None else int_in_range(round_number, "round", 0, len(quotas))
    return _bc_folder(Path(out), n0) if r == 0 else _round_folder(out, budget, r) / "train"


def round_episodes(out: str | Path, budget: int, round_number: int) -> list[Rollout]:
    """The learner episodes DAgger's round ``round_number`` (1, 2, …) rolled out and labelled at ``budget``
    labels, in order, as the run's ledger (``state.json``) lists them."""
    r = int_in_range(round_number, "round", 1, MAX_ROUNDS)
    folder = _round_folder(out, budget, r) / "episodes"
    state = read_json(Path(out) / STATE_FILE, "DAgger state file", "run the comparison (labkit.dagger.compare) first") \
        if (Path(out) / STATE_FILE).exists() else {}
    listed = state.get("dagger", {}).get(str(budget), {}).get("episodes", {}).get(str(r))
    if listed is None:  # a folder of labkit 0.7, before the ledger listed its episodes: the files are the list
        files = sorted(folder.glob("episode_*.npz"))
    else:
        files = [folder / EPISODE_NAME.format(k) for k in range(len(listed))]
    if not files:
        raise FileNotFoundError(f"{folder}: no learner episodes; run the comparison (labkit.dagger.compare) first")
    return [Rollout.load(f) for f in files]


def _bc(ctx: _Context, n: int) -> tuple[dict[str, Any], Any]:
    """BC on the first ``n`` demonstrations, trained and judged once (DAgger's round 0 is one of these): its
    results and the policy."""
    key = str(n)
    if key in ctx.state["bc"]:
        return ctx.state["bc"][key], _Saved(_bc_folder(ctx.out, n))
    ctx.may_train()
    labels = ACTIONS_PER_EPISODE * n
    data = ctx.demos.aggregate(n, frames=ctx.frames, repeat=_repeat(ctx.scale, labels), tag={"bc": n})
    note(f"dagger: BC on {n} demonstrations ({labels} labels)")
    trained = _train(ctx, data, _bc_folder(ctx.out, n))
    entry = {"demos": n, "labels": labels, "repeat": data.repeat, "train_s": round(sum(h.get("train_s", 0.0) for h in trained.history), 2), **_test(ctx, trained.policy)}
    note(f"dagger: BC on {n} demonstrations: {entry['successes']}/{entry['episodes']} held-out successes")
    ctx.state["bc"][key] = entry
    ctx.save()
    return entry, _as_loaded(trained.policy)


def _roll_out_round(ctx: _Context, budget: int, r: int, quota: int, policy) -> list[Rollout]:
    """Round ``r``'s learner episodes of ``policy`` until ``quota`` labels: an episode the ledger lists is read
    back from its file; the rest are rolled out, saved, and listed (seed, labels counted, seconds) in
    ``state.json`` one by one, so that a killed run goes on from the first episode it had not listed."""
    folder = _round_folder(ctx.out, budget, r) / "episodes"
    folder.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(folder)  # of a killed run (compare holds the lock of the folder above it)
    listed = ctx.state["dagger"][str(budget)].setdefault("episodes", {}).setdefault(str(r), [])
    episodes: list[Rollout] = []
    got, env = 0, None
    try:
        for k, seed in enumerate((s for s in itertools.count(ROLLOUT_SEED + r * ROUND_SEED_STRIDE) if s not in ctx.exclude)):
            if got >= quota:
                break
            path = folder / EPISODE_NAME.format(k)
            if k < len(listed):
                episode = Rollout.load(path)
                if episode.seed != seed or episode.labelled != listed[k]["labels"]:
                    raise DemoFormatError(f"{path} is not episode {k} of round {r} of this run (seed {seed}, "
                                          f"{listed[k]['labels']} labels); delete the run's folder to start over")
            else:
                started = time.perf_counter()
                env = env or dagger_env(ctx.scale.task, ctx.demos.image_size)
                episode = learner_rollout(env, policy, seed, beta=ctx.scale.beta ** r,
                                          beta_seed=[ctx.scale.seed, budget, r, k])
                episode = episode.first_labels(min(episode.labelled, quota - got))
                episode.save(path)
                listed.append({"seed": seed, "labels": episode.labelled,
                               "seconds": round(time.perf_counter() - started, 3)})
                ctx.save()
            got += episode.labelled
            episodes.append(episode)
    finally:
        if env is not None:
            env.close()
    ctx.rolled[(budget, r)] = episodes
    return episodes


def _retrain(ctx: _Context, budget: int, r: int, learner: list[Rollout]) -> Any:
    """Round ``r``'s policy, trained on the demonstrations of round 0 and the ``learner`` episodes (once:
    a round the ledger has is read back), judged on the test seeds, its row added to the ledger."""
    n0, quotas = ctx.scale.plan(budget)
    run = ctx.state["dagger"][str(budget)]
    folder = _round_folder(ctx.out, budget, r) / "train"
    if r <= len(run["rounds"]):
        return _Saved(folder)
    if r != len(run["rounds"]) + 1:
        raise SettingError(f"DAgger's rounds retrain in order: round {len(run['rounds']) + 1} is next, not {shown(r)}")
    ctx.may_train()
    labels = ACTIONS_PER_EPISODE * n0 + sum(episode.labelled for episode in learner)
    data = ctx.demos.aggregate(n0, learner, frames=ctx.frames, repeat=_repeat(ctx.scale, labels),
                               tag={"dagger_budget": budget, "round": r})
    if (budget, r) not in ctx.rolled:
        raise SettingError(f"DAgger's round {r} retrains after its rollouts: roll_out(policy, {r}) first")
    new = ctx.rolled[(budget, r)]
    note(f"dagger: budget {budget}, round {r}: {quotas[r - 1]} new labels from {len(new)} learner "
         f"episodes, training on {labels}")
    trained = _train(ctx, data, folder)
    listed = run["episodes"][str(r)]
    entry = {"round": r, "demos": n0, "learner_episodes": len(new), "new_labels": quotas[r - 1],
             "labels": labels, "beta": ctx.scale.beta ** r,
             "expert_share": round(float(np.mean([a for episode in new for a in episode.expert_acted])), 4),
             "learner_success_rate": round(float(np.mean([episode.success for episode in new])), 4),
             "learner_missed_grasp": sum(first_grasp_missed(episode) for episode in new), "repeat": data.repeat,
             "rollout_s": round(sum(e["seconds"] for e in listed), 2), "train_s": round(sum(h.get("train_s", 0.0) for h in trained.history), 2),
             **_test(ctx, trained.policy)}
    note(f"dagger: budget {budget}, round {r}: {entry['successes']}/{entry['episodes']} held-out successes")
    run["rounds"].append(entry)
    ctx.save()
    return _as_loaded(trained.policy)


def _as_loaded(policy):
    """A just-trained policy in the memory layout a checkpoint loads into: training keeps channels-last
    tensors, whose convolutions round differently, and a round's rollouts must not depend on whether
    its policy was trained in this call or read back (:class:`_Saved`)."""
    return policy.to(memory_format=torch.contiguous_format)


def dagger_loop(policy: Any, rounds: int, roll_out: Callable[[Any, int], list[Any]],
                retrain: Callable[[list[Any], int], Any]) -> list[Any]:
    """The DAgger loop (Ross, Gordon and Bagnell, 2011, Algorithm 3.1): the policies of rounds 0 to ``rounds``.

    ``policy``: round 0's (behavioural cloning on the demonstrations). Round r = 1 … ``rounds``
    rolls out the *latest* policy, ``roll_out(policy, r)`` (its visited states, each labelled by the
    expert), adds them to everything the earlier rounds gathered, and trains round r's policy on the
    whole aggregate, ``retrain(episodes, r)`` (the demonstrations are the retrain's own).
    """
    rounds = int_in_range(rounds, "rounds", 0, MAX_ROUNDS)
    policies, aggregate = [policy], []
    for r in range(1, rounds + 1):
        aggregate = aggregate + list(roll_out(policies[-1], r))
        policies.append(retrain(aggregate, r))
    return policies


def _dagger(ctx: _Context, budget: int, loop: Callable[..., list[Any]] = dagger_loop) -> list[dict[str, Any]]:
    """DAgger at ``budget`` labels: round 0 (BC), then ``loop`` (:func:`dagger_loop`) rolling out, relabelling,
    aggregating and retraining, each round's policy judged: the rows of rounds 0 to the last.

    ``loop`` is trusted to follow DAgger's rules; a student's loop is checked by
    :func:`labkit.course.checks.dagger.guarded_loop` first (notebook 09's cache does so).
    """
    n0, quotas = ctx.scale.plan(budget)
    run = ctx.state["dagger"].setdefault(str(budget), {"rounds": []})
    first, start = _bc(ctx, n0)
    rounds = [{"round": 0, "demos": n0, "learner_episodes": 0, "new_labels": first["labels"], "labels": first["labels"],
               "rollout_s": 0.0, **{k: v for k, v in first.items() if k not in ("demos", "labels")}}]
    policies = loop(start, len(quotas), lambda policy, r: _roll_out_round(ctx, budget, r, quotas[r - 1], policy),
                    lambda learner, r: _retrain(ctx, budget, r, list(learner)))
    if len(run["rounds"]) < len(quotas) or not isinstance(policies, (list, tuple)) or len(policies) != len(quotas) + 1:
        raise SettingError(f"DAgger's loop must retrain rounds 1 to {len(quotas)} once each and return the policies "
                           f"of rounds 0 to {len(quotas)}, oldest first; it retrained {len(run['rounds'])} and returned "
                           f"{shown(policies)}")
    return rounds + run["rounds"][:len(quotas)]


def _result_row(entry: dict[str, Any], **extra: Any) -> dict[str, Any]:
    """A method's part of a results row: its outcome on the test seeds, from its (last) round's entry, and ``extra``."""
    keys = ("demos", "labels", "success_rate", "successes", "episodes", "interval", "recovery", "actions_mean",
            "test_seeds")
    return {**{k: entry[k] for k in keys}, **extra}



def check_run(out: str | Path, scale: Settings, *, workers: int = 1,
              device: str | torch.device | None = "auto") -> tuple[dict[str, Any], dict[str, Any] | None]:
    """What :func:`compare` checks before any work, writing nothing: ``(settings, the folder's state or None)``.

    A refusal says what is valid: a ``scale`` that is no :class:`Settings`, ``workers`` beyond this
    machine's limit, a device it lacks, a folder of other settings (:class:`DaggerSettingsError`) or
    not a DAgger folder (:class:`FileExistsError`; one with a lock file and no state yet passes here).
    """
    if not isinstance(scale, Settings):
        raise TypeError(f"scale must be a labkit.dagger.Settings (e.g. CLI_SCALE, NOTEBOOK_SCALE), got {type(scale).__name__}")
    int_in_range(workers, "workers", 1, max_workers())
    identity = scale.identity(device)
    return identity, _open_state(Path(out), identity)


def compare(out: str | Path, scale: Settings = CLI_SCALE, *, results: str | Path | None = None, workers: int = 1,
            device: str | torch.device | None = "auto", loop: Callable[..., list[Any]] = dagger_loop,
            trainings: int | None = None) -> dict[str, Any] | None:
    """BC against DAgger at each of ``scale.budgets`` expert labels; the results (written to ``results`` if given).

    For each budget B: BC trains on B / 4 demonstrations; DAgger on ``scale.plan(B)``'s
    demonstrations (round 0), then in each round rolls the latest policy out on fresh seeds, labels
    every visited state up to the round's quota, aggregates with all the earlier data and retrains
    from scratch: both end with exactly B expert labels. Every policy, BC's included, is judged on
    the same :data:`TEST_SEED` episodes with :data:`DAGGER_ACTION_BUDGET` actions: its success rate
    with a Wilson 95 % interval, its :func:`recovery` and its seconds. ``out``: the run's folder; the
    same call on it continues where it stopped (one process at a time: a second waits, saying so,
    then reads what the first made), and other settings but the budgets are refused
    (:class:`DaggerSettingsError`). ``workers``: the demonstrations' collection processes.
    ``loop``: what runs the rounds, :func:`dagger_loop` or an answer to notebook 09's exercise
    (trusted: :func:`labkit.course.checks.dagger.guarded_loop` checks a student's first).
    ``trainings``: train at most this many new policies in this call; a call that stops with more
    left to train returns None, and the next call goes on (notebook 09 trains one a cell).
    """
    check_run(out, scale, workers=workers, device=device)  # a refusal writes nothing, not even the lock file
    if trainings is not None:
        trainings = int_in_range(trainings, "trainings", 0, 10**6)
    with folder_lock(out, "DAgger run"):  # another compare on it: this one waits, then reads what that one made
        try:
            return _compare(Path(out), scale, results, workers, device, loop, trainings)
        except _Paused:
            note(f"dagger: trained {trainings} new polic{'y' if trainings == 1 else 'ies'}; run again to go on")
            return None


def _compare(out: Path, scale: Settings, results: str | Path | None, workers: int, device: str | torch.device | None,
             loop: Callable[..., list[Any]], trainings: int | None = None) -> dict[str, Any]:
    """:func:`compare`'s work, its folder's lock held (so its state is read again: a run may have written it meanwhile)."""
    identity = scale.identity(device)
    state = _open_state(out, identity, locked=True)
    fresh = state is None
    state = state or {"format": STATE_FORMAT, "settings": identity, "bc": {}, "dagger": {},
                                           "demos_s": 0.0}
    started = time.perf_counter()
    out.mkdir(parents=True, exist_ok=True)
    if fresh:  # first of all: a run killed while it collects its demonstrations leaves a folder the next run resumes
        write_text(out / STATE_FILE, json.dumps(state, indent=1) + "\n")
    demos, demos_s = _demos(out, scale, max(scale.budgets) // ACTIONS_PER_EPISODE, workers)
    state["demos_s"] = round(state.get("demos_s", 0.0) + demos_s, 2)
    ctx = _Context(out, scale, device, demos, {int(s) for s in demos.seeds}, state, trainings)
    ctx.save()
    table = []
    for budget in sorted(scale.budgets):
        bc, _ = _bc(ctx, budget // ACTIONS_PER_EPISODE)
        rounds = _dagger(ctx, budget, loop)
        final = rounds[-1]
        seconds = round(sum(r["rollout_s"] + r["train_s"] for r in rounds), 2)
        table.append({
            "labels": budget,
            "bc": _result_row(bc, train_s=bc["train_s"], eval_s=bc["eval_s"]),
            "dagger": _result_row(final, learner_episodes=sum(r["learner_episodes"] for r in rounds), rounds=rounds,
                              seconds=seconds),
            "difference": round(final["success_rate"] - bc["success_rate"], 4),
            "intervals_clear": final["interval"][0] > bc["interval"][1],
        })
    out_table = {
        "format": RESULTS_FORMAT, "what": "DAgger against behavioural cloning at equal expert labels",
        "scale": scale.name, "settings": {**identity, "budgets": sorted(scale.budgets)},
        "action_budget": DAGGER_ACTION_BUDGET, "eval_episodes": scale.eval_episodes, "test_seed": TEST_SEED,
        "rollout_seed": ROLLOUT_SEED, "demos_s": state["demos_s"], "wall_s": round(time.perf_counter() - started, 1),
        "device": str(resolve_device(device)), "labkit_version": __version__, "budgets": table,
    }
    if results is not None:
        write_text(results, json.dumps(out_table, indent=1) + "\n")
    return out_table


# --------------------------------------------------------------------------- reading and showing results


def load_results(path: str | Path) -> dict[str, Any]:
    """A results file written by :func:`compare`; a clear error when it is missing or foreign."""
    fix = "run `python -m labkit dagger --out runs/dagger` to make it"
    table = read_json(path, "DAgger results file", fix)
    if not isinstance(table, dict) or table.get("format") != RESULTS_FORMAT or not isinstance(table.get("budgets"), list):
        raise UnreadableFileError(f"{path} is not a labkit DAgger results file (format {RESULTS_FORMAT}): {fix}")
    return table


def _what_the_rounds_did(rounds: list[dict[str, Any]]) -> str:
    """Whether the learner's labels moved DAgger from its round 0, which had demonstrations only."""
    first, last = rounds[0], rounds[-1]
    before, after = f"{first['successes']}/{first['episodes']}", f"{last['successes']}/{last['episodes']}"
    if len(rounds) == 1:
        return f"DAgger had no round after round 0 (demonstrations only, {before}): no learner label was used."
    if last["successes"] > first["successes"]:
        return f"The learner's labels took DAgger from {before} at round 0 (demonstrations only) to {after}."
    if last["successes"] == first["successes"]:
        return (f"The learner's labels left DAgger where its round 0 (demonstrations only) was, {before}: "
                "whatever separates it from BC comes from its demonstrations, not from them.")
    return (f"DAgger's last round did worse than its round 0 (demonstrations only): {before} -> {after}; "
            "here the learner's labels cost it successes.")


def _rate(entry: dict[str, Any]) -> str:
    low, high = entry["interval"]
    return f"{entry['success_rate']:.0%} ({entry['successes']}/{entry['episodes']}; {low:.0%}–{high:.0%})"


def _recovered(entry: dict[str, Any]) -> str:
    rec = entry["recovery"]
    return "—" if rec["rate"] is None else f"{rec['rate']:.0%} ({rec['recovered']}/{rec['missed']})"


def format_results(results: dict[str, Any]) -> str:
    """The comparison as Markdown: per budget, BC and DAgger side by side, then DAgger's rounds."""
    lines = ["| labels | BC: demos | BC: success (95 %) | BC: recovery | DAgger: demos + learner states | "
             "DAgger: success (95 %) | DAgger: recovery | difference |", "|---|---|---|---|---|---|---|---|"]
    for row in results["budgets"]:
        bc, dg = row["bc"], row["dagger"]
        lines.append(f"| {row['labels']} | {bc['demos']} | {_rate(bc)} | {_recovered(bc)} | {dg['demos']} + "
                     f"{dg['labels'] - ACTIONS_PER_EPISODE * dg['demos']} | {_rate(dg)} | {_recovered(dg)} | "
                     f"{row['difference']:+.0%} |")
    lines += ["", "| labels | round | labels used | success (95 %) | recovery | seconds |", "|---|---|---|---|---|---|"]
    for row in results["budgets"]:
        for r in row["dagger"]["rounds"]:
            lines.append(f"| {row['labels']} | {r['round']} | {r['labels']} | {_rate(r)} | {_recovered(r)} | "
                         f"{r['rollout_s'] + r['train_s']:.0f} |")
    return "\n".join(lines)


def conclusion(results: dict[str, Any], off_plan: float | None = None) -> str:
    """What a comparison's numbers say, budget by budget, in sentences: who won, by how much, whether
    the 95 % intervals are clear of each other, each of DAgger's rounds, the recoveries, and, where
    DAgger did not win, what it spent its labels on. ``off_plan``: :func:`off_plan_share` of its
    first round's states, if known. Notebook 09's closing cell prints it, so that the verdict is
    the student's own numbers, whichever way they fall."""
    lines = []
    for row in results["budgets"]:
        bc, dg = row["bc"], row["dagger"]
        points = round(100 * (dg["success_rate"] - bc["success_rate"]))
        if dg["interval"][0] > bc["interval"][1]:
            verdict = f"DAgger beat BC by {points} points, and the two intervals are clear of each other"
        elif bc["interval"][0] > dg["interval"][1]:
            verdict = f"BC beat DAgger by {-points} points, and the two intervals are clear of each other"
        elif points == 0:
            verdict = "they tied"
        else:
            verdict = (f"{'DAgger' if points > 0 else 'BC'} is ahead by {abs(points)} points, but the intervals overlap: "
                       f"{bc['episodes']} test episodes cannot tell the two apart")
        lines.append(f"At {row['labels']} labels: BC {_rate(bc)}, DAgger {_rate(dg)}. {verdict}.")
        lines.append("  DAgger's rounds: " + " -> ".join(f"round {r['round']} {r['successes']}/{r['episodes']}"
                                                         for r in dg["rounds"]) + ".")
        lines.append("  " + _what_the_rounds_did(dg["rounds"]))
        lines.append(f"  Recoveries after a missed first grip: BC {_recovered(bc)}, DAgger {_recovered(dg)}.")
        if points <= 0:
            learner_labels = dg["labels"] - ACTIONS_PER_EPISODE * dg["demos"]
            where = "" if off_plan is None else f", {off_plan:.0%} of its first round's off the demonstrations' plan"
            lines.append(f"  DAgger spent {learner_labels} of its labels on the learner's own states{where}; BC spent "
                         f"them on {bc['demos'] - dg['demos']} more demonstrations, every state on the plan.")
    return "\n".join(lines)


def __getattr__(name: str) -> Any:
    """``Scale``, the settings' name until labkit 0.8: a deprecated alias of :class:`Settings` for one minor release."""
    if name == "Scale":
        warnings.warn("labkit.dagger.Scale is deprecated and will be removed in labkit 0.9: use labkit.dagger.Settings",
                      DeprecationWarning, stacklevel=2)
        return Settings
    raise AttributeError(f"module 'labkit.dagger' has no attribute {name!r}")
