"""Autograde a synthetic class with the real nbgrader; time, disk, re-training, scores, feedback.

Why: an instructor of about 100 students needs to know, before the deadline, how long nbgrader
takes to grade each notebook, how much disk a graded submission leaves, whether grading trains
notebooks 04-06's policies again (it must reuse the warm notebook cache), whether an answer that
loops forever or raises is stopped and scored, and whether the feedback students get shows the
hidden tests (nbgrader shows them by design: nbgrader#917, #1363).

How: a course directory in a temporary folder, one assignment per notebook of ``solutions/`` (with
the nbgrader metadata ``python -m labkit notebooks`` writes), ``nbgrader_config.py`` calling
``labkit.course.coursekit.configure_nbgrader`` and then setting the per-cell timeout
(``Execute.timeout``, nbgrader's ExecutePreprocessor), ``nbgrader generate_assignment``. Student
``i`` submits every notebook, as kind ``KINDS[i % 5]``: the instructor's answers; the untouched
student copy; the first answer only; every answer but the first, which loops forever; every
answer but the first, which raises.

Parallel grading: nbgrader grades one submission after another (nbgrader#174, open since 2015).
Here each submission is its own ``nbgrader autograde NN --student S`` process, ``--workers`` at a
time, all on the course's one SQLite gradebook. A submission's database work is a few short
transactions (the student, the submission, its grades) between seconds of kernel work; SQLite
serialises writers, and Python's sqlite3 waits up to 5 s for a lock, so processes do not collide
in practice (8 processes writing 200 submissions back to back, no kernels at all, saw no lock).
A process that still fails with "database is locked" runs again (counted: ``lock retries``).
Separate gradebooks merged afterwards (nbgrader#174's other workaround) are not needed.

Re-training: the notebook cache (``$LABKIT_NOTEBOOK_CACHE``, else ``data/cache/``) is listed before
and after grading, every file with its size and modification time; any file added or rewritten
means grading collected or trained (a demonstrations folder's ``meta.json`` is left out: every
cache hit rewrites it with the same content). The graded notebooks are searched too, for
``cache.cached_train``'s ``training <folder>`` note and for ``collect_demos``'s new attempts.

Printed: time per submission per notebook (median, max: the ``nbgrader autograde`` process, kernel
start included, with ``--workers`` running at once), disk per submission (the autograded folder),
the slowest cell, cells stopped by the timeout, each kind's score against what it should get, the
time one student's submission of all notebooks takes, whether anything was trained, and whether
a feedback (``nbgrader generate_feedback``) shows a line of a hidden test. ``--json PATH`` writes
the same as JSON.

Usage::

    python benchmarks/nbgrader_class.py [--submissions N] [--notebooks NN ...] [--workers W]
        [--cell-timeout S] [--json PATH] [--keep DIR]

Kernels run in ``coursekit.notebook_env()`` (two threads each): with W workers on W cores, set
``LABKIT_NOTEBOOK_THREADS=1``. Grade with a warm cache (run ``python -m labkit notebooks
--execute`` first), or notebooks 04-06 train, and stop at the cell timeout.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from collections import Counter
from concurrent.futures import ThreadPoolExecutor
from datetime import datetime
from pathlib import Path
from typing import Any

import nbformat

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))  # this checkout's labkit, as the kernels get it

from labkit.argcheck import Parser, check_paths, cli_int, output_file, output_folder  # noqa: E402
from labkit.atomic import write_text  # noqa: E402
from labkit.course import cache, coursekit  # noqa: E402

COURSE_ID = "labkit"
#: The kinds of synthetic submission, in the order students cycle through them.
KINDS = ("instructor", "untouched", "partial", "loops", "raises")
#: Seconds a cell may run before nbgrader interrupts the kernel: warm-cache notebooks run whole in
#: under 30 s (docs/instructors.md), so only a loop reaches it. The course's own limit
#: (``coursekit.AUTOGRADE_CELL_TIMEOUT_S``) is 600 s, long enough for a cell that trains.
DEFAULT_CELL_TIMEOUT_S = 60
#: Runs of one autograde process that failed on a locked gradebook, before it counts as failed.
LOCK_ATTEMPTS = 4
#: Seconds before the k-th rerun of a process that found the gradebook locked: k times this.
LOCK_BACKOFF_S = 2.0
#: Seconds one autograde process may take in all before it is stopped (a kernel stuck in C code).
PROCESS_TIMEOUT_S = 3600
#: What nbgrader 0.9.6 logs, as errors, when a cell reaches the timeout (it interrupts and goes on).
TIMEOUT_LOG = "Timeout waiting for execute reply"
INTERRUPT_LOG = "Interrupting kernel"
LOCKED_LOG = "database is locked"
#: The goal of issue 26 for one student's submission of all notebooks, in seconds.
GOAL_ALL_NOTEBOOKS_S = 180
BYTES_PER_MIB = 2**20
#: The answer that never returns and the one that raises, in place of the first exercise's stub.
LOOP_LINES = ("while True:  # an answer that never returns", "    pass")
RAISE_LINES = ('raise RuntimeError("a bug in this answer")',)
STUB = "raise NotImplementedError("
CONFIG = """\
from labkit.course.coursekit import configure_nbgrader

c = get_config()
c.CourseDirectory.root = {root!r}
c.CourseDirectory.course_id = {course_id!r}
c.CourseDirectory.db_url = {db_url!r}
configure_nbgrader(c)
c.Execute.timeout = {timeout_s}  # this benchmark's per-cell limit, s
"""


# --------------------------------------------------------------------------- the course


def nbgrader_env() -> dict[str, str]:
    """The kernels' environment, with this checkout's labkit first and ``alembic`` (next to Python) on PATH."""
    env = coursekit.notebook_env()
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")])
    env["PATH"] = os.pathsep.join([str(Path(sys.executable).parent), env.get("PATH", "")])
    return env


def run_nbgrader(root: Path, env: dict[str, str], *args: str) -> tuple[int, str, float]:
    """``nbgrader ARGS`` in the course directory: exit status, log, wall seconds."""
    started = time.perf_counter()
    try:
        done = subprocess.run([sys.executable, "-m", "nbgrader", *args], cwd=root, env=env,
                              capture_output=True, text=True, timeout=PROCESS_TIMEOUT_S)
        code, log = done.returncode, done.stdout + done.stderr
    except subprocess.TimeoutExpired as error:
        code, log = -1, f"stopped after {PROCESS_TIMEOUT_S} s\n{error.stdout or ''}{error.stderr or ''}"
    return code, log, time.perf_counter() - started


def errors_in(log: str) -> list[str]:
    """nbgrader's ERROR lines, but for a cell's timeout (expected: the looping answer)."""
    return [line for line in log.splitlines()
            if "| ERROR]" in line and TIMEOUT_LOG not in line and INTERRUPT_LOG not in line]


def make_course(root: Path, notebooks: list[Path], cell_timeout_s: int) -> None:
    """The course directory: config, one ``source/NN/NN.ipynb`` per notebook, with nbgrader's metadata."""
    db_url = f"sqlite:///{root / 'gradebook.db'}"
    write_text(root / "nbgrader_config.py", CONFIG.format(root=str(root), course_id=COURSE_ID, db_url=db_url,
                                                          timeout_s=cell_timeout_s))
    for path in notebooks:
        nb = nbformat.read(path, as_version=4)
        coursekit.add_nbgrader_metadata(nb)
        (root / "source" / path.stem).mkdir(parents=True)
        nbformat.write(nb, root / "source" / path.stem / path.name)


def _replace_stubs(source: str, lines: tuple[str, ...]) -> str:
    """A student copy's answer cell with each ``raise NotImplementedError(...)`` stub replaced by ``lines``."""
    out = []
    for line in source.split("\n"):
        if line.strip().startswith(STUB):
            indent = line[: len(line) - len(line.lstrip())]
            out.extend(indent + new for new in lines)
        else:
            out.append(line)
    return "\n".join(out)


def submission(kind: str, instructor: nbformat.NotebookNode, release: nbformat.NotebookNode) -> nbformat.NotebookNode:
    """The notebook a student of ``kind`` hands in: nbgrader's release with answer cells filled in."""
    answers = coursekit.answer_sources(instructor)
    first = next(iter(answers))
    filled = {"instructor": answers, "untouched": {}, "partial": {first: answers[first]}}.get(kind)
    nb = nbformat.from_dict(json.loads(json.dumps(release)))  # a deep copy
    for cell in nb.cells:
        grade_id = cell.metadata.get("nbgrader", {}).get("grade_id")
        if grade_id not in answers:
            continue
        if filled is not None:
            cell.source = filled.get(grade_id, cell.source)
        elif grade_id == first:  # loops or raises: the first answer is the broken one
            cell.source = _replace_stubs(cell.source, LOOP_LINES if kind == "loops" else RAISE_LINES)
        else:
            cell.source = answers[grade_id]
    return nb


def expected_scores(kind: str, instructor: nbformat.NotebookNode) -> dict[str, float]:
    """grade_id: the points ``kind`` should get (its first exercise's test is ``test_<first answer>``)."""
    tests = coursekit.points_of_tests(instructor)
    first_test = f"test_{next(iter(coursekit.answer_sources(instructor)))}"
    if kind == "instructor":
        return dict(tests)
    if kind == "untouched":
        return dict.fromkeys(tests, 0)
    if kind == "partial":
        return {name: points if name == first_test else 0 for name, points in tests.items()}
    return {name: 0 if name == first_test else points for name, points in tests.items()}


def student_id(index: int) -> str:
    return f"s{index:03d}_{KINDS[index % len(KINDS)]}"


# --------------------------------------------------------------------------- measuring


def folder_bytes(folder: Path) -> int:
    return sum(path.stat().st_size for path in folder.rglob("*") if path.is_file()) if folder.exists() else 0


def cache_files(folder: Path) -> dict[str, tuple[int, int]]:
    """Every file of the notebook cache but a demonstrations folder's ``meta.json``: size, mtime (ns)."""
    if not folder.exists():
        return {}
    return {str(path.relative_to(folder)): (path.stat().st_size, path.stat().st_mtime_ns)
            for path in sorted(folder.rglob("*"))
            if path.is_file() and not (path.name == "meta.json" and path.parent.name.startswith("demos-"))}


def _seconds(stamp: str) -> float:
    return datetime.fromisoformat(stamp.replace("Z", "+00:00")).timestamp()


def graded_notebook_facts(path: Path) -> dict[str, Any]:
    """From an autograded notebook: its slowest cell (s), and whether it trained or collected."""
    facts = {"slowest_cell_s": 0.0, "training_notes": 0, "new_demo_attempts": 0}
    if not path.exists():
        return facts
    nb = nbformat.read(path, as_version=4)
    for cell in nb.cells:
        timing = cell.metadata.get("execution", {})
        if "iopub.execute_input" in timing and "shell.execute_reply" in timing:
            took = _seconds(timing["shell.execute_reply"]) - _seconds(timing["iopub.execute_input"])
            facts["slowest_cell_s"] = max(facts["slowest_cell_s"], took)
        for output in cell.get("outputs", []):
            text = output.get("text", "") if output.get("output_type") == "stream" else ""
            facts["training_notes"] += len(re.findall(r"^training ", text, re.MULTILINE))
            facts["new_demo_attempts"] += sum(int(n) for n in re.findall(r"this run: (\d+) new attempt", text))
    return facts


def autograde(root: Path, env: dict[str, str], assignment: str, student: str) -> dict[str, Any]:
    """One submission, by its own ``nbgrader autograde`` process; rerun while the gradebook is locked."""
    retries = 0
    while True:
        code, log, wall_s = run_nbgrader(root, env, "autograde", assignment, f"--student={student}", "--force")
        if LOCKED_LOG in log and retries + 1 < LOCK_ATTEMPTS:
            retries += 1
            time.sleep(LOCK_BACKOFF_S * retries)
            continue
        break
    graded = root / "autograded" / student / assignment
    return {"assignment": assignment, "student": student, "kind": student.split("_", 1)[1], "seconds": wall_s,
            "exit": code, "lock_retries": retries, "timeouts": log.count(TIMEOUT_LOG),
            "errors": errors_in(log)[:3] + ([log[-2000:]] if code else []), "bytes": folder_bytes(graded),
            **graded_notebook_facts(graded / f"{assignment}.ipynb")}


def scores_of(root: Path, results: list[dict[str, Any]]) -> None:
    """Add each result's scores (grade_id: score) from the gradebook, in place."""
    from nbgrader.api import Gradebook, MissingEntry

    with Gradebook(f"sqlite:///{root / 'gradebook.db'}", COURSE_ID) as gb:
        for result in results:
            try:
                notebook = gb.find_submission_notebook(result["assignment"], result["assignment"], result["student"])
                result["scores"] = {grade.name: grade.score for grade in notebook.grades}
            except MissingEntry:
                result["scores"] = None


def feedback_leaks(root: Path, assignment: str, students: list[str]) -> dict[str, Any]:
    """Which students' feedback of ``assignment`` shows a line of its hidden tests."""
    hidden = coursekit.hidden_test_lines(nbformat.read(root / "source" / assignment / f"{assignment}.ipynb", as_version=4))
    leaking, missing = [], []
    for student in students:
        page = root / "feedback" / student / assignment / f"{assignment}.html"
        if not page.exists():
            missing.append(student)
            continue
        text = coursekit.feedback_text(page)
        if any(line in text for line in hidden):
            leaking.append(student)
    return {"hidden_lines": len(hidden), "leaking": leaking, "missing": missing}


# --------------------------------------------------------------------------- the run


def median_max(values: list[float]) -> tuple[float, float]:
    return (statistics.median(values), max(values)) if values else (0.0, 0.0)


def grade_class(root: Path, notebooks: list[Path], submissions: int, workers: int, cell_timeout_s: int) -> dict[str, Any]:
    """Build the course in ``root``, grade it, and return the summary (see the module's docstring)."""
    env = nbgrader_env()
    make_course(root, notebooks, cell_timeout_s)
    code, log, generate_s = run_nbgrader(root, env, "generate_assignment", "*", "--force")
    if code or errors_in(log):
        raise RuntimeError(f"nbgrader generate_assignment failed:\n{log[-4000:]}")
    names = [path.stem for path in notebooks]
    students = [student_id(i) for i in range(submissions)]
    for name in names:
        instructor = nbformat.read(root / "source" / name / f"{name}.ipynb", as_version=4)
        release = nbformat.read(root / "release" / name / f"{name}.ipynb", as_version=4)
        for student in students:
            folder = root / "submitted" / student / name
            folder.mkdir(parents=True)
            nbformat.write(submission(student.split("_", 1)[1], instructor, release), folder / f"{name}.ipynb")

    cache_folder = cache.cache_dir()
    before = cache_files(cache_folder)
    jobs = [(name, student) for student in students for name in names]  # a student's notebooks together
    started = time.perf_counter()
    with ThreadPoolExecutor(workers) as pool:
        results = list(pool.map(lambda job: autograde(root, env, *job), jobs))
    grading_s = time.perf_counter() - started
    after = cache_files(cache_folder)
    scores_of(root, results)

    started = time.perf_counter()
    with ThreadPoolExecutor(workers) as pool:
        feedback_runs = list(pool.map(lambda name: run_nbgrader(root, env, "generate_feedback", name, "--force"), names))
    feedback_s = time.perf_counter() - started
    feedback = {name: {**feedback_leaks(root, name, students), "errors": errors_in(run[1])[:3]}
                for name, run in zip(names, feedback_runs)}

    per_notebook = {}
    for name in names:
        mine = [r for r in results if r["assignment"] == name]
        instructor = nbformat.read(root / "source" / name / f"{name}.ipynb", as_version=4)
        seconds = [r["seconds"] for r in mine]
        kinds = {}
        for kind in KINDS:
            of_kind = [r for r in mine if r["kind"] == kind]
            if not of_kind:
                continue
            expected = expected_scores(kind, instructor)
            kinds[kind] = {"expected": sum(expected.values()), "max": sum(coursekit.points_of_tests(instructor).values()),
                           "got": dict(Counter(f"{sum(r['scores'].values()):g}" if r["scores"] is not None
                                               else "none" for r in of_kind)),
                           "unexpected": [r["student"] for r in of_kind if r["scores"] != expected],
                           "median_s": statistics.median(r["seconds"] for r in of_kind)}
        per_notebook[name] = {
            "submissions": len(mine), "median_s": median_max(seconds)[0], "max_s": median_max(seconds)[1],
            "median_mib": statistics.median(r["bytes"] for r in mine) / BYTES_PER_MIB,
            "max_mib": max(r["bytes"] for r in mine) / BYTES_PER_MIB,
            "slowest_cell_s": max(r["slowest_cell_s"] for r in mine),
            "timeouts": sum(r["timeouts"] for r in mine), "lock_retries": sum(r["lock_retries"] for r in mine),
            "failed": [r["student"] for r in mine if r["exit"] or r["errors"]],
            "training_notes": sum(r["training_notes"] for r in mine),
            "new_demo_attempts": sum(r["new_demo_attempts"] for r in mine),
            "kinds": kinds, "feedback": feedback[name],
        }
    per_student = {student: {"seconds": sum(r["seconds"] for r in results if r["student"] == student),
                             "disk_mib": folder_bytes(root / "autograded" / student) / BYTES_PER_MIB}
                   for student in students}
    changed = sorted(set(before) ^ set(after) | {k for k in set(before) & set(after) if before[k] != after[k]})
    return {
        "notebooks": names, "submissions": submissions, "workers": workers, "cpus": os.cpu_count(),
        "cell_timeout_s": cell_timeout_s, "nbgrader_threads": coursekit.notebook_threads(os.environ),
        "cache": {"folder": str(cache_folder), "training_runs_before": len({k.split("/")[0] for k in before
                                                                            if k.startswith("train-")}),
                  "files_added_or_rewritten": changed[:20], "files_changed": len(changed)},
        "generate_assignment_s": generate_s, "grading_wall_s": grading_s, "feedback_wall_s": feedback_s,
        "per_notebook": per_notebook, "per_student": per_student,
        "failures": [{k: r[k] for k in ("assignment", "student", "exit", "errors")}
                     for r in results if r["exit"] or r["errors"]],
    }


def report(summary: dict[str, Any]) -> None:
    """The summary as tables on stdout."""
    s = summary
    print(f"nbgrader at class scale: {s['submissions']} submissions of each of {len(s['notebooks'])} notebook(s), "
          f"{s['workers']} autograde processes at a time on {s['cpus']} CPUs, kernels of "
          f"{s['nbgrader_threads']} thread(s), cell timeout {s['cell_timeout_s']} s")
    print(f"notebook cache {s['cache']['folder']}: {s['cache']['training_runs_before']} training runs before grading")
    print(f"generate_assignment {s['generate_assignment_s']:.0f} s; grading {s['grading_wall_s']:.0f} s wall; "
          f"feedback {s['feedback_wall_s']:.0f} s wall\n")
    print("(a cell stopped by the timeout counts as the slowest cell, at the timeout)")
    print(f"{'notebook':28s} {'subs':>4s} {'median s':>8s} {'max s':>6s} {'MiB/sub':>7s} {'max MiB':>7s} "
          f"{'slowest cell s':>14s} {'timeouts':>8s} {'lock retries':>12s} {'failed':>6s}")
    for name, n in s["per_notebook"].items():
        print(f"{name:28s} {n['submissions']:4d} {n['median_s']:8.1f} {n['max_s']:6.1f} {n['median_mib']:7.2f} "
              f"{n['max_mib']:7.2f} {n['slowest_cell_s']:14.1f} {n['timeouts']:8d} {n['lock_retries']:12d} "
              f"{len(n['failed']):6d}")
    print("\nscores (points got, by how many submissions; expected / max), median seconds per kind:")
    for name, n in s["per_notebook"].items():
        cells = []
        for kind, k in n["kinds"].items():
            got = ", ".join(score + (f" x{count}" if count > 1 else "") for score, count in sorted(k["got"].items()))
            flag = "" if not k["unexpected"] else f" UNEXPECTED: {', '.join(k['unexpected'][:3])}"
            cells.append(f"{kind} {got} ({k['expected']:g}/{k['max']:g}, {k['median_s']:.0f} s){flag}")
        print(f"  {name}: " + "; ".join(cells))
    print("\none student's submission of all these notebooks (sum of its autograde times, disk of its autograded folder):")
    firsts = {}
    for student, t in s["per_student"].items():
        firsts.setdefault(student.split("_", 1)[1], (student, t))
    for kind, (student, t) in firsts.items():
        print(f"  {student:18s} {t['seconds']:7.0f} s {t['disk_mib']:8.2f} MiB")
    goal = firsts.get("instructor")
    if goal:
        print(f"  the goal, {GOAL_ALL_NOTEBOOKS_S} s for all notebooks (instructor's answers): "
              f"{'met' if goal[1]['seconds'] <= GOAL_ALL_NOTEBOOKS_S else 'NOT met'} for the "
              f"{len(s['notebooks'])} notebook(s) graded here")
    trained = sum(n["training_notes"] for n in s["per_notebook"].values())
    collected = sum(n["new_demo_attempts"] for n in s["per_notebook"].values())
    print(f"\nre-trained while grading: {'YES' if trained or s['cache']['files_changed'] else 'no'} "
          f"({s['cache']['files_changed']} cache files added or rewritten, {trained} 'training' notes)")
    # a notebook whose lesson is collecting (03 rolls out its own demonstrations into the
    # submission's folder, not the cache) collects on every run, as in class: not a re-training
    collecting = {name: n["new_demo_attempts"] for name, n in s["per_notebook"].items() if n["new_demo_attempts"]}
    print(f"demonstration attempts the graded notebooks rolled out themselves: {collected}"
          + (f" ({', '.join(f'{name}: {k}' for name, k in collecting.items())})" if collecting else ""))
    for path in s["cache"]["files_added_or_rewritten"]:
        print(f"  {path}")
    leaks = {name: n["feedback"] for name, n in s["per_notebook"].items()}
    leaking = sum(len(f["leaking"]) for f in leaks.values())
    print(f"feedback shows a hidden test's source: {'YES' if leaking else 'no'} ({leaking} of "
          f"{sum(n['submissions'] for n in s['per_notebook'].values())} feedback pages; "
          f"{sum(len(f['missing']) for f in leaks.values())} missing)")
    for name, f in leaks.items():
        if f["leaking"] or f["errors"]:
            print(f"  {name}: {len(f['leaking'])} page(s) show a line of its hidden tests ({f['hidden_lines']} to look for)"
                  + (f"; generate_feedback logged {f['errors']}" if f["errors"] else ""))
    for failure in s["failures"][:10]:
        print(f"FAILED {failure['assignment']} {failure['student']} (exit {failure['exit']}): "
              + " | ".join(line.strip()[-300:] for line in failure["errors"]))


def main(argv: list[str] | None = None) -> int:
    parser = Parser(prog="python benchmarks/nbgrader_class.py",
                    description="Autograde N synthetic submissions of every notebook with nbgrader, in parallel.")
    parser.add_argument("--submissions", type=cli_int(1), default=len(KINDS), metavar="N",
                        help="students, each submitting every notebook (default: %(default)s, one of each kind)")
    parser.add_argument("--notebooks", nargs="+", metavar="NN", help="notebooks by number (default: all)")
    parser.add_argument("--workers", type=cli_int(1, 256), default=2, metavar="W",
                        help="autograde processes at a time (default: %(default)s)")
    parser.add_argument("--cell-timeout", type=cli_int(1), default=DEFAULT_CELL_TIMEOUT_S, metavar="S",
                        help="seconds a cell may run before nbgrader interrupts it (default: %(default)s)")
    parser.add_argument("--json", metavar="PATH", help="also write the summary here, as JSON")
    parser.add_argument("--keep", metavar="DIR", help="build the course in this new folder and keep it")
    args = parser.parse_args(argv)
    check_paths(parser, args, json=output_file, keep=output_folder)
    solutions = sorted((REPO / "solutions").glob(coursekit.NOTEBOOK_PATTERN))
    notebooks = [path for path in solutions if not args.notebooks or path.name[:2] in args.notebooks]
    unknown = sorted(set(args.notebooks or []) - {path.name[:2] for path in solutions})
    if unknown:
        parser.error(f"argument --notebooks: no notebook {', '.join(unknown)}; valid: "
                     f"{', '.join(path.name[:2] for path in solutions)}")
    if args.keep is not None and args.keep.exists() and any(args.keep.iterdir()):
        parser.error(f"argument --keep: {args.keep} is not empty; give a new or empty folder")

    if args.keep is not None:
        args.keep.mkdir(parents=True, exist_ok=True)
        summary = grade_class(args.keep.resolve(), notebooks, args.submissions, args.workers, args.cell_timeout)
    else:
        root = Path(tempfile.mkdtemp(prefix="labkit-nbgrader-class-"))
        try:
            summary = grade_class(root, notebooks, args.submissions, args.workers, args.cell_timeout)
        finally:
            shutil.rmtree(root, ignore_errors=True)  # a kernel may still hold a file (Windows)
    report(summary)
    if args.json is not None:
        write_text(args.json, json.dumps(summary, indent=1, sort_keys=True) + "\n")
        print(f"\nwrote {args.json}")
    return 1 if summary["failures"] else 0


if __name__ == "__main__":
    sys.exit(main())
