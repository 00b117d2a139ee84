"""``python -m labkit <command>``: the course's long runs, outside a notebook.

Commands: ``bench`` (speed figures), ``notebooks`` (student copies from
solutions/, optionally executed). Each command's options: ``--help``.
"""

from __future__ import annotations

import argparse
import sys


def _image_size(text: str) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"image size is HEIGHTxWIDTH, e.g. 128x256, got {text!r}") from None
    return h, w


def _bench(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="python -m labkit bench", description="Print speed figures.")
    parser.add_argument("what", choices=["env"], help="env: reset, step, render and episode times")
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--image-size", type=_image_size, default=(128, 256), metavar="HxW")
    parser.add_argument("--distractors", type=int, default=1)
    args = parser.parse_args(argv)
    from labkit.bench import bench_env, print_env_bench

    print_env_bench(bench_env(args.episodes, args.image_size, args.distractors), args.image_size)
    return 0


def _notebooks(argv: list[str]) -> int:
    from labkit import coursekit

    return coursekit.main(argv)


COMMANDS = {"bench": _bench, "notebooks": _notebooks}


def main(argv: list[str] | None = None) -> int:
    """Dispatch to a command; returns its exit code."""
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
