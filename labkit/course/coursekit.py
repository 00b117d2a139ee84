"""The course kit: student notebooks made from the instructor's, and checked to stay in sync with them.

Why this exists: the instructor keeps one notebook per stage in ``solutions/`` with the answers
between nbgrader's ``### BEGIN SOLUTION`` / ``### END SOLUTION`` markers. Students get
``notebooks/``, generated from it here, never edited by hand, and a test
(``tests/test_coursekit.py::test_notebooks_in_sync``) fails when the two drift apart.

An unanswered exercise raises ``NotImplementedError`` with a hint: its check cell (a
``labkit.course.checks`` call, tagged :data:`RAISES_TAG`) shows it, and the notebook goes on. A notebook
calls exercise functions through ``checks.exercise`` (:func:`labkit.course.checks.exercise`), so the
rest of it still runs on labkit's reference implementation.

The parts live apart, and this module's names for them stay importable from here
(``nbgrader_config.py`` files, ``conftest.py`` and the docs import them from here):

- :mod:`labkit.course.cells`: the markers, what they mean, and stripping (:func:`strip_solutions`).
- :mod:`labkit.course.nbgrader`: nbgrader's cell metadata, written into ``solutions/`` by
  :func:`write_student_notebooks` (:func:`add_nbgrader_metadata`: roles follow from the course's
  structure, never typed by hand), and :func:`configure_nbgrader`, which a course's
  ``nbgrader_config.py`` calls so that nbgrader's release has the same cells as ``notebooks/``.
- :mod:`labkit.course.execution`: notebooks executed the same way every time
  (:func:`execute_notebook`, :func:`notebook_env`).

Command line: ``python -m labkit notebooks [--execute] [--only 01]``.
"""

from __future__ import annotations

import copy
import os
import sys
import time
from pathlib import Path
from typing import Any

import nbformat
from nbformat import NotebookNode

from labkit.argcheck import Parser, check_paths, cli_int, existing_folder, output_folder, refuse
# What the course kit's parts define is importable from here too, as it was before they moved out.
from labkit.course.cells import (BEGIN_HIDDEN, BEGIN_SOLUTION, DEFAULT_HINT, END_HIDDEN, END_SOLUTION, HINT_PREFIX,
                                 MARKERS, RAISES_TAG, markers_in, solution_regions, strip_solutions)
from labkit.course.execution import (MAX_NOTEBOOK_THREADS, NOTEBOOK_ENV, NOTEBOOK_ENV_UNSET, PACKAGE_ROOT,
                                     THREAD_VARIABLES, THREADS_ENV, apply_notebook_env, execute_notebook, notebook_env,
                                     notebook_threads, relative_paths, write_notebook)
from labkit.course.nbgrader import (AUTOGRADE_CELL_TIMEOUT_S, EXERCISE_POINTS, GRADING_KEYS, HIDDEN_TESTS_SHOWN,
                                    HOMEWORK_POINTS, LOCK_FLAGS, NBGRADER_SCHEMA_VERSION, add_nbgrader_metadata,
                                    answer_sources, configure_nbgrader, feedback_text, hidden_test_lines,
                                    hide_hidden_tests, lock_role, nbgrader_cell_metadata, points_of_tests)

__all__ = [
    "NOTEBOOK_ENV",
    "NOTEBOOK_ENV_UNSET",
    "DEFAULT_HINT",
    "RAISES_TAG",
    "NBGRADER_SCHEMA_VERSION",
    "EXERCISE_POINTS",
    "HOMEWORK_POINTS",
    "strip_solutions",
    "nbgrader_cell_metadata",
    "add_nbgrader_metadata",
    "answer_sources",
    "points_of_tests",
    "configure_nbgrader",
    "hide_hidden_tests",
    "hidden_test_lines",
    "feedback_text",
    "HIDDEN_TESTS_SHOWN",
    "student_notebook",
    "write_student_notebooks",
    "StudentCopyError",
    "not_a_student_copy",
    "apply_notebook_env",
    "notebook_threads",
    "THREADS_ENV",
    "notebook_env",
    "execute_notebook",
    "sync_check",
    "main",
]

#: The instructor notebooks' names: a two-digit stage, then the name (``01_build_the_env.ipynb``).
NOTEBOOK_PATTERN = "[0-9][0-9]_*.ipynb"
#: The marker lines of an instructor notebook; a student copy has none (:func:`student_notebook` strips them).
SOLUTION_MARKERS = MARKERS


# --------------------------------------------------------------------------- solutions -> student


def student_notebook(nb: NotebookNode) -> NotebookNode:
    """Return a student copy of an instructor notebook: solutions stripped, no outputs.

    Code cells lose their outputs, execution counts and execution timestamps; markdown and
    notebook metadata are kept, nbgrader's cell metadata too (autograding a submission finds its
    cells by their grade_id). Cells with an nbgrader role get the :data:`LOCK_FLAGS` that
    ``nbgrader generate_assignment`` sets, so that both make the same copy. ``nb`` itself is not
    modified.

    Raises:
        ValueError: bad solution markers (a :class:`~labkit.course.cells.MarkerError`); the message
            names the cell and the line.
    """
    student = copy.deepcopy(nb)
    for index, cell in enumerate(student.cells):
        if cell.cell_type != "code":
            continue
        try:
            cell.source = strip_solutions(cell.source)
        except ValueError as error:
            raise ValueError(f"code cell {index}: {error}") from None
        cell.outputs = []
        cell.execution_count = None
        cell.metadata.pop("execution", None)
        role = lock_role(cell)
        if role is not None:
            cell.metadata.update(LOCK_FLAGS[role])
    return student


def _notebooks_in(folder: Path, only: str | None = None) -> list[Path]:
    """The numbered notebooks ``NN_*.ipynb`` of ``folder``, sorted, optionally by prefix."""
    paths = sorted(folder.glob(NOTEBOOK_PATTERN))
    if only is not None:
        paths = [path for path in paths if path.name.startswith(only)]
    return paths


class StudentCopyError(ValueError):
    """A student copy would replace its own instructor notebook, or a notebook that is no student copy."""


def not_a_student_copy(target: Path, source: Path) -> str:
    """Why writing ``source``'s student copy at ``target`` would destroy something; "" if it would not.

    A generated student copy is what :func:`student_notebook` makes: a notebook with no
    :data:`SOLUTION_MARKERS` line in any code cell (outputs or not). Nothing there, or such a copy,
    may be replaced; the instructor notebook itself (the same file, e.g. through a link), another
    instructor notebook, a folder or a file that is no notebook may not.
    """
    if not target.exists():
        return ""  # nothing there (or a dangling link, which the atomic write replaces)
    if target.is_dir():
        return f"{target} is a folder"
    if os.path.samefile(source, target):
        return f"{target} is the instructor notebook {source} itself"
    try:
        nb = nbformat.read(target, as_version=4)
    except Exception as error:  # not JSON, not a notebook, …
        return f"{target} is not a notebook ({type(error).__name__})"
    for index, cell in enumerate(nb.cells):
        markers = markers_in(cell.source) if cell.cell_type == "code" else []
        if markers:
            return f"{target} is an instructor notebook, not a student copy (code cell {index} has {markers[0]!r})"
    return ""


def write_student_notebooks(
    solutions_dir: str | Path = "solutions",
    notebooks_dir: str | Path = "notebooks",
    only: str | None = None,
) -> list[Path]:
    """Write ``notebooks/NN_*.ipynb`` from each ``solutions/NN_*.ipynb``; return the paths written.

    Each instructor notebook first gets its nbgrader cell metadata (:func:`add_nbgrader_metadata`),
    written back into ``solutions/`` when it changed (outputs kept), so that ``nbgrader
    generate_assignment`` accepts it. The student copies have no outputs: run
    :func:`execute_notebook` on them afterwards. ``only`` restricts the work to notebooks whose
    name starts with it (e.g. ``"01"``).

    Every notebook is checked before any is written: bad solution markers (ValueError) and a
    target that is not a student copy (:class:`StudentCopyError`, :func:`not_a_student_copy`;
    ``notebooks_dir`` the solutions folder itself, too) leave every file as it was.
    """
    solutions, notebooks = Path(solutions_dir), Path(notebooks_dir)
    if not solutions.is_dir():
        raise FileNotFoundError(f"no solutions folder at {solutions}")
    output_folder(notebooks, "notebooks_dir")
    if notebooks.resolve() == solutions.resolve():
        raise StudentCopyError(f"the notebooks folder {notebooks} is the solutions folder {solutions}: the student "
                               "copies would replace the instructor notebooks; give another folder")
    planned = []
    for source in _notebooks_in(solutions, only):
        nb = nbformat.read(source, as_version=4)
        try:
            changed = add_nbgrader_metadata(nb)
            student = student_notebook(nb)
        except ValueError as error:
            raise ValueError(f"{source}: {error}") from None
        target = notebooks / source.name
        problem = not_a_student_copy(target, source)
        if problem:
            raise StudentCopyError(f"{problem}: refusing to write the student copy of {source} over it; "
                                   "give a folder of student copies, or a new one")
        planned.append((source, nb if changed else None, target, student))
    notebooks.mkdir(parents=True, exist_ok=True)
    written = []
    for source, instructor, target, student in planned:
        if instructor is not None:
            write_notebook(instructor, source)
        write_notebook(student, target)
        written.append(target)
    return written



# --------------------------------------------------------------------------- sync check


def sync_check(
    solutions_dir: str | Path = "solutions", notebooks_dir: str | Path = "notebooks"
) -> list[str]:
    """List how ``notebooks/`` differs from what ``solutions/`` would generate; ``[]`` if in sync.

    Reports a missing student notebook, a student notebook without a solution, an instructor
    notebook whose nbgrader metadata is not what :func:`add_nbgrader_metadata` writes, and cells
    whose type, code source (compared with :func:`strip_solutions`), markdown, tags (a check
    cell's :data:`RAISES_TAG` is what lets an unanswered notebook run on) or nbgrader metadata and
    :data:`LOCK_FLAGS` differ. Outputs and other metadata are not compared.
    """
    solutions, notebooks = Path(solutions_dir), Path(notebooks_dir)
    problems: list[str] = []
    for source in _notebooks_in(solutions):
        target = notebooks / source.name
        if not target.exists():
            problems.append(f"{target}: missing (generate it from {source})")
            continue
        try:
            instructor = nbformat.read(source, as_version=4)
            if add_nbgrader_metadata(instructor):  # so is its student copy: one line says both
                problems.append(f"{source}: nbgrader metadata out of date")
                continue
            expected = student_notebook(instructor)
        except ValueError as error:
            problems.append(f"{source}: {error}")
            continue
        try:
            actual = nbformat.read(target, as_version=4)
        except Exception as error:  # not JSON, not a notebook, …
            problems.append(f"{target}: unreadable ({type(error).__name__}: {error})")
            continue
        problems.extend(_cell_differences(expected, actual, target))
    solution_names = {path.name for path in _notebooks_in(solutions)}
    for target in _notebooks_in(notebooks):
        if target.name not in solution_names:
            problems.append(f"{target}: has no instructor notebook in {solutions}")
    return problems


def _cell_differences(expected: NotebookNode, actual: NotebookNode, target: Path) -> list[str]:
    """Differences in cell types and sources between two notebooks."""
    if len(expected.cells) != len(actual.cells):
        return [f"{target}: {len(actual.cells)} cells, expected {len(expected.cells)}"]
    problems = []
    for index, (want, got) in enumerate(zip(expected.cells, actual.cells)):
        if want.cell_type != got.cell_type:
            problems.append(f"{target}: cell {index} is {got.cell_type}, expected {want.cell_type}")
        elif want.source != got.source:
            what = "code" if want.cell_type == "code" else want.cell_type
            problems.append(f"{target}: cell {index} {what} differs from the solutions notebook")
        elif want.metadata.get("tags", []) != got.metadata.get("tags", []):
            problems.append(f"{target}: cell {index} tags {got.metadata.get('tags', [])} differ from the "
                            f"solutions notebook's {want.metadata.get('tags', [])}")
        elif _grading_metadata(want) != _grading_metadata(got):
            problems.append(f"{target}: cell {index} nbgrader metadata {_grading_metadata(got)} differs from "
                            f"the expected {_grading_metadata(want)}")
    return problems



def _grading_metadata(cell: NotebookNode) -> dict[str, Any]:
    """The part of a cell's metadata that nbgrader reads or writes (see :data:`GRADING_KEYS`)."""
    return {key: cell.metadata[key] for key in GRADING_KEYS if key in cell.metadata}


# --------------------------------------------------------------------------- command line


def main(argv: list[str] | None = None) -> int:
    """``python -m labkit notebooks``: write the student notebooks, optionally execute all."""
    parser = Parser(
        prog="python -m labkit notebooks",
        description="Generate notebooks/ from solutions/ (solutions stripped) and, with "
        "--execute, run the solutions and then the student notebooks to store their outputs.",
    )
    parser.add_argument("--execute", action="store_true",
                        help="execute solutions, then student notebooks, storing outputs")
    parser.add_argument("--only", metavar="NN",
                        help="only notebooks whose name starts with this, e.g. 01")
    parser.add_argument("--solutions", default="solutions", help="default: %(default)s")
    parser.add_argument("--notebooks", default="notebooks",
                        help="a folder of student copies, never the solutions (default: %(default)s)")
    parser.add_argument("--timeout", type=cli_int(1), default=600, metavar="S",
                        help="per-cell timeout in seconds (default: %(default)s)")
    args = parser.parse_args(argv)
    check_paths(parser, args, solutions=existing_folder, notebooks=output_folder)

    try:
        written = write_student_notebooks(args.solutions, args.notebooks, only=args.only)
        if not written:
            print(f"no {NOTEBOOK_PATTERN} in {args.solutions}"
                  + (f" starting with {args.only!r}" if args.only else ""), file=sys.stderr)
            return 1
        for path in written:
            print(f"wrote {path}")
        if args.execute:
            solutions = [Path(args.solutions) / path.name for path in written]
            for path in solutions + written:
                start = time.monotonic()
                execute_notebook(path, timeout_s=args.timeout)
                print(f"executed {path} in {time.monotonic() - start:.0f} s")
    except StudentCopyError as error:  # a setting that would destroy an instructor's notebook: nothing written
        return refuse(error)
    except (ValueError, FileNotFoundError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    except Exception as error:  # a failing cell: nbclient's message shows the cell and traceback
        if type(error).__module__.startswith("nbclient"):
            print(f"error: {error}", file=sys.stderr)
            return 1
        raise
    return 0
