"""``python -m labkit <command>``: the course's long runs, outside a notebook.

Commands:

* ``rollout``: one oracle episode, headless, end to end (a film strip with ``--save``);
* ``collect``: Algorithm 1 into a folder, resumable, sharded with ``--shard``/``--merge``;
* ``train``: behavioural cloning of a configuration on collected demonstrations (resumes);
* ``evaluate``: a checkpoint's success rate on seeded episodes (distractors, look-alikes, wordings);
* ``experiment``: ``table2`` (the paper's Table 2) or ``generalization`` (notebook 08's table);
* ``bench``: speed figures (env, demos, train);
* ``notebooks``: the student copies from solutions/, optionally executed.

Each command's options: ``--help``.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path


def _image_size(text: str) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"image size is HEIGHTxWIDTH, e.g. 128x256, got {text!r}") from None
    return h, w


def _distractors(text: str) -> int | tuple[int, int]:
    """``N`` or ``LOW-HIGH`` (a range drawn per episode)."""
    try:
        parts = [int(part) for part in text.split("-")]
    except ValueError:
        parts = []
    if len(parts) == 1:
        return parts[0]
    if len(parts) == 2:
        return parts[0], parts[1]
    raise argparse.ArgumentTypeError(f"distractors is a count N or a range LOW-HIGH (e.g. 0-4), got {text!r}")


def _task_options(parser: argparse.ArgumentParser, ranges: bool) -> None:
    """What the episodes ask (labkit.tasks): distractors, look-alikes, wording, split."""
    from labkit.tasks import DISTRACTOR_SAMPLERS, SPLITS, WORDINGS

    parser.add_argument("--distractors", type=_distractors if ranges else int, default=1,
                        help="distractors per scene, 0-4" + (", or a range LOW-HIGH drawn per episode" if ranges else "")
                        + " (default: %(default)s)")
    parser.add_argument("--lookalikes", action="store_const", const="lookalike", dest="distractor_sampler",
                        default="random", help="distractors that share a color or a shape with the named object "
                                               "or container")
    parser.add_argument("--distractor-sampler", choices=DISTRACTOR_SAMPLERS, dest="distractor_sampler",
                        help="random (default), lookalike (= --lookalikes), or mixed: either, even odds per episode")
    parser.add_argument("--wording", default="template", metavar="|".join(WORDINGS) + "|SENTENCE",
                        help="template (default): the paper's sentence; seen: the wordings training may use; "
                             "held-out: wordings no training uses; or one of your own with {pick} and {place}, "
                             "e.g. 'move the {pick} to the {place}'")
    parser.add_argument("--split", choices=list(SPLITS), default="all",
                        help="which object x container pairs the episodes ask for (default: all)")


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
    from labkit.progress import note

    autocast = None
    if recipe is not None:
        from labkit.training import autocast_dtype, get_recipe

        autocast = autocast_dtype(get_recipe(recipe), device)
    note(f"device: {describe(device, autocast)}" + (f", {processes} processes" if processes > 1 else ""))


def _task_kwargs(args: argparse.Namespace) -> dict:
    return {"distractor_sampler": args.distractor_sampler, "wording": args.wording, "split": args.split}


def _config_names() -> list[str]:
    from labkit.policy import CONFIGS

    return list(CONFIGS)


def _recipe_names() -> list[str]:
    from labkit.training import RECIPES

    return list(RECIPES)


def _generalization_rows() -> tuple[str, ...]:
    from labkit.generalization import ROW_NAMES

    return ROW_NAMES


def _table2_rows() -> tuple[str, ...]:
    from labkit.experiment import TABLE2_ROWS

    return TABLE2_ROWS


def _bench(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="python -m labkit bench", description="Print speed figures.")
    parser.add_argument("what", choices=["env", "demos", "train"],
                        help="env: reset, step, render and episode times and the pybullet build; demos: collection speed, 1 and 2 workers; "
                             "train: samples/s of the paper, cpu and fast recipes and their share of the matmul peak")
    parser.add_argument("--episodes", type=int, default=20, help="episodes (demos: kept per worker setting)")
    parser.add_argument("--image-size", type=_image_size, default=(128, 256), metavar="HxW")
    parser.add_argument("--distractors", type=int, default=1)
    parser.add_argument("--config", default="ours", choices=_config_names())
    args = parser.parse_args(argv)
    if args.what == "train":
        from labkit.bench import bench_train, print_train_bench

        print_train_bench(bench_train(args.config), args.config)
        return 0
    if args.what == "demos":
        from labkit.bench import bench_demos

        bench_demos(args.episodes, args.image_size, args.distractors)
        return 0
    from labkit.bench import bench_env, print_env_bench

    print_env_bench(bench_env(args.episodes, args.image_size, args.distractors), args.image_size)
    return 0


def _rollout(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m labkit rollout",
        description="Run the oracle on one episode, headless: print each action, save a film strip.",
    )
    parser.add_argument("--instruction", help="e.g. 'put the cyan star into the pink pan' (default: sampled)")
    parser.add_argument("--seed", type=int, default=0)
    _task_options(parser, ranges=False)
    parser.add_argument("--image-size", type=_image_size, default=(128, 256), metavar="HxW")
    parser.add_argument("--save", metavar="PNG", help="write both views of every step as a film strip")
    args = parser.parse_args(argv)
    from labkit.catalog import InstructionError
    from labkit.env import PutInEnv
    from labkit.oracle import run_episode

    try:
        env = PutInEnv(n_distractors=args.distractors, image_size=args.image_size, **_task_kwargs(args))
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

        viz.film_strip(observations, view="both", title=infos[0]["instruction"]).savefig(args.save, dpi=100)
        print(f"film strip: {args.save}")
    env.close()
    print(f"success: {infos[-1]['success']}")
    return 0


def _shard(text: str) -> tuple[int, int]:
    """``K/N`` -> (K, N), with 0 <= K < N."""
    from labkit.demos import check_shard

    try:
        return check_shard(tuple(int(part) for part in text.split("/", 1)) if text.count("/") == 1 else None)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected K/N with 0 <= K < N (e.g. 0/3), got {text!r}") from None


def _collect(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m labkit collect",
        description="Algorithm 1: keep N successful oracle episodes in a folder. Run it again on the "
        "same folder with the same settings to resume an interrupted run.")
    parser.add_argument("--n", type=int, default=1000, help="successful episodes to keep (default: %(default)s)")
    parser.add_argument("--out", default="data/demos", help="dataset folder (default: %(default)s)")
    parser.add_argument("--workers", type=int, default=1, help="processes (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=0, help="attempt k uses a seed from (seed, k) (default: %(default)s)")
    _task_options(parser, ranges=True)
    parser.add_argument("--image-size", type=_image_size, default=(128, 256), metavar="HxW",
                        help="camera image size (default: 128x256)")
    parser.add_argument("--shard", type=_shard, default=(0, 1), metavar="K/N",
                        help="collect only shard K of N (attempts K, K+N, ...), e.g. one job of a Slurm array")
    parser.add_argument("--merge", nargs="+", metavar="FOLDER",
                        help="join the folders of shards 0..N-1 into --out instead of collecting")
    args = parser.parse_args(argv)
    from labkit.demos import DemoFormatError, SettingsMismatchError, collect
    from labkit.shards import merge_shards

    try:
        if args.merge:
            print(f"merged {len(args.merge)} shards into {merge_shards(args.merge, args.out)}")
        else:
            collect(args.out, args.n, seed=args.seed, workers=args.workers, n_distractors=args.distractors,
                    image_size=args.image_size, shard=args.shard, **_task_kwargs(args))
    except (SettingsMismatchError, DemoFormatError, FileExistsError, FileNotFoundError, ValueError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    return 0


def _notebooks(argv: list[str]) -> int:
    from labkit.course import coursekit

    return coursekit.main(argv)


def _train(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="python -m labkit train",
                                     description="Behavioural cloning on collected demonstrations (resumes in --out).")
    parser.add_argument("--data", required=True, help="a folder written by `python -m labkit collect`")
    parser.add_argument("--config", required=True, choices=_config_names())
    parser.add_argument("--out", required=True, help="run folder: last.pt, best.pt, history.json")
    parser.add_argument("--recipe", default="fast", choices=_recipe_names(),
                        help="fast (default): minutes on a laptop; paper: §5.2 as published (a GPU job)")
    parser.add_argument("--epochs", type=int, help="default: the recipe's")
    parser.add_argument("--eval-every", type=int, help="epochs between validation rollouts (0: none)")
    parser.add_argument("--eval-episodes", type=int, default=40)
    parser.add_argument("--distractors", type=_distractors,
                        help="distractors of the validation rollouts (default: what the data's episodes had)")
    parser.add_argument("--seed", type=int, default=0)
    _device_option(parser, "training")
    args = parser.parse_args(argv)
    from labkit.training import train

    if os.environ.get("RANK", "0") == "0":
        _note_device(args.device, args.recipe, int(os.environ.get("WORLD_SIZE", "1")))
    result = train(args.config, args.data, epochs=args.epochs, eval_every=args.eval_every,
                   eval_episodes=args.eval_episodes, seed=args.seed, out=args.out, recipe=args.recipe,
                   device=args.device, n_distractors=args.distractors)
    if os.environ.get("RANK", "0") != "0":  # under torchrun only rank 0 speaks (labkit.distributed)
        return 0
    for epoch, rate in result.success_history:
        print(f"epoch {epoch}: validation success {rate:.2f}")
    print(f"checkpoints: {Path(args.out) / 'last.pt'}, {Path(args.out) / 'best.pt'}")
    return 0


def _evaluate(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="python -m labkit evaluate",
                                     description="Roll a trained policy out; the last line is its success rate.")
    parser.add_argument("--checkpoint", required=True)
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--seed", type=int, default=1234, help="episodes use seeds S, S+1, ...")
    _task_options(parser, ranges=False)
    parser.add_argument("--json", metavar="OUT", help="also write the result as JSON")
    _device_option(parser, "the policy")
    args = parser.parse_args(argv)
    import json

    from labkit.evaluation import as_json, evaluate, summary_line
    from labkit.policy import CheckpointError, load_policy

    try:
        policy = load_policy(args.checkpoint)
    except (FileNotFoundError, CheckpointError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    _note_device(args.device)
    try:
        result = evaluate(policy, episodes=args.episodes, seed=args.seed, n_distractors=args.distractors,
                          keep_rollouts=False, device=args.device, **_task_kwargs(args))
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    if args.json:
        from labkit.atomic import write_text

        write_text(args.json, json.dumps(as_json(result), indent=1) + "\n")
    print(summary_line(result))
    return 0


def _experiment(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="python -m labkit experiment",
                                     description="table2: reproduce the paper's Table 2 (collect or reuse 1000 demos, "
                                                 "train and test every row, write data/results/table2.json). "
                                                 "generalization: train `ours` for crowded tables, look-alikes and "
                                                 "other wordings, and on splits that hold combinations out; test "
                                                 "100 held-out episodes per row (data/results/generalization.json).")
    parser.add_argument("what", choices=["table2", "generalization"])
    parser.add_argument("--recipe", default="fast", choices=_recipe_names(), help="table2 only")
    parser.add_argument("--epochs", type=int, help="table2: default the recipe's")
    parser.add_argument("--eval-every", type=int, help="table2: epochs between validation rollouts (default: the recipe's)")
    parser.add_argument("--rows", help="comma-separated (default: every row; table2: "
                                       f"{','.join(_table2_rows())}; generalization: {','.join(_generalization_rows())})")
    parser.add_argument("--demos", help="table2: demonstration folder (default: data/demos_64x128 for the fast recipe, "
                                        "data/demos at 128x256)")
    parser.add_argument("--baseline", metavar="CHECKPOINT",
                        help="generalization: also test this checkpoint on the rows of the robust run")
    parser.add_argument("--results", default="data/results")
    parser.add_argument("--runs", help="training run folders (default: runs/table2 or runs/generalization)")
    parser.add_argument("--workers", type=int, default=2, help="collection processes (default: %(default)s)")
    _device_option(parser, "training")
    args = parser.parse_args(argv)
    from labkit.training import DEFAULT_RECIPE

    _note_device(args.device, args.recipe if args.what == "table2" else DEFAULT_RECIPE)  # generalization: the default's
    rows = tuple(r.strip() for r in args.rows.split(",") if r.strip()) if args.rows else None
    try:
        if args.what == "generalization":
            from labkit.generalization import ROW_NAMES, format_results, run_generalization

            table = run_generalization(results=args.results, runs=args.runs or "runs/generalization",
                                       rows=rows or ROW_NAMES, workers=args.workers, baseline=args.baseline,
                                       device=args.device)
            print(format_results(table))
            return 0
        from labkit.experiment import TABLE2_ROWS, format_table, run_table2

        table = run_table2(demos=args.demos, results=args.results, runs=args.runs or "runs/table2",
                           recipe=args.recipe, epochs=args.epochs, eval_every=args.eval_every, workers=args.workers,
                           rows=rows or TABLE2_ROWS, device=args.device)
    except (ValueError, FileNotFoundError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    print(format_table(table))
    return 0


COMMANDS = {
    "rollout": _rollout, "collect": _collect, "train": _train, "evaluate": _evaluate,
    "bench": _bench, "notebooks": _notebooks, "experiment": _experiment,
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
