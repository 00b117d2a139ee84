"""Bad settings on every ``python -m labkit`` command: exit 2, one line saying what is valid, nothing written.

Each case runs the command in-process (``labkit.__main__.main``). The functions that do a command's
work (collect, train, evaluate, the experiments, the benchmarks, writing notebooks, an oracle
episode) are replaced by one that raises :class:`WorkStarted`, so a refusal is proved to come before
any work, and a check that lets a bad value through fails here at once instead of running (a
million workers, 10**30 epochs). ``test_every_base_command_is_valid`` shows that each command's
base settings do reach the work: the refusals are the attack's.

The cases that only a real run can reach (a folder that is no dataset, a resumed run of other
settings or a broken one) train at toy scale on two tiny demonstrations.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import nbformat
import pytest
import torch

import labkit.__main__ as cli
import labkit.training as training
from labkit import argcheck
from labkit.__main__ import main
from labkit.training import Recipe

REPO = Path(__file__).resolve().parents[1]
SHIPPED = REPO / "data" / "checkpoints" / "ours.pt"
INSTRUCTOR = REPO / "solutions" / "01_build_the_env.ipynb"
HUGE = "1" + "0" * 30
TINY = Recipe("tiny", epochs=1, image_size=(16, 32), eval_every=0, batch_size=4)

#: What a message says is valid, by kind of setting.
COUNT = "must be a positive integer (at least 1"
COUNT_OR_NONE = "must be a non-negative integer (at least 0"
SEED = "must be an integer from 0 to 2**64 - 1"
DISTRACTORS = "must be an integer from 0 to 4"
IMAGE = "image size is HEIGHTxWIDTH, each 16 to 1024 pixels"
FOLDER = "must be an existing folder"
FILE = "must be an existing file"
OUT_FILE = "must be a file path in an existing, writable folder"
OUT_FOLDER = "must be a writable folder, or one that can be created"
TASK = "n_distractors must be an integer from 0 to 4"

#: Text no integer option takes, and the integers a count (1+), a count-or-none (0+) and a seed refuse.
NOT_INTEGERS = ["true", "False", "1.5", "1e3", "nan", "inf", "", "0x10", "3 epochs"]
BAD = {COUNT: ["0", "-1", HUGE, *NOT_INTEGERS], COUNT_OR_NONE: ["-1", HUGE, *NOT_INTEGERS],
       SEED: ["-1", str(2**64), HUGE, *NOT_INTEGERS]}


class WorkStarted(Exception):
    """A command got past its checks to its work."""


@pytest.fixture()
def site(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> dict[str, Path]:
    """Paths to attack with, and every command's work replaced by WorkStarted."""

    def work(*args, **kwargs):
        raise WorkStarted

    for target in ("labkit.oracle.run_episode", "labkit.demos.collect", "labkit.shards.merge_shards",
                   "labkit.training.train", "labkit.evaluation.evaluate", "labkit.experiment.run_table2",
                   "labkit.generalization.run_generalization", "labkit.bench.bench_env", "labkit.bench.bench_demos",
                   "labkit.bench.bench_train", "labkit.course.coursekit.write_student_notebooks"):
        monkeypatch.setattr(target, work)
        name = target.rsplit(".", 1)[1]
        if hasattr(cli, name):  # imported into the command line's module
            monkeypatch.setattr(cli, name, work)
    (tmp_path / "a_file").write_text("not a folder, not a checkpoint")
    (tmp_path / "a_folder").mkdir()
    (tmp_path / "solutions").mkdir()
    shutil.copy(INSTRUCTOR, tmp_path / "solutions")
    (tmp_path / "demos").mkdir()
    return {"tmp": tmp_path, "file": tmp_path / "a_file", "folder": tmp_path / "a_folder",
            "missing": tmp_path / "missing", "solutions": tmp_path / "solutions", "demos": tmp_path / "demos"}


def base(command: str, site: dict[str, Path]) -> list[str]:
    """Settings of ``command`` that are valid and reach its work (small, should the work ever run)."""
    tmp = site["tmp"]
    return {
        "rollout": ["rollout", "--image-size", "32x64"],
        "collect": ["collect", "--n", "1", "--image-size", "32x64", "--out", str(tmp / "c")],
        "train": ["train", "--data", str(site["demos"]), "--config", "ours", "--out", str(tmp / "run"),
                  "--epochs", "1", "--device", "cpu"],
        "evaluate": ["evaluate", "--checkpoint", str(SHIPPED), "--episodes", "1", "--device", "cpu"],
        "experiment": ["experiment", "table2", "--demos", str(tmp / "d"), "--results", str(tmp / "r"),
                       "--runs", str(tmp / "runs"), "--device", "cpu"],
        "bench": ["bench", "env", "--episodes", "1", "--image-size", "32x64"],
        "notebooks": ["notebooks", "--solutions", str(site["solutions"]), "--notebooks", str(tmp / "nb")],
    }[command]


def tree(folder: Path) -> dict[str, bytes | None]:
    """Every path under ``folder`` with its bytes (None: a folder)."""
    return {str(p): (None if p.is_dir() else p.read_bytes()) for p in sorted(folder.rglob("*"))}


def refused(argv: list[str], says: str, capsys: pytest.CaptureFixture[str], folder: Path) -> None:
    """``main(argv)`` exits 2 with one line on stderr that contains ``says``, and writes nothing under ``folder``."""
    before = tree(folder)
    capsys.readouterr()
    try:
        code = main(argv)
    except SystemExit as stop:  # argparse's refusals
        code = stop.code
    out, err = capsys.readouterr()
    lines = [line for line in err.splitlines() if not line.startswith("device: ")]  # the device note is no error
    assert code == 2, (code, err)
    assert len(lines) == 1 and "error" in lines[0] and says in lines[0], err
    assert "Traceback" not in err + out
    assert tree(folder) == before, "a refused command wrote something"


@pytest.mark.parametrize("command", ["rollout", "collect", "train", "evaluate", "experiment", "bench", "notebooks"])
def test_every_base_command_is_valid(command, site, capsys):
    """The base settings get past every check: each refusal below is the attacked setting's."""
    with pytest.raises(WorkStarted):
        main(base(command, site))


# --------------------------------------------------------------------------- integers

INTEGER_OPTIONS = [
    ("rollout", "--seed", SEED),
    ("collect", "--n", COUNT), ("collect", "--workers", COUNT), ("collect", "--seed", SEED),
    ("train", "--epochs", COUNT), ("train", "--eval-every", COUNT_OR_NONE), ("train", "--eval-episodes", COUNT),
    ("train", "--seed", SEED),
    ("evaluate", "--episodes", COUNT), ("evaluate", "--seed", SEED),
    ("experiment", "--epochs", COUNT), ("experiment", "--eval-every", COUNT_OR_NONE), ("experiment", "--workers", COUNT),
    ("bench", "--episodes", COUNT),
    ("notebooks", "--timeout", COUNT),
]


@pytest.mark.parametrize("command, option, says, value", [
    (command, option, says, value) for command, option, says in INTEGER_OPTIONS for value in BAD[says]])
def test_integer_options_refuse_what_is_not_a_valid_integer(command, option, says, value, site, capsys):
    refused(base(command, site) + [f"{option}={value}"], f"argument {option}: {says}", capsys, site["tmp"])


@pytest.mark.parametrize("value", ["5", "-1", HUGE, "true", "2.0"])
def test_bench_distractors_are_a_count_from_0_to_4(value, site, capsys):
    refused(base("bench", site) + [f"--distractors={value}"], DISTRACTORS, capsys, site["tmp"])


@pytest.mark.parametrize("command", ["rollout", "collect", "bench"])
@pytest.mark.parametrize("value", ["0x0", "8x8", "2000x2000", "-32x64", "32x64x3", "32", "nanxnan", "1.5x64",
                                   f"{HUGE}x64", "x"])
def test_image_sizes_outside_the_env_range_are_refused(command, value, site, capsys):
    refused(base(command, site) + [f"--image-size={value}"], IMAGE, capsys, site["tmp"])


@pytest.mark.parametrize("command, value", [("rollout", "9"), ("evaluate", "9"), ("evaluate", "-1"), ("collect", "9"),
                                            ("collect", "3-1"), ("collect", "0-9"), ("train", "9"), ("train", "3-1")])
def test_distractor_counts_the_table_cannot_hold_are_refused(command, value, site, capsys):
    refused(base(command, site) + [f"--distractors={value}"], TASK, capsys, site["tmp"])


@pytest.mark.parametrize("command, value", [("rollout", "true"), ("evaluate", "1.5"), ("collect", "many"),
                                            ("train", "nan")])
def test_distractors_that_are_no_count_are_refused(command, value, site, capsys):
    refused(base(command, site) + [f"--distractors={value}"], "--distractors", capsys, site["tmp"])


# --------------------------------------------------------------------------- paths


def path_cases() -> list[tuple[str, str, str, str]]:
    """(command, option, which path of the site, what the message says)."""
    return [
        ("rollout", "--save", "missing/film.png", OUT_FILE), ("rollout", "--save", "folder", OUT_FILE),
        ("rollout", "--save", "file/film.png", OUT_FILE),
        ("collect", "--out", "file", OUT_FOLDER), ("collect", "--out", "file/sub", OUT_FOLDER),
        ("collect", "--merge", "missing", FOLDER), ("collect", "--merge", "file", FOLDER),
        ("train", "--data", "missing", FOLDER), ("train", "--data", "file", FOLDER),
        ("train", "--out", "file", OUT_FOLDER), ("train", "--out", "file/sub", OUT_FOLDER),
        ("evaluate", "--json", "missing/result.json", OUT_FILE), ("evaluate", "--json", "folder", OUT_FILE),
        ("evaluate", "--json", "file/result.json", OUT_FILE),
        ("experiment", "--results", "file", OUT_FOLDER), ("experiment", "--runs", "file/sub", OUT_FOLDER),
        ("experiment", "--demos", "file", OUT_FOLDER),
        ("notebooks", "--solutions", "missing", FOLDER), ("notebooks", "--solutions", "file", FOLDER),
        ("notebooks", "--notebooks", "file", OUT_FOLDER), ("notebooks", "--notebooks", "file/sub", OUT_FOLDER),
    ]


def site_path(site: dict[str, Path], which: str) -> str:
    head, _, rest = which.partition("/")
    return str(site[head] / rest) if rest else str(site[head])


@pytest.mark.parametrize("command, option, which, says", path_cases())
def test_paths_that_cannot_be_read_or_written_are_refused(command, option, which, says, site, capsys):
    refused(base(command, site) + [option, site_path(site, which)], f"argument {option}: {says}", capsys, site["tmp"])


@pytest.mark.parametrize("command, option, path", [
    ("rollout", "--save", "ro/film.png"), ("evaluate", "--json", "ro/result.json"), ("collect", "--out", "ro/demos"),
    ("train", "--out", "ro/run/deeper"), ("experiment", "--results", "ro"), ("notebooks", "--notebooks", "ro/nb")])
def test_outputs_in_a_read_only_folder_are_refused(command, option, path, site, capsys, monkeypatch):
    """Read-only as the OS says (os.access); root may write anywhere, so the answer is the test's."""
    read_only = site["tmp"] / "ro"
    read_only.mkdir()
    real_access = os.access
    monkeypatch.setattr(argcheck.os, "access", lambda p, mode: Path(p) != read_only and real_access(p, mode))
    refused(base(command, site) + [option, str(site["tmp"] / path)], f"{read_only} is not writable", capsys,
            site["tmp"])


@pytest.mark.skipif(os.name != "posix" or os.geteuid() == 0, reason="root writes into a read-only folder")
def test_a_folder_without_write_permission_is_refused(site, capsys):
    locked = site["tmp"] / "locked"
    locked.mkdir(mode=0o555)
    try:
        refused(base("evaluate", site) + ["--json", str(locked / "r.json")], "is not writable", capsys, site["tmp"])
    finally:
        locked.chmod(0o755)


def test_a_film_strip_needs_a_format_matplotlib_writes(site, capsys):
    refused(base("rollout", site) + ["--save", str(site["tmp"] / "film.nosuchformat")], "format matplotlib writes",
            capsys, site["tmp"])


@pytest.mark.parametrize("which, says", [("missing", "no checkpoint at"), ("folder", "not a readable labkit checkpoint"),
                                         ("file", "not a readable labkit checkpoint")])
def test_evaluate_refuses_what_is_no_checkpoint(which, says, site, capsys):
    refused(["evaluate", "--checkpoint", str(site[which])], says, capsys, site["tmp"])


@pytest.mark.parametrize("which, says", [("missing", FILE), ("folder", FILE), ("file", "not a readable labkit checkpoint")])
def test_experiment_refuses_a_baseline_that_is_no_checkpoint_before_training(which, says, site, capsys):
    argv = ["experiment", "generalization", "--results", str(site["tmp"] / "r"), "--runs", str(site["tmp"] / "g"),
            "--baseline", str(site[which]), "--device", "cpu"]
    refused(argv, says, capsys, site["tmp"])


@pytest.mark.parametrize("argv, says", [
    (["generalization", "--epochs", "3"], "--epochs: not an option of experiment generalization"),
    (["generalization", "--recipe", "paper", "--eval-every", "1"], "--recipe, --eval-every: not an option"),
    (["table2", "--baseline", str(SHIPPED)], "--baseline: not an option of experiment table2"),
])
def test_experiment_refuses_the_other_experiments_options(argv, says, site, capsys):
    refused(["experiment", *argv, "--results", str(site["tmp"] / "r"), "--device", "cpu"], says, capsys, site["tmp"])


# --------------------------------------------------------------------------- notebooks


def test_notebooks_never_replace_the_solutions_folder_itself(site, capsys, monkeypatch):
    monkeypatch.undo()  # the real write_student_notebooks: the refusal is its own
    solutions = site["solutions"]
    for notebooks in (solutions, solutions / ".." / solutions.name):
        refused(["notebooks", "--solutions", str(solutions), "--notebooks", str(notebooks), "--only", "01"],
                "is the solutions folder", capsys, site["tmp"])


def test_notebooks_never_replace_an_instructor_notebook(site, capsys, monkeypatch):
    monkeypatch.undo()  # the real write_student_notebooks: the refusal is its own
    target = site["tmp"] / "nb"
    target.mkdir()
    shutil.copy(INSTRUCTOR, target)
    refused(["notebooks", "--solutions", str(site["solutions"]), "--notebooks", str(target)],
            "is an instructor notebook, not a student copy", capsys, site["tmp"])


@pytest.mark.parametrize("make, says", [
    (lambda target, source: target.symlink_to(source), "is the instructor notebook"),
    (lambda target, source: os.link(source, target), "is the instructor notebook"),
    (lambda target, source: target.write_text("{not json"), "is not a notebook"),
    (lambda target, source: target.mkdir(), "is a folder"),
])
def test_notebooks_never_replace_what_is_not_a_student_copy(make, says, site, capsys, monkeypatch):
    monkeypatch.undo()
    target = site["tmp"] / "nb"
    target.mkdir()
    try:
        make(target / INSTRUCTOR.name, site["solutions"] / INSTRUCTOR.name)
    except (OSError, NotImplementedError) as error:  # no links on this file system
        pytest.skip(str(error))
    refused(["notebooks", "--solutions", str(site["solutions"]), "--notebooks", str(target)], says, capsys,
            site["tmp"])


def test_notebooks_replace_their_own_student_copies(site, capsys, monkeypatch):
    """The refusals above leave the ordinary run alone: a student copy, with outputs or not, is replaced."""
    monkeypatch.undo()
    argv = ["notebooks", "--solutions", str(site["solutions"]), "--notebooks", str(site["tmp"] / "nb")]
    assert main(argv) == 0
    copy = site["tmp"] / "nb" / INSTRUCTOR.name
    student = nbformat.read(copy, as_version=4)
    next(c for c in student.cells if c.cell_type == "code").outputs = [
        nbformat.v4.new_output("stream", name="stdout", text="an executed student copy\n")]
    nbformat.write(student, copy)
    assert main(argv) == 0 and "wrote" in capsys.readouterr().out


# --------------------------------------------------------------------------- train, on real data


@pytest.fixture(scope="module")
def demos(tmp_path_factory) -> Path:
    from labkit.dataset import collect_demos

    folder = tmp_path_factory.mktemp("demos")
    collect_demos(folder, 2, seed=0, workers=1, image_size=(32, 64))
    return folder


@pytest.fixture()
def tiny(monkeypatch: pytest.MonkeyPatch) -> list[str]:
    """``--recipe cpu`` trains the toy recipe, and an epoch that starts is an error."""
    monkeypatch.setitem(training.RECIPES, "cpu", TINY)
    return ["--recipe", "cpu", "--device", "cpu"]


def test_train_refuses_a_folder_that_holds_no_demonstrations(tmp_path, tiny, capsys, monkeypatch):
    (tmp_path / "empty").mkdir()
    monkeypatch.setattr(training, "_train_epoch", lambda *a, **k: pytest.fail("an epoch started"))
    refused(["train", "--data", str(tmp_path / "empty"), "--config", "ours", "--out", str(tmp_path / "run"), *tiny],
            "is not a demonstration folder", capsys, tmp_path)


def test_train_refuses_other_settings_on_resume_and_keeps_the_run(demos, tmp_path, tiny, capsys, monkeypatch):
    run = tmp_path / "run"
    assert main(["train", "--data", str(demos), "--config", "no_stacking", "--out", str(run), *tiny]) == 0
    monkeypatch.setattr(training, "_train_epoch", lambda *a, **k: pytest.fail("an epoch started"))
    refused(["train", "--data", str(demos), "--config", "ours", "--out", str(run), *tiny],
            "is a run with other settings (config differ)", capsys, tmp_path)
    (run / "last.pt").write_bytes(b"truncated")
    refused(["train", "--data", str(demos), "--config", "no_stacking", "--out", str(run), *tiny],
            "not a readable labkit checkpoint", capsys, tmp_path)


def test_train_without_rollouts_names_only_the_checkpoints_it_wrote(demos, tmp_path, tiny, capsys):
    run = tmp_path / "run"
    assert main(["train", "--data", str(demos), "--config", "no_stacking", "--out", str(run), *tiny,
                 "--eval-every", "0"]) == 0
    line = [line for line in capsys.readouterr().out.splitlines() if line.startswith("checkpoints: ")]
    assert line == [f"checkpoints: {run / 'last.pt'}"] and not (run / "best.pt").exists()
    assert torch.load(run / "last.pt", weights_only=True)["extra"]["epoch"] == 1


# --------------------------------------------------------------------------- the checks themselves


@pytest.mark.parametrize("check, value, says", [
    (argcheck.positive_int, 0, "x must be a positive integer (at least 1), got 0"),
    (argcheck.positive_int, True, "got True"), (argcheck.positive_int, 2.0, "got 2.0"),
    (argcheck.positive_int, "3", "got '3'"), (argcheck.positive_int, 2**63, "at most 2**63 - 1"),
    (argcheck.non_negative_int, -1, "x must be a non-negative integer (at least 0), got -1"),
    (argcheck.seed_int, 2**64, "x must be an integer from 0 to 2**64 - 1"),
])
def test_integer_checks_say_what_is_valid(check, value, says):
    with pytest.raises(argcheck.SettingError) as refusal:
        check(value, "x")
    assert says in str(refusal.value) and isinstance(refusal.value, ValueError)


def test_integer_checks_take_numpy_integers_and_return_ints():
    import numpy as np

    assert argcheck.positive_int(np.int64(3), "x") == 3 and type(argcheck.positive_int(np.int64(3), "x")) is int
    assert argcheck.non_negative_int(0, "x") == 0 and argcheck.seed_int(2**64 - 1) == 2**64 - 1


def test_path_checks_look_and_never_write(tmp_path):
    assert argcheck.output_folder(tmp_path / "a" / "b" / "c") == tmp_path / "a" / "b" / "c"
    assert argcheck.output_file(tmp_path / "x.json") == tmp_path / "x.json"
    assert argcheck.existing_folder(tmp_path) == tmp_path
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(argcheck.SettingError, match="out must be an existing folder, got .* \\(nothing is there\\)"):
        argcheck.existing_folder(tmp_path / "nope", "out")
