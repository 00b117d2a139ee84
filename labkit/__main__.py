"""``python -m labkit <command>``: the course's long runs, outside a notebook.

Commands:

* ``rollout``: one oracle episode, headless, end to end (a film strip with ``--save``);
* ``collect``: Algorithm 1 into a folder, resumable, sharded with ``--shard``/``--merge``;
* ``train``: behavioural cloning of a configuration on collected demonstrations (resumes);
* ``evaluate``: a checkpoint's success rate on seeded episodes (distractors, look-alikes, wordings);
* ``experiment``: ``table2`` (the paper's Table 2) or ``generalization`` (notebook 08's table);
* ``challenge``: a submitted checkpoint graded on an instructor's held-out suite (Gradescope's results JSON);
* ``dagger``: DAgger against behavioural cloning at equal expert labels (resumable);
* ``gradescope``: a Gradescope autograder zip for instructor notebooks (and, optionally, a challenge suite);
* ``bench``: speed figures (env, demos, train);
* ``notebooks``: the student copies from solutions/, optionally executed.

Each command's options: ``--help``.

Each command is a row of :data:`COMMANDS`: the function that builds its parser and the one that
runs what the parser read. ``notebooks``, ``challenge`` and ``gradescope`` read their own
arguments, in their module's ``main(argv)``.

Imports inside functions: torch (and the labkit modules that need it), matplotlib and nbformat
are imported by the commands that use them, so ``rollout``, ``collect`` and the usage line start
without them.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import re
import sys
from pathlib import Path
from typing import Callable

from labkit.argcheck import (MAX_SEED, Parser, SettingError, check_paths, cli_int, existing_file, existing_folder,
                             output_file, output_folder, refuse)
# torch-free modules every command may use (importing labkit already loads the simulator)
from labkit.atomic import atomic_write, write_text
from labkit.bench import bench_demos, bench_env, bench_train, print_env_bench, print_train_bench
from labkit.catalog import InstructionError
from labkit.demos import SettingsMismatchError, check_shard, collect
from labkit.env import DEFAULT_IMAGE_SIZE_PX, IMAGE_SIDE_RANGE_PX, PutInEnv
from labkit.evaluation import as_json, evaluate, summary_line
from labkit.oracle import run_episode
from labkit.progress import note
from labkit.rollouts import DemoFormatError
from labkit.shards import merge_shards
from labkit.tasks import DEFAULT_DISTRACTORS, MAX_DISTRACTORS, Task, TaskError, add_distractors_option, add_task_options

#: ``--seed``: a seed from 0 to 2**64 - 1 (what torch.manual_seed takes).
_SEED = cli_int(0, MAX_SEED)
#: A count of at least 1 (episodes, epochs, workers) and one of at least 0 (``--eval-every 0``: none).
_COUNT, _COUNT_OR_NONE = cli_int(1), cli_int(0)


def _image_size(text: str) -> tuple[int, int]:
    """``HxW`` with each side in the env's range, e.g. 128x256."""
    low, high = IMAGE_SIDE_RANGE_PX
    sides = re.fullmatch(r"\s*([0-9]{1,5})\s*[xX]\s*([0-9]{1,5})\s*", text)
    if sides is None or not all(low <= int(side) <= high for side in sides.groups()):
        raise SettingError(f"image size is HEIGHTxWIDTH, each {low} to {high} pixels, e.g. 128x256, got {text!r}")
    return int(sides[1]), int(sides[2])


def _image_size_option(parser: argparse.ArgumentParser, help: str = "camera image size") -> None:
    height, width = DEFAULT_IMAGE_SIZE_PX
    parser.add_argument("--image-size", type=_image_size, default=DEFAULT_IMAGE_SIZE_PX, metavar="HxW",
                        help=f"{help} (default: {height}x{width})")


def _device(text: str):
    """``--device``: a torch device labkit.devices.resolve_device accepts and this machine has."""
    from labkit.devices import resolve_device

    try:
        return resolve_device(text)
    except ValueError as error:
        raise argparse.ArgumentTypeError(str(error)) from None


def _device_option(parser: argparse.ArgumentParser, what: str) -> None:
    from labkit.devices import AUTO_PICKS, DEVICE_NAMES

    parser.add_argument("--device", type=_device, default="auto", metavar="|".join(DEVICE_NAMES),
                        help=f"where {what} runs (default: auto). {AUTO_PICKS}; cuda:N for the N-th GPU")


def _note_device(device, recipe=None, processes: int = 1) -> None:
    """``device: cpu (bf16 autocast)`` on stderr, once (it varies by machine): what a command runs on."""
    from labkit.devices import describe

    autocast = None
    if recipe is not None:
        from labkit.training import autocast_dtype, get_recipe

        autocast = autocast_dtype(get_recipe(recipe), device)
    each = ""
    if processes > 1 and device.type == "cpu":
        from labkit.distributed import cpu_threads

        local = int(os.environ.get("LOCAL_WORLD_SIZE", str(processes)))
        each = f", {cpu_threads(local)} thread(s) each"
    note(f"device: {describe(device, autocast)}" + (f", {processes} processes{each}" if processes > 1 else ""))


def _bench_parser() -> Parser:
    from labkit.policy import CONFIGS

    parser = Parser(prog="python -m labkit bench", description="Print speed figures.")
    parser.add_argument("what", choices=["env", "demos", "train"],
                        help="env: reset, step, render and episode times and the pybullet build; demos: collection speed, 1 and 2 workers; "
                             "train: samples/s of the paper, cpu and fast recipes and their share of the matmul peak")
    parser.add_argument("--episodes", type=_COUNT, default=20, help="episodes (demos: kept per worker setting)")
    _image_size_option(parser)
    parser.add_argument("--distractors", type=cli_int(0, MAX_DISTRACTORS), default=DEFAULT_DISTRACTORS,
                        help=f"distractors per scene, 0-{MAX_DISTRACTORS} (default: %(default)s)")
    parser.add_argument("--config", default="ours", choices=list(CONFIGS))
    return parser


def _bench(parser: Parser, args: argparse.Namespace) -> int:
    if args.what == "train":
        print_train_bench(bench_train(args.config), args.config)
        return 0
    task = Task(n_distractors=args.distractors)  # a count the option's range already holds
    if args.what == "demos":
        bench_demos(args.episodes, args.image_size, task)
        return 0

    print_env_bench(bench_env(args.episodes, args.image_size, task), args.image_size)
    return 0


def _rollout_parser() -> Parser:
    parser = Parser(
        prog="python -m labkit rollout",
        description="Run the oracle on one episode, headless: print each action, save a film strip.",
    )
    parser.add_argument("--instruction", help="e.g. 'put the cyan star into the pink pan' (default: sampled)")
    parser.add_argument("--seed", type=_SEED, default=0)
    add_task_options(parser, ranges=False)
    _image_size_option(parser)
    parser.add_argument("--save", metavar="PNG",
                        help="write both views of every step as a film strip (.png unless another format's suffix)")
    return parser


def _rollout(parser: Parser, args: argparse.Namespace) -> int:
    check_paths(parser, args, save=_film_path)

    try:
        env = PutInEnv(task=Task.from_cli(args), image_size=args.image_size)
        options = {"instruction": args.instruction} if args.instruction else None
        observations, actions, infos = run_episode(env, seed=args.seed, options=options)
    except (InstructionError, ValueError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    print(f"instruction: {infos[0]['instruction']}")
    print(f"scene: {', '.join(' '.join(item) for item in env.items)}")
    for t, (action, info) in enumerate(zip(actions, infos[1:]), start=1):
        pos = ", ".join(f"{v:+.3f}" for v in action["pos"])
        print(f"action {t}: pos ({pos}) m, release {action['release']} -> holding {info['holding']}, "
              f"{info['physics_steps']} physics steps")
    if args.save:
        import matplotlib

        matplotlib.use("Agg")
        from labkit import viz

        with atomic_write(args.save) as file:
            viz.film_strip(observations, view="both", title=infos[0]["instruction"]).savefig(
                file, format=args.save.suffix[1:].lower(), dpi=100)
        print(f"film strip: {args.save}")
    env.close()
    print(f"success: {infos[-1]['success']}")
    return 0


def _film_path(text: str, name: str = "save") -> Path:
    """``--save``: a file in a writable folder, its suffix a format matplotlib writes (none: .png, as matplotlib adds)."""
    from matplotlib.backend_bases import FigureCanvasBase

    if Path(text).is_dir():
        output_file(text, name)  # refused: a folder
    path = Path(text) if Path(text).suffix else Path(f"{text}.png")
    formats = FigureCanvasBase.get_supported_filetypes()
    if path.suffix[1:].lower() not in formats:
        said = f"{name} must" if name else "must"
        raise SettingError(f"{said} end in the suffix of a format matplotlib writes ({', '.join(sorted(formats))}), "
                           f"got {str(text)!r}")
    return output_file(path, name)


def _shard(text: str) -> tuple[int, int]:
    """``K/N`` -> (K, N), with 0 <= K < N."""
    try:
        return check_shard(tuple(int(part) for part in text.split("/", 1)) if text.count("/") == 1 else None)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected K/N with 0 <= K < N (e.g. 0/3), got {text!r}") from None


def _collect_parser() -> Parser:
    parser = Parser(
        prog="python -m labkit collect",
        description="Algorithm 1: keep N successful oracle episodes in a folder. Run it again on the "
        "same folder with the same settings to resume an interrupted run.")
    parser.add_argument("--n", type=_COUNT, default=1000, help="successful episodes to keep (default: %(default)s)")
    parser.add_argument("--out", default="data/demos", help="dataset folder (default: %(default)s)")
    parser.add_argument("--workers", type=_COUNT, default=1, help="processes (default: %(default)s)")
    parser.add_argument("--seed", type=_SEED, default=0, help="attempt k uses a seed from (seed, k) (default: %(default)s)")
    add_task_options(parser, ranges=True)
    _image_size_option(parser)
    parser.add_argument("--shard", type=_shard, default=(0, 1), metavar="K/N",
                        help="collect only shard K of N (attempts K, K+N, ...), e.g. one job of a Slurm array")
    parser.add_argument("--merge", nargs="+", metavar="FOLDER",
                        help="join the folders of shards 0..N-1 into --out instead of collecting")
    return parser


def _collect(parser: Parser, args: argparse.Namespace) -> int:
    check_paths(parser, args, out=output_folder, merge=existing_folder)

    try:
        task = Task.from_cli(args)  # refused before any work, merging included
        if args.merge:
            print(f"merged {len(args.merge)} shards into {merge_shards(args.merge, args.out)}")
        else:
            collect(args.out, args.n, seed=args.seed, workers=args.workers, task=task, image_size=args.image_size,
                    shard=args.shard)
    except (SettingsMismatchError, DemoFormatError, FileExistsError, FileNotFoundError, ValueError) as error:
        return refuse(error)
    return 0


def _train_parser() -> Parser:
    from labkit.policy import CONFIGS
    from labkit.training import DEFAULT_RECIPE, RECIPES

    parser = Parser(prog="python -m labkit train",
                    description="Behavioural cloning on collected demonstrations (resumes in --out).")
    parser.add_argument("--data", required=True, help="a folder written by `python -m labkit collect`")
    parser.add_argument("--val-data", metavar="DIR",
                        help="held-out demonstrations (same image size, other seeds): each epoch records their "
                             "loss, val_loss, in history.json")
    parser.add_argument("--config", required=True, choices=list(CONFIGS))
    parser.add_argument("--out", required=True,
                        help="run folder: last.pt, best.pt (with validation rollouts), history.json")
    parser.add_argument("--recipe", default=DEFAULT_RECIPE, choices=list(RECIPES),
                        help=f"{DEFAULT_RECIPE} (default): minutes on a laptop; paper: §5.2 as published (a GPU job)")
    parser.add_argument("--epochs", type=_COUNT, help="at least 1 (default: the recipe's)")
    parser.add_argument("--eval-every", type=_COUNT_OR_NONE,
                        help="epochs between validation rollouts (0: none, and no best.pt; default: the recipe's)")
    parser.add_argument("--eval-episodes", type=_COUNT, default=40)
    add_distractors_option(parser, ranges=True, default=None,
                           help="distractors of the validation rollouts, N or LOW-HIGH (default: what the data's "
                                "episodes had)")
    parser.add_argument("--seed", type=_SEED, default=0)
    _device_option(parser, "training")
    return parser


def _train(parser: Parser, args: argparse.Namespace) -> int:
    check_paths(parser, args, data=existing_folder, val_data=existing_folder, out=output_folder)
    from labkit.checkpoints import CheckpointError
    from labkit.training import train

    try:
        if args.distractors is not None:
            Task(n_distractors=args.distractors)  # the count alone, before any data is read (train: with its split)
    except TaskError as error:
        return refuse(error)
    if os.environ.get("RANK", "0") == "0":
        _note_device(args.device, args.recipe, int(os.environ.get("WORLD_SIZE", "1")))
    try:  # train checks every setting (and a resumed run's) before it trains: these come before any epoch
        result = train(args.config, args.data, epochs=args.epochs, eval_every=args.eval_every,
                       eval_episodes=args.eval_episodes, seed=args.seed, out=args.out, recipe=args.recipe,
                       device=args.device, n_distractors=args.distractors, val_data=args.val_data)
    except (SettingError, TaskError, CheckpointError, DemoFormatError, FileNotFoundError) as error:
        return refuse(error)
    if os.environ.get("RANK", "0") != "0":  # under torchrun only rank 0 speaks (labkit.distributed)
        return 0
    for epoch, rate in result.success_history:
        print(f"epoch {epoch}: validation success {rate:.2f}")
    written = [path for path in (args.out / "last.pt", args.out / "best.pt") if path.exists()]  # best.pt: once validated
    print(f"checkpoints: {', '.join(map(str, written))}")
    return 0


def _evaluate_parser() -> Parser:
    parser = Parser(prog="python -m labkit evaluate",
                    description="Roll a trained policy out; the last line is its success rate.")
    parser.add_argument("--checkpoint", required=True)
    parser.add_argument("--episodes", type=_COUNT, default=100)
    parser.add_argument("--seed", type=_SEED, default=1234, help="episodes use seeds S, S+1, ...")
    add_task_options(parser, ranges=False)
    parser.add_argument("--json", metavar="OUT",
                        help="also write the result as JSON (atomically; its folder must exist)")
    _device_option(parser, "the policy")
    return parser


def _evaluate(parser: Parser, args: argparse.Namespace) -> int:
    check_paths(parser, args, json=output_file)
    try:
        task = Task.from_cli(args)
    except ValueError as error:  # a TaskError
        return refuse(error)
    from labkit.checkpoints import CheckpointError, load_policy

    try:
        policy = load_policy(args.checkpoint)
    except (FileNotFoundError, CheckpointError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    _note_device(args.device)
    try:
        result = evaluate(policy, episodes=args.episodes, seed=args.seed, task=task, keep_rollouts=False,
                          device=args.device)
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    if args.json:
        write_text(args.json, json.dumps(as_json(result), indent=1) + "\n")
    print(summary_line(result))
    return 0


def _experiment_parser() -> Parser:
    from labkit.experiment import TABLE2_ROWS
    from labkit.generalization import ROW_NAMES
    from labkit.training import DEFAULT_RECIPE, RECIPES

    parser = Parser(prog="python -m labkit experiment",
                    description="table2: reproduce the paper's Table 2 (collect or reuse 1000 demos, "
                                "train and test every row, write data/results/table2.json). "
                                "generalization: train `ours` for crowded tables, look-alikes and "
                                "other wordings, and on splits that hold combinations out; test "
                                "100 held-out episodes per row (data/results/generalization.json).")
    parser.add_argument("what", choices=["table2", "generalization"])
    parser.add_argument("--recipe", choices=list(RECIPES), help=f"table2 only (default: {DEFAULT_RECIPE})")
    parser.add_argument("--epochs", type=_COUNT, help="table2: default the recipe's")
    parser.add_argument("--eval-every", type=_COUNT_OR_NONE,
                        help="table2: epochs between validation rollouts (0: none; default: the recipe's)")
    parser.add_argument("--rows", help="comma-separated (default: every row; table2: "
                                       f"{','.join(TABLE2_ROWS)}; generalization: {','.join(ROW_NAMES)})")
    parser.add_argument("--demos", help="table2: demonstration folder (default: data/demos_64x128 for the fast recipe, "
                                        "data/demos at 128x256)")
    parser.add_argument("--baseline", metavar="CHECKPOINT",
                        help="generalization: also test this checkpoint on the rows of the robust run")
    parser.add_argument("--results", default="data/results", help="results folder (default: %(default)s)")
    parser.add_argument("--runs", help="training run folders (default: runs/table2 or runs/generalization)")
    parser.add_argument("--workers", type=_COUNT, default=2, help="collection processes (default: %(default)s)")
    _device_option(parser, "training")
    return parser


def _experiment(parser: Parser, args: argparse.Namespace) -> int:
    """Every setting checked (a baseline checkpoint loaded) before hours of work, then the table."""
    from labkit.training import DEFAULT_RECIPE

    args.runs = args.runs or f"runs/{args.what}"  # the default's folder is checked too
    check_paths(parser, args, demos=output_folder, baseline=existing_file, results=output_folder, runs=output_folder)
    refused = _refuse_other_experiments_options(args) or _refuse_a_bad_baseline(args.baseline)
    if refused is not None:
        return refused
    _note_device(args.device, args.recipe or DEFAULT_RECIPE)
    rows = tuple(r.strip() for r in args.rows.split(",") if r.strip()) if args.rows else None
    try:
        print(_generalization(args, rows) if args.what == "generalization" else _table2(args, rows))
    except (ValueError, FileNotFoundError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    return 0


#: The options of one experiment that the other does not take.
_OTHER_EXPERIMENTS_OPTIONS = {"table2": ("baseline",), "generalization": ("recipe", "epochs", "eval_every", "demos")}


def _refuse_other_experiments_options(args: argparse.Namespace) -> int | None:
    """Exit 2 where the other experiment's options are given (``experiment generalization --epochs 3``)."""
    given = [f"--{name.replace('_', '-')}" for name in _OTHER_EXPERIMENTS_OPTIONS[args.what]
             if getattr(args, name) is not None]
    return refuse(f"{', '.join(given)}: not an option of experiment {args.what} (see --help)") if given else None


def _refuse_a_bad_baseline(baseline: Path | None) -> int | None:
    """Exit 2 where ``--baseline`` is no checkpoint labkit can test, known before hours of training."""
    if baseline is None:
        return None
    from labkit.checkpoints import CheckpointError, load_policy

    try:
        load_policy(baseline)
    except CheckpointError as error:
        return refuse(error)
    return None


def _generalization(args: argparse.Namespace, rows: tuple[str, ...] | None) -> str:
    """``experiment generalization``: the table, formatted."""
    from labkit.generalization import ROW_NAMES, format_results, run_generalization

    return format_results(run_generalization(results=args.results, runs=args.runs, rows=rows or ROW_NAMES,
                                             workers=args.workers, baseline=args.baseline, device=args.device))


def _table2(args: argparse.Namespace, rows: tuple[str, ...] | None) -> str:
    """``experiment table2``: the paper's Table 2, formatted."""
    from labkit.experiment import TABLE2_ROWS, format_table, run_table2

    return format_table(run_table2(demos=args.demos, results=args.results, runs=args.runs, recipe=args.recipe,
                                   epochs=args.epochs, eval_every=args.eval_every, workers=args.workers,
                                   rows=rows or TABLE2_ROWS, device=args.device))


def _budgets(text: str) -> tuple[int, ...]:
    """``--budgets``: comma-separated label counts, e.g. 80,160,320 (each checked by the Scale they make)."""
    parts = [part.strip() for part in text.split(",")]
    if not parts or not all(re.fullmatch(r"[0-9]{1,9}", part) for part in parts):
        raise SettingError(f"budgets are comma-separated whole numbers of expert labels, e.g. 80,160,320, got {text!r}")
    return tuple(int(part) for part in parts)


def _fraction(text: str) -> float:
    """A number's text (``--demo-share``, ``--beta``); its range is checked by the Scale it makes."""
    try:
        return float(text)
    except ValueError:
        raise SettingError(f"must be a number, e.g. 0.5, got {text!r}") from None


def _dagger_parser() -> Parser:
    from labkit import dagger
    from labkit.policy import CONFIGS

    cli, notebook = dagger.CLI_SCALE, dagger.NOTEBOOK_SCALE
    parser = Parser(prog="python -m labkit dagger",
                    description="DAgger against behavioural cloning at equal expert labels: for each budget, BC on "
                                "budget/4 demonstrations, DAgger on fewer demonstrations plus its learner's states "
                                "labelled by the state-reading expert; every policy judged on the same held-out "
                                f"seeds with {dagger.DAGGER_ACTION_BUDGET} actions per episode. Resumes in --out.")
    parser.add_argument("--out", required=True, help="run folder: demonstrations, checkpoints, learner episodes, "
                                                     "state.json (run the same command again to continue)")
    parser.add_argument("--scale", choices=list(dagger.SCALES), default=cli.name,
                        help=f"{cli.name} (default): budgets {','.join(map(str, cli.budgets))}, {cli.rounds} rounds, "
                             f"{cli.eval_episodes} test episodes, tens of minutes; {notebook.name}: a laptop's "
                             f"(budget {','.join(map(str, notebook.budgets))}, {notebook.rounds} rounds), minutes")
    parser.add_argument("--budgets", type=_budgets, metavar="L1,L2,...",
                        help="expert labels per comparison, each a multiple of 4 (default: the scale's)")
    parser.add_argument("--rounds", type=_COUNT, help="DAgger rounds after round 0 (default: the scale's)")
    parser.add_argument("--demo-share", type=_fraction, metavar="F",
                        help="share of each budget's labels DAgger takes as demonstrations, in (0, 1) "
                             "(default: the scale's)")
    parser.add_argument("--beta", type=_fraction, metavar="P",
                        help="the expert acts with probability P**round per step of a learner rollout, P in [0, 1] "
                             "(default: the scale's, 0: the learner alone)")
    parser.add_argument("--eval-episodes", type=_COUNT, help="held-out test episodes per policy (default: the scale's)")
    parser.add_argument("--train-samples", type=_COUNT,
                        help="samples each training run sees, small data repeated per epoch (default: the scale's)")
    parser.add_argument("--config", choices=list(CONFIGS), help="the policy (default: the scale's)")
    parser.add_argument("--distractors", type=cli_int(0, MAX_DISTRACTORS),
                        help=f"distractors per scene, 0-{MAX_DISTRACTORS} (default: the scale's)")
    parser.add_argument("--seed", type=_SEED, help="demonstrations' collection seed and training seed (default: the scale's)")
    parser.add_argument("--workers", type=_COUNT, default=2, help="collection processes (default: %(default)s)")
    parser.add_argument("--results", help=f"results JSON, written atomically (default: {dagger.default_results(cli.name)}; "
                                          f"{notebook.name} scale: {dagger.default_results(notebook.name)})")
    _device_option(parser, "training")
    return parser


def _dagger(parser: Parser, args: argparse.Namespace) -> int:
    from labkit import dagger

    args.results = args.results or dagger.default_results(args.scale)
    check_paths(parser, args, out=output_folder, results=output_file)
    given = {"budgets": args.budgets, "rounds": args.rounds, "demo_share": args.demo_share, "beta": args.beta,
             "eval_episodes": args.eval_episodes, "train_samples": args.train_samples, "config": args.config,
             "distractors": args.distractors, "seed": args.seed}
    try:
        scale = dataclasses.replace(dagger.SCALES[args.scale], **{k: v for k, v in given.items() if v is not None})
        dagger.check_run(args.out, scale, workers=args.workers, device=args.device)
    except (ValueError, FileExistsError) as error:  # SettingError, TaskError, DaggerSettingsError, an unreadable state
        return refuse(error)
    _note_device(args.device, scale.recipe)
    try:
        results = dagger.compare(args.out, scale, results=args.results, workers=args.workers, device=args.device)
    except (ValueError, FileExistsError, FileNotFoundError) as error:  # a folder's files that are not what labkit wrote
        return refuse(error)
    print(dagger.format_results(results))
    print(f"results: {args.results}")
    return 0


def _notebooks(argv: list[str]) -> int:
    from labkit.course import coursekit

    return coursekit.main(argv)


def _challenge(argv: list[str]) -> int:
    from labkit import challenge

    return challenge.main(argv)


def _gradescope(argv: list[str]) -> int:
    from labkit.course import gradescope

    return gradescope.main(argv)


def _command(build: Callable[[], Parser], run: Callable[[Parser, argparse.Namespace], int]) -> Callable[[list[str]], int]:
    """A command of this module: its parser, then its runner on what the parser read."""

    def command(argv: list[str]) -> int:
        parser = build()
        return run(parser, parser.parse_args(argv))

    return command


#: Each command: what ``python -m labkit <command> ARGS`` calls with ARGS (also the usage line's order).
COMMANDS: dict[str, Callable[[list[str]], int]] = {
    "rollout": _command(_rollout_parser, _rollout), "collect": _command(_collect_parser, _collect),
    "train": _command(_train_parser, _train), "evaluate": _command(_evaluate_parser, _evaluate),
    "bench": _command(_bench_parser, _bench), "notebooks": _notebooks,
    "experiment": _command(_experiment_parser, _experiment), "challenge": _challenge, "gradescope": _gradescope,
    "dagger": _command(_dagger_parser, _dagger),
}


def main(argv: list[str] | None = None) -> int:
    """Dispatch to a command; returns its exit code."""
    for stream in (sys.stdout, sys.stderr):  # a Windows console or pipe (cp1252) cannot encode ✓, ≥, ×
        if hasattr(stream, "reconfigure"):
            stream.reconfigure(errors="backslashreplace")
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in COMMANDS:
        print(f"usage: python -m labkit {{{','.join(COMMANDS)}}} [options]")
        if argv and argv[0] not in ("-h", "--help"):
            print(f"unknown command {argv[0]!r}; valid: {', '.join(COMMANDS)}")
            return 2
        return 0
    return COMMANDS[argv[0]](argv[1:])


if __name__ == "__main__":
    sys.exit(main())
