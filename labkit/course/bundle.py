"""Gradescope autograder: the zip an instructor uploads, and the manifest grading reads back from it.

Why this exists: an instructor would otherwise write Gradescope's ``setup.sh`` and ``run_autograder``
by hand, and gather what they need. :func:`build_bundle` checks every notebook first (a student
copy, a notebook with no exercise, two of the same name are refused with what is valid), then
writes the zip with fixed dates, so that one build gives the same bytes twice.

Layout (``/autograder/source`` on Gradescope): ``setup.sh``, ``run_autograder``,
``requirements.txt`` (labkit's pins; its ``-e .`` installs the copy of labkit beside it, with
``data/checkpoints`` and ``data/results`` that notebooks 07 and 08 read), ``notebooks/`` (the
instructor notebooks), :data:`MANIFEST_NAME` and, optionally, :data:`SUITE_NAME`.
"""

from __future__ import annotations

import json
import os
import zipfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import nbformat
from nbformat import NotebookNode

import labkit
from labkit.argcheck import positive_int
from labkit.atomic import atomic_write, read_json
from labkit.course import cells
from labkit.course.cache import CACHE_ENV
from labkit.course.execution import PACKAGE_ROOT
from labkit.course.nbgrader import add_nbgrader_metadata
from labkit.course.results import exercises_of

__all__ = [
    "BUNDLE_FORMAT",
    "MANIFEST_NAME",
    "SUITE_NAME",
    "NOTEBOOKS_DIR",
    "CACHE_DIR",
    "SHIPPED_DATA",
    "DEFAULT_CELL_TIMEOUT_S",
    "DEFAULT_TIME_LIMIT_S",
    "GRADESCOPE_ROOT",
    "PROG",
    "VALID_NOTEBOOKS",
    "SETUP_SH",
    "RUN_AUTOGRADER",
    "BundleError",
    "build_bundle",
    "read_manifest",
]

#: The version of :data:`MANIFEST_NAME`'s format that this labkit writes and reads.
BUNDLE_FORMAT = 1
#: What the bundle holds, for :func:`grade`: its notebooks, time limits, suite and cache folder.
MANIFEST_NAME = "labkit_bundle.json"
#: The challenge suite's name in the bundle (students never see the bundle).
SUITE_NAME = "suite.json"
#: The bundle's folder of instructor notebooks; the kernels run in it (notebook 03 writes ``../data/``).
NOTEBOOKS_DIR = "notebooks"
#: The notebooks' cache in the bundle, filled by ``setup.sh`` when Gradescope builds the image.
CACHE_DIR = "cache"
#: Folders of ``data/`` copied into the bundle: the shipped policy and results notebooks 07 and 08 read.
SHIPPED_DATA = ("checkpoints", "results")
#: Seconds a cell may run when grading: with the cache filled at setup no cell trains, and the slowest
#: warm cell of the course takes seconds on the course machine, so a cell at 2 minutes is looping.
DEFAULT_CELL_TIMEOUT_S = 120
#: Seconds all of a submission's notebooks may take together; what is left then is not run and scores 0.
#: Under the autograder timeout in the assignment's Gradescope settings, so results are always written.
DEFAULT_TIME_LIMIT_S = 540
#: Zip entries' date (the earliest a zip holds), so that one build gives the same bytes twice.
ZIP_DATE = (1980, 1, 1, 0, 0, 0)
#: Where Gradescope puts everything; ``run_autograder`` reads ``$AUTOGRADER_ROOT`` instead when set.
GRADESCOPE_ROOT = "/autograder"
#: The virtual environment ``setup.sh`` installs into (``python3 -m venv``: Ubuntu 24.04's system
#: Python refuses pip installs, PEP 668).
VENV = f"{GRADESCOPE_ROOT}/venv"
#: PyTorch's index of CPU-only wheels: PyPI's Linux wheels bring CUDA (about 5 GB more), and
#: Gradescope grades on CPUs. ``torch==X`` admits its ``X+cpu`` builds.
TORCH_CPU_INDEX = "https://download.pytorch.org/whl/cpu"

#: The command that writes a bundle, as messages and the scripts' comments name it.
PROG = "python -m labkit gradescope"
#: What a bundle is made of, as a refusal says it.
VALID_NOTEBOOKS = ("an instructor notebook of the course (solutions/NN_name.ipynb: exercises `def my_...` with "
                   f"{cells.BEGIN_SOLUTION} regions, and check cells or {cells.BEGIN_HIDDEN} regions)")

SETUP_SH = f"""\
#!/usr/bin/env bash
# Gradescope runs this once, as root, when it builds the autograder's image (written by `{PROG}`).
# It installs labkit's pinned requirements into a virtual environment, and labkit itself from the
# copy in this folder (requirements.txt's `-e .`: labkit then finds data/ beside it), then runs each
# instructor notebook once to fill the notebooks' cache under {GRADESCOPE_ROOT}/source/{CACHE_DIR}, so
# that grading never trains, and grades the instructor's own answers as a check of the image.
set -euo pipefail
cd {GRADESCOPE_ROOT}/source
export DEBIAN_FRONTEND=noninteractive
apt-get update
apt-get install -y --no-install-recommends python3 python3-pip python3-venv
python3 -m venv {VENV}
# torch's CPU-only build: PyPI's Linux wheels bring CUDA (about 5 GB more); Gradescope grades on CPUs
{VENV}/bin/python -m pip install --no-cache-dir --extra-index-url {TORCH_CPU_INDEX} -r requirements.txt
export {CACHE_ENV}={GRADESCOPE_ROOT}/source/{CACHE_DIR}
{VENV}/bin/python -m labkit.course.gradescope fill-cache --root {GRADESCOPE_ROOT}
{VENV}/bin/python -m labkit.course.gradescope self-test --root {GRADESCOPE_ROOT}
"""

RUN_AUTOGRADER = f"""\
#!/usr/bin/env bash
# Gradescope runs this for every submission (written by `{PROG}`): it grades the notebooks in
# $ROOT/submission against the instructor's in $ROOT/source and writes $ROOT/results/results.json.
# ROOT is {GRADESCOPE_ROOT} on Gradescope; set AUTOGRADER_ROOT to grade a folder laid out the same way.
set -uo pipefail
ROOT="${{AUTOGRADER_ROOT:-{GRADESCOPE_ROOT}}}"
PYTHON="$ROOT/venv/bin/python"
[ -x "$PYTHON" ] || PYTHON=python3
"$PYTHON" -m labkit.course.gradescope grade --root "$ROOT"
status=$?
if [ "$status" -ne 0 ]; then
  # the grader could not even start (a broken image): still a result, and the reason in the log
  mkdir -p "$ROOT/results"
  said="The autograder could not run (exit status $status); your instructor can see why in its log."
  printf '{{"score": 0.0, "output": "%s", "tests": []}}\\n' "$said" > "$ROOT/results/results.json"
fi
exit 0
"""


class BundleError(ValueError):
    """A notebook or setting no bundle can be made of, or a bundle that cannot grade; the message says what is valid."""


def _course_notebook(path: Path) -> NotebookNode:
    """The instructor notebook at ``path`` with its nbgrader metadata, or a :class:`BundleError` saying what is valid."""
    if path.suffix != ".ipynb":
        raise BundleError(f"{path} is not a notebook (.ipynb); valid: {VALID_NOTEBOOKS}")
    try:
        nb = nbformat.read(path, as_version=4)
    except Exception as error:  # not JSON, not a notebook, unreadable bytes
        raise BundleError(f"{path} is not a readable notebook ({type(error).__name__}); "
                          f"valid: {VALID_NOTEBOOKS}") from None
    try:
        add_nbgrader_metadata(nb)
    except ValueError as error:
        raise BundleError(f"{path}: {error}") from None
    roles = [cells.recorded_role(cell) for cell in nb.cells]
    if not any(role.get("solution") for role in roles):
        student = any("raise NotImplementedError" in cell.source for cell in nb.cells if cell.cell_type == "code")
        why = ("is a student copy (its answers are stubs, its hidden tests gone): give its instructor notebook, "
               f"solutions/{path.name}" if student else "has no exercise")
        raise BundleError(f"{path} {why}; valid: {VALID_NOTEBOOKS}")
    if not exercises_of(nb):
        raise BundleError(f"{path} has exercises but no graded cell (a checks.check_...(my_...) call or a "
                          f"{cells.BEGIN_HIDDEN} region); valid: {VALID_NOTEBOOKS}")
    return nb


def _package_files(package_root: Path, data_folders: Sequence[str]) -> dict[str, Path]:
    """Arcname -> file of what ``pip install -e .`` needs of labkit, and the shipped data."""
    files: dict[str, Path] = {}
    for name in ("requirements.txt", "pyproject.toml", "README.md"):
        if not (package_root / name).is_file():
            raise BundleError(f"no {name} beside the labkit package in {package_root}: build the bundle from a "
                              "checkout of labkit (git clone), which has the pinned requirements and pyproject.toml")
        files[name] = package_root / name
    for path in sorted((package_root / "labkit").rglob("*")):
        if path.is_file() and "__pycache__" not in path.parts and path.suffix != ".pyc":
            files[path.relative_to(package_root).as_posix()] = path
    for folder in data_folders:
        for path in sorted((package_root / "data" / folder).rglob("*")):
            if path.is_file():
                files[path.relative_to(package_root).as_posix()] = path
    return files


def _add(archive: zipfile.ZipFile, name: str, data: bytes, mode: int = 0o644) -> None:
    """One zip entry with a fixed date and Unix permissions (Gradescope runs ``run_autograder`` as it is)."""
    info = zipfile.ZipInfo(name, date_time=ZIP_DATE)
    info.compress_type = zipfile.ZIP_DEFLATED
    info.external_attr = (0o100000 | mode) << 16
    archive.writestr(info, data)


def build_bundle(
    notebooks: Sequence[str | os.PathLike],
    out_zip: str | os.PathLike,
    suite: str | os.PathLike | None = None,
    *,
    cell_timeout_s: int = DEFAULT_CELL_TIMEOUT_S,
    time_limit_s: int = DEFAULT_TIME_LIMIT_S,
    package_root: str | os.PathLike = PACKAGE_ROOT,
    data_folders: Sequence[str] = SHIPPED_DATA,
) -> Path:
    """Write Gradescope's autograder zip for ``notebooks`` (instructor copies) to ``out_zip``, atomically.

    ``suite``: a challenge suite file (``python -m labkit challenge --make-suite``) to grade a
    submitted checkpoint on as well. ``package_root``: the labkit checkout whose package,
    ``requirements.txt`` and ``data/<data_folders>`` go in. Every notebook is checked first
    (:class:`BundleError`: not a notebook, a student copy, no exercise, two of the same name);
    the outputs of the bundled notebooks are dropped (grading never reads them). Returns ``out_zip``.
    """
    positive_int(cell_timeout_s, "cell_timeout_s")
    positive_int(time_limit_s, "time_limit_s")
    if cell_timeout_s > time_limit_s:
        raise BundleError(f"the cell timeout ({cell_timeout_s} s) must be at most the time limit ({time_limit_s} s)")
    paths = [Path(p) for p in notebooks]
    if not paths and suite is None:
        raise BundleError(f"nothing to grade: give at least one notebook ({VALID_NOTEBOOKS}) or a challenge suite")
    names = [p.name for p in paths]
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise BundleError(f"two notebooks named {', '.join(twice)}: a submission's files are matched by name, so "
                          "each bundled notebook needs a name of its own")
    course = {}
    for path in paths:
        if not path.is_file():
            raise BundleError(f"no notebook at {path}; valid: {VALID_NOTEBOOKS}")
        course[path.name] = _course_notebook(path)
    suite_json = None
    if suite is not None:
        # torch only for a challenge suite: notebooks alone are bundled without it
        from labkit.challenge import read_suite

        suite_json = json.dumps(read_suite(suite).to_json(), indent=1) + "\n"  # validated (SuiteError)
    files = _package_files(Path(package_root), data_folders)
    manifest = {"format": BUNDLE_FORMAT, "labkit_version": labkit.__version__, "notebooks": list(course),
                "cell_timeout_s": int(cell_timeout_s), "time_limit_s": int(time_limit_s),
                "suite": SUITE_NAME if suite_json else None, "cache": CACHE_DIR}
    out = Path(out_zip)
    with atomic_write(out) as file, zipfile.ZipFile(file, "w") as archive:
        _add(archive, "setup.sh", SETUP_SH.encode(), 0o755)
        _add(archive, "run_autograder", RUN_AUTOGRADER.encode(), 0o755)
        _add(archive, MANIFEST_NAME, (json.dumps(manifest, indent=1) + "\n").encode())
        if suite_json:
            _add(archive, SUITE_NAME, suite_json.encode())
        for name, nb in course.items():
            for cell in nb.cells:
                if cell.cell_type == "code":
                    cell.outputs, cell.execution_count = [], None
            _add(archive, f"{NOTEBOOKS_DIR}/{name}", nbformat.writes(nb).encode())
        for name, path in files.items():
            _add(archive, name, path.read_bytes())
    return out


def read_manifest(source: Path) -> dict[str, Any]:
    """The bundle's :data:`MANIFEST_NAME`, checked; a :class:`BundleError` when it is not this labkit's."""
    data = read_json(source / MANIFEST_NAME, "autograder manifest", f"rebuild the bundle with `{PROG}`")
    if not isinstance(data, dict) or data.get("format") != BUNDLE_FORMAT or not isinstance(data.get("notebooks"), list):
        raise BundleError(f"{source / MANIFEST_NAME} is not a format-{BUNDLE_FORMAT} labkit autograder manifest: "
                          f"rebuild the bundle with `{PROG}`")
    return data
