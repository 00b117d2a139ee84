"""A Gradescope autograder for the course's notebooks: ``python -m labkit gradescope NOTEBOOK... --out ZIP``.

Why this exists: many courses grade through Gradescope, and labkit's notebooks could be autograded
with nbgrader only; an instructor would otherwise write Gradescope's ``setup.sh`` and
``run_autograder`` by hand. :func:`build_bundle` writes the zip Gradescope takes; :func:`grade` is
what its ``run_autograder`` runs for every submission.

How a submission is graded, and why so:

- **Tests come from the instructor's copy, and no submitted code runs beside them.** The notebook
  executed is the instructor notebook (in the bundle, never shown to students); every cell,
  checks and hidden tests included, is the instructor's, and each answer cell is the instructor's
  stub with the submitted cell's source (matched by nbgrader's ``grade_id``, else by the function
  it defines) bound apart: each call of a student's function runs it in a sealed child and the
  check judges what it returned (:mod:`labkit.course.isolation`), so a submission earns only
  what its functions return.
- **One Gradescope test per graded cell**, with the cell's nbgrader points and the check's own
  feedback (its exception's message) as ``output``. A grade cell's hidden tests
  (``### BEGIN HIDDEN TESTS`` ... ``### END HIDDEN TESTS``) run as a cell of their own and are a
  separate test with ``visibility: "after_published"``, whose output is one short line (passed, or
  the exception's type), never their source nor a traceback. As in nbgrader, a grade cell's points
  are earned when the whole cell passes: with hidden tests they are the hidden test's (which passes
  only when the visible part did too), and the visible part is a 0-point test that shows its feedback.
- **Every failure is a score and a message**, never a crashed grader: a missing notebook, one that
  does not parse, a renamed function, an answer that is not Python are 0 for that exercise with
  a message; a cell runs under a time limit (nbclient, ``interrupt_on_timeout``), and an answer that
  runs past it, ignores the interrupt or kills the kernel is graded as unanswered and the
  notebook is run again without it, so that the rest still counts. A guard around everything
  still writes ``results.json`` when the grader itself fails.
- **Grading never trains**: ``setup.sh`` runs each instructor notebook once when Gradescope builds
  the image, which fills the notebooks' cache (:mod:`labkit.course.cache`) under
  ``/autograder/source/cache``; every submission's kernel reads it.
- With a challenge suite in the bundle (:mod:`labkit.challenge`), a submitted ``.pt`` is graded on
  it too and its success rate goes to Gradescope's leaderboard.

Gradescope's own helper, ``gradescope-utils`` (``JSONTestRunner`` and its ``weight``,
``visibility``, ``number`` and ``hide_errors`` decorators), writes the results; what it cannot do
is here: it runs Python unittest methods, not notebook cells, so the cells are executed first and
each outcome is handed to it as a test that replays it; the challenge's tests and leaderboard are
merged in its ``post_processor``; results are written atomically, and the guard that writes them
when grading fails is by hand (the runner only writes what its tests produced).

The parts, one job each: :mod:`labkit.course.bundle` (the zip and its manifest),
:mod:`labkit.course.submission` (a submission's files and answers), :mod:`labkit.course.runner`
(cells run in a kernel, each an outcome), :mod:`labkit.course.results` (outcomes to Gradescope's
results JSON). This module grades with them: which answer an incident is blamed on, the rerun
without it, a notebook and a submission graded, the guard; and the command lines. The names this
module had before the split (:data:`__all__`) are importable from here still.
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
import time
import traceback
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import nbformat
from nbformat import NotebookNode

from labkit.argcheck import Parser, SettingError, check_paths, cli_int, existing_file, output_file, refuse
from labkit.atomic import write_text
from labkit.course.bundle import (BUNDLE_FORMAT, CACHE_DIR, DEFAULT_CELL_TIMEOUT_S, DEFAULT_TIME_LIMIT_S,
                                  GRADESCOPE_ROOT, MANIFEST_NAME, NOTEBOOKS_DIR, PROG, RUN_AUTOGRADER, SETUP_SH,
                                  SHIPPED_DATA, SUITE_NAME, VALID_NOTEBOOKS, BundleError, build_bundle, read_manifest)
from labkit.course.cache import CACHE_ENV
from labkit.course.cells import recorded_role
from labkit.course.execution import notebook_env
from labkit.course.isolation import require_sandbox
from labkit.course.nbgrader import AUTOGRADE_CELL_TIMEOUT_S
from labkit.course.results import (HIDDEN_VISIBILITY, MAX_OUTPUT_CHARS, Test, exercises_of, failed_tests,
                                   notebook_tests, redacted_lines, results_json, shown)
from labkit.course.runner import INCIDENTS, KERNEL_NAME, Settings, Step, plan
# Grading runs the kernel through these names (tests put a fake _execute here, to grade without kernels).
from labkit.course.runner import Outcome as _Outcome
from labkit.course.runner import execute as _execute
from labkit.course.submission import Answer, answer, find_notebook, read_cells, submitted_files

__all__ = [
    "BUNDLE_FORMAT",
    "MANIFEST_NAME",
    "SUITE_NAME",
    "NOTEBOOKS_DIR",
    "CACHE_DIR",
    "SHIPPED_DATA",
    "DEFAULT_CELL_TIMEOUT_S",
    "DEFAULT_TIME_LIMIT_S",
    "HIDDEN_VISIBILITY",
    "BundleError",
    "build_bundle",
    "grade",
    "fill_cache",
    "self_test",
    "main",
    "autograder_main",
]

#: Seconds a cell of an instructor notebook may take while ``setup.sh`` fills the cache (it trains there).
FILL_CELL_TIMEOUT_S = AUTOGRADE_CELL_TIMEOUT_S


# --------------------------------------------------------------------------- an incident: whose, and the rerun


def _culprit(steps: Sequence[Step], index: int, status: str, submitted: set[str]) -> str | None:
    """The submitted answer to blame for an incident at ``steps[index]``; None: no answer is to blame.

    The step's own answer (its answer cell, check or hidden test, or the cell that uses it); for a
    kernel that died or would not stop, else the last submitted answer before it. A cell that is
    only slow is no one's fault (a cold cache trains): it just scores what it scores.
    """
    grade_id = steps[index].grade_id
    for name in (grade_id, grade_id.removeprefix("test_"), grade_id.removeprefix("use_")):
        if name in submitted:
            return name
    if status == "timeout":
        return None
    before = [s.grade_id for s in steps[: index + 1] if s.kind == "answer" and s.grade_id in submitted]
    return before[-1] if before else None


def _incident_note(step: Step, status: str, cell_timeout_s: int, function: str) -> str:
    """Why an answer was taken out: what it did, and in which cell, in the student's words."""
    where = {"answer": "its answer cell", "visible": "its test", "hidden": "its hidden tests"}.get(
        step.kind, f"cell {step.cell + 1} of the notebook")
    what = {
        "timeout": f"it ran past the {cell_timeout_s} s a cell may take (does it loop forever?)",
        "stuck": f"it ran past the {cell_timeout_s} s a cell may take and did not stop when interrupted (does it "
                 "catch KeyboardInterrupt, e.g. with a bare `except:`?)",
        "dead": "the Python kernel died while it ran (os._exit, a crash in compiled code, or too much memory)",
    }[status]
    return (f"your {function} was stopped in {where}: {what}. It is graded as unanswered, and the notebook was "
            "run again with labkit's own version of it in its place")


def _run(nb: NotebookNode, answers: dict[str, Answer], cwd: Path,
         settings: Settings) -> tuple[list[Step], list[_Outcome]]:
    """Run the notebook; an answer that causes an incident is noted in ``answers``, stubbed, and the notebook rerun."""
    while True:
        steps = plan(nb, answers)
        submitted = {gid for gid, given in answers.items() if given.code is not None}
        outcomes = _execute(steps, cwd, settings, lambda i, status: _culprit(steps, i, status, submitted) is not None)
        incident = next((i for i, o in enumerate(outcomes) if o.status in INCIDENTS
                         and _culprit(steps, i, o.status, submitted) is not None), None)
        if incident is None or time.monotonic() >= settings.deadline:
            return steps, outcomes
        culprit = _culprit(steps, incident, outcomes[incident].status, submitted)
        answers[culprit].notes.append(_incident_note(steps[incident], outcomes[incident].status,
                                                     settings.cell_timeout_s, culprit))
        answers[culprit].code = None


# --------------------------------------------------------------------------- a submission


def _grade_notebook(path: Path, number: int, submission: Path, files: Sequence[Path], only_notebook: bool,
                    settings: Settings) -> tuple[list[Test], list[str]]:
    """The tests of one bundled notebook for this submission, and lines for the overall output."""
    nb = nbformat.read(path, as_version=4)
    label, exercises = path.stem, exercises_of(nb)
    found, line = find_notebook(path.name, files, submission, only_notebook)
    if found is None:
        return failed_tests(label, number, exercises, line), [line]
    try:
        submitted = read_cells(found)
    except ValueError as error:
        why = (f"{found.name} could not be read as a notebook ({error}): is it the .ipynb file Jupyter saved? "
               "Every exercise of it scores 0")
        return failed_tests(label, number, exercises, why), [line, why]
    answers = {str(recorded_role(c).get("grade_id")): answer(str(recorded_role(c).get("grade_id")), c.source, submitted)
               for c in nb.cells if c.cell_type == "code" and recorded_role(c).get("solution")}
    try:
        steps, outcomes = _run(nb, answers, path.parent, settings)
    except Exception as error:  # the kernel did not start, or nbclient failed: the grader's trouble, not the answers'
        traceback.print_exc()
        why = f"the autograder could not run {path.name} ({type(error).__name__}); your instructor can see why in its log"
        return failed_tests(label, number, exercises, why), [line, why]
    lines = [line]
    if any(o.status == "not run" for o in outcomes) and settings.deadline - time.monotonic() < 1:
        lines.append(f"{path.name}: the autograder's time limit was reached; cells not run score 0")
    return notebook_tests(label, number, exercises, steps, outcomes, answers, settings.cell_timeout_s), lines


def _challenge(source: Path, suite_name: str, submission: Path,
               files: Sequence[Path]) -> tuple[list[dict], list[dict], str]:
    """Gradescope tests, leaderboard and output of the submitted checkpoint on the bundle's suite."""
    # torch only for the challenge: a notebook-only bundle never loads it
    from labkit.challenge import challenge, gradescope_results, read_suite

    suite = read_suite(source / suite_name)
    checkpoints = [p for p in files if p.suffix.lower() == ".pt"]
    if not checkpoints:
        why = ("no checkpoint (.pt) in your submission: send the best.pt that `python -m labkit train` wrote "
               "to be graded on the challenge")
        return [{"name": "challenge: checkpoint", "score": 0.0, "max_score": suite.points, "status": "failed",
                 "output": why, "visibility": "visible"}], [], why
    chosen = checkpoints[0]
    note = "" if len(checkpoints) == 1 else (f"several checkpoints ({', '.join(p.name for p in checkpoints)}): "
                                             f"{chosen.name} is graded; send one\n")
    results = gradescope_results(challenge(chosen, suite))
    tests = [{**t, "name": f"challenge: {t['name']}", "visibility": "visible"} for t in results["tests"]]
    said = f"challenge ({chosen.relative_to(submission).as_posix()}):\n{note}{results['output']}"
    return tests, results.get("leaderboard", []), said


def _grade(root: Path, submission: Path, cell_timeout_s: int | None, time_limit_s: int | None) -> dict[str, Any]:
    start = time.monotonic()
    require_sandbox()  # no grading that a submission could talk into a pass
    source = root / "source"
    manifest = read_manifest(source)
    cell_timeout = int(cell_timeout_s or manifest.get("cell_timeout_s") or DEFAULT_CELL_TIMEOUT_S)
    time_limit = int(time_limit_s or manifest.get("time_limit_s") or DEFAULT_TIME_LIMIT_S)
    env = notebook_env()
    cache = source / str(manifest.get("cache") or CACHE_DIR)
    if cache.is_dir():  # the cache setup.sh filled; without one (a test), the kernels' own cache
        env[CACHE_ENV] = str(cache.resolve())
    settings = Settings(env, cell_timeout, start + time_limit)
    files = submitted_files(submission)
    names = [str(n) for n in manifest["notebooks"]]
    tests: list[Test] = []
    lines: list[str] = []
    hidden: set[str] = set()
    for number, name in enumerate(names, start=1):
        path = source / NOTEBOOKS_DIR / name
        nb = nbformat.read(path, as_version=4)  # the bundle's own: unreadable, it is no bundle to grade with
        hidden |= redacted_lines(nb)
        try:
            graded, said = _grade_notebook(path, number, submission, files, len(names) == 1, settings)
        except Exception as error:  # this notebook's grading failed: the others are still graded
            traceback.print_exc()
            why = f"{name}: the autograder failed on it ({type(error).__name__}); your instructor can see why in its log"
            graded, said = failed_tests(path.stem, number, exercises_of(nb), why), [why]
        tests += graded
        lines += said
    extra: list[dict] = []
    leaderboard: list[dict] = []
    if manifest.get("suite"):
        try:
            extra, leaderboard, said = _challenge(source, str(manifest["suite"]), submission, files)
        except Exception as error:  # the challenge's grading failed: the notebooks' scores still count
            traceback.print_exc()
            extra, said = [], (f"challenge: the autograder failed on it ({type(error).__name__}); your instructor "
                               "can see why in its log")
        lines.append(said)
    tests = [Test(t.name, t.max_score, t.passed, shown(t.output, hidden), t.hidden, t.number) for t in tests]
    return results_json(tests, extra, leaderboard, shown("\n".join(lines), hidden), time.monotonic() - start)


def grade(root: str | os.PathLike = GRADESCOPE_ROOT, *, submission: str | os.PathLike | None = None,
          results: str | os.PathLike | None = None, cell_timeout_s: int | None = None,
          time_limit_s: int | None = None) -> dict[str, Any]:
    """Grade ``root/submission`` with the bundle in ``root/source``; write and return ``root/results/results.json``.

    What ``run_autograder`` runs. ``submission`` and ``results`` (a file) default to Gradescope's
    places; the time limits to the bundle's. Never raises for anything a submission holds: a
    failure of the grader itself is still a results file (score 0, and the reason; the traceback
    goes to stdout, which Gradescope shows the instructor only).
    """
    root = Path(root)
    target = Path(results) if results is not None else root / "results" / "results.json"
    start = time.monotonic()
    try:
        data = _grade(root, Path(submission) if submission is not None else root / "submission", cell_timeout_s,
                      time_limit_s)
    except Exception as error:  # the grader's own failure: still a result, and the reason in the log
        traceback.print_exc()
        said = " ".join(str(error).split())[:MAX_OUTPUT_CHARS]
        data = {"score": 0.0, "execution_time": round(time.monotonic() - start), "tests": [],
                "output": f"The autograder failed ({type(error).__name__}: {said}); your instructor can see why in "
                          "its log."}
    target.parent.mkdir(parents=True, exist_ok=True)
    write_text(target, json.dumps(data, indent=1, ensure_ascii=False) + "\n")
    for test in data.get("tests", []):  # the instructor's log (Gradescope's stdout)
        print(f"{test.get('score', 0):>6g} / {test.get('max_score', 0):<4g} {test.get('status', ''):<6} "
              f"{test.get('visibility', 'visible'):<15} {test.get('name', '')}")
    print(f"score: {data.get('score', 0):g}")
    return data


# --------------------------------------------------------------------------- setup: the cache, a self-test


def fill_cache(root: str | os.PathLike = GRADESCOPE_ROOT) -> None:
    """Run every bundled instructor notebook once, so that the notebooks' cache holds what they make.

    ``setup.sh`` runs it with ``$LABKIT_NOTEBOOK_CACHE`` in the bundle (``root/source/cache``): the
    demonstrations and trained policies then ship in the image. A cell that fails raises
    (nbclient's error names it), so that a broken bundle fails Gradescope's image build, not grading.
    """
    # nbclient runs the kernels; only executing notebooks needs it
    from nbclient import NotebookClient

    source = Path(root) / "source"
    env = notebook_env()
    env.setdefault(CACHE_ENV, str((source / CACHE_DIR).resolve()))
    for name in read_manifest(source)["notebooks"]:
        path = source / NOTEBOOKS_DIR / str(name)
        start = time.monotonic()
        client = NotebookClient(nbformat.read(path, as_version=4), timeout=FILL_CELL_TIMEOUT_S, kernel_name=KERNEL_NAME,
                                record_timing=False, store_widget_state=False,
                                resources={"metadata": {"path": str(path.parent)}})
        client.execute(env=env)
        print(f"ran {path.name} in {time.monotonic() - start:.0f} s (cache: {env[CACHE_ENV]})", flush=True)


def self_test(root: str | os.PathLike = GRADESCOPE_ROOT) -> bool:
    """Grade the instructor's own notebooks as a submission: True when every test passes (a check of the image)."""
    source = Path(root) / "source"
    with tempfile.TemporaryDirectory() as tmp:
        data = grade(root, submission=source / NOTEBOOKS_DIR, results=Path(tmp) / "results.json")
    failed = [t["name"] for t in data.get("tests", []) if t.get("status") == "failed"
              and not t["name"].startswith("challenge:")]
    if failed or not data.get("tests"):
        print(f"self-test failed: the instructor's answers fail {', '.join(failed) or 'everything'}")
        print(data.get("output", ""))
        return False
    print(f"self-test passed: the instructor's answers pass all {len(data['tests'])} tests")
    return True


# --------------------------------------------------------------------------- command line


def main(argv: list[str] | None = None) -> int:
    """``python -m labkit gradescope NOTEBOOK... --out autograder.zip``: write the autograder bundle."""
    parser = Parser(prog=PROG, description="Write a Gradescope autograder zip for instructor notebooks "
                    "(solutions/NN_*.ipynb): upload it as the assignment's autograder. With --suite, a submitted "
                    "checkpoint (.pt) is graded on that challenge suite as well.")
    parser.add_argument("notebooks", nargs="*", metavar="NOTEBOOK",
                        help="instructor notebooks, e.g. solutions/01_*.ipynb")
    parser.add_argument("--out", required=True, help="the zip to write, e.g. autograder.zip")
    parser.add_argument("--suite",
                        help="a challenge suite (`python -m labkit challenge --make-suite`; kept from students)")
    parser.add_argument("--cell-timeout", type=cli_int(1), default=DEFAULT_CELL_TIMEOUT_S, metavar="S",
                        help="seconds a cell may run when grading (default: %(default)s)")
    parser.add_argument("--time-limit", type=cli_int(1), default=DEFAULT_TIME_LIMIT_S, metavar="S",
                        help="seconds a whole submission may take; keep it under the assignment's autograder "
                             "timeout in Gradescope (default: %(default)s)")
    args = parser.parse_args(argv)
    check_paths(parser, args, out=output_file, suite=existing_file)
    for k, notebook in enumerate(args.notebooks):  # positional: check_paths would name it --notebooks
        try:
            args.notebooks[k] = existing_file(notebook, "")
        except SettingError as error:
            parser.error(f"argument NOTEBOOK: {error}")
    if args.out.suffix.lower() != ".zip":
        parser.error(f"argument --out: must be a file ending in .zip (Gradescope takes a zip), got {str(args.out)!r}")
    if not args.notebooks and args.suite is None:
        parser.error(f"give at least one notebook ({VALID_NOTEBOOKS}), or a --suite")
    if args.cell_timeout > args.time_limit:
        parser.error(f"argument --cell-timeout: must be at most --time-limit ({args.time_limit}), "
                     f"got {args.cell_timeout}")
    try:
        out = build_bundle(args.notebooks, args.out, args.suite, cell_timeout_s=args.cell_timeout,
                           time_limit_s=args.time_limit)
    except ValueError as error:  # BundleError, SuiteError: the message says what is valid
        return refuse(error)
    names = ", ".join(p.name for p in args.notebooks) or "no notebook"
    print(f"{out}: Gradescope autograder for {names}" + (f" and the challenge suite {args.suite}" if args.suite else "")
          + f", {out.stat().st_size / 2**20:.1f} MiB; upload it as the assignment's autograder (Gradescope runs "
          "setup.sh once, which fills the notebooks' cache)")
    return 0


def autograder_main(argv: list[str] | None = None) -> int:
    """``python -m labkit.course.gradescope grade|fill-cache|self-test --root R``: what the bundle's scripts run."""
    parser = Parser(prog="python -m labkit.course.gradescope",
                    description="Inside a Gradescope autograder (see `python -m labkit gradescope`): grade a "
                                "submission, fill the notebooks' cache, or grade the instructor's own answers.")
    parser.add_argument("action", choices=["grade", "fill-cache", "self-test"])
    parser.add_argument("--root", type=Path, default=Path(GRADESCOPE_ROOT),
                        help="the folder holding source/, submission/ and results/ (default: %(default)s)")
    args = parser.parse_args(argv)
    if args.action == "grade":
        grade(args.root)
        return 0
    if args.action == "fill-cache":
        fill_cache(args.root)
        return 0
    return 0 if self_test(args.root) else 1


if __name__ == "__main__":
    sys.exit(autograder_main())
