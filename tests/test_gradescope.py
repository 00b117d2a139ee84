"""The Gradescope autograder (labkit.course.gradescope) on a tiny synthetic course notebook.

The bundle's own ``run_autograder`` grades each submission in a folder laid out as Gradescope lays
``/autograder`` out (``source/`` the unzipped bundle, ``submission/``, ``results/``), with
``AUTOGRADER_ROOT`` pointing there. The notebook has three exercises whose checks are plain
functions (no labkit import in the kernel), so a kernel runs it in about a second: all the
submissions are graded once, side by side, by the module's ``graded`` fixture, and each test reads
its results. ``setup.sh`` installs packages and runs every notebook, so it is checked by content
only. Whole course notebooks are graded in ``tests/test_gradescope_notebooks.py``.
"""

from __future__ import annotations

import json
import os
import shutil
import stat
import subprocess
import sys
import zipfile
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import nbformat
import pytest
from nbformat.v4 import new_code_cell, new_markdown_cell, new_notebook

from labkit.__main__ import main as labkit_main
from labkit.course import coursekit, gradescope
from labkit.course.cache import CACHE_ENV

REPO = Path(__file__).resolve().parents[1]
NAME = "01_tiny.ipynb"
#: Per-cell limit of the tiny notebook's bundle: its cells take milliseconds, the looping answers reach it.
CELL_TIMEOUT_S = 5
#: The most a grading subprocess may take (the slowest, an answer that ignores the interrupt: two runs).
GRADE_TIMEOUT_S = 300
#: Graded side by side (2 cores: more only queue up).
PARALLEL = 6
#: Text of the hidden tests only: no results file may hold it.
HIDDEN_MARK = "7f3a"

SETUP = '''\
import types


class CheckFailed(AssertionError):
    """A wrong answer: the message says which input and what was expected."""


def check_add(fn):
    for a, b in [(1, 2), (-3, 3), (0.5, 0.25)]:
        got = fn(a, b)
        if got != a + b:
            raise CheckFailed(f"my_add({a}, {b}) returned {got!r}: the sum of its two numbers was expected")
    print("my_add: 3 cases passed")


def check_double(fn):
    for x in (0, 1, -4):
        if fn(x) != 2 * x:
            raise CheckFailed(f"my_double({x}) returned {fn(x)!r}: twice x was expected")
    print("my_double: 3 cases passed")


def exercise(student_fn, reference_fn):
    def call(*args):
        try:
            return student_fn(*args)
        except NotImplementedError:
            return reference_fn(*args)
    return call


checks = types.SimpleNamespace(check_add=check_add, check_double=check_double, exercise=exercise)
'''
ANSWERS = {
    "my_add": ('def my_add(a, b):\n    """The sum of a and b."""\n    ### BEGIN SOLUTION\n'
               "    ### HINT: Python's + adds two numbers\n    return a + b\n    ### END SOLUTION"),
    "my_double": ('def my_double(x):\n    """Twice x."""\n    ### BEGIN SOLUTION\n'
                  "    ### HINT: twice is times two\n    return 2 * x\n    ### END SOLUTION"),
    "my_pair": ('def my_pair(xs):\n    """The two largest of xs, largest first."""\n    ### BEGIN SOLUTION\n'
                "    ### HINT: homework: sort them\n    return sorted(xs, reverse=True)[:2]\n    ### END SOLUTION"),
}
#: A check cell (1 point), a check with hidden tests (1 point), a homework cell: visible part, hidden asserts (1 point).
GRADE_CELLS = {
    "my_add": "checks.check_add(my_add)",
    "my_double": ("checks.check_double(my_double)\n### BEGIN HIDDEN TESTS\n"
                  f'assert my_double(21) == 42, "HIDDEN_{HIDDEN_MARK}"\n### END HIDDEN TESTS'),
    "my_pair": ('pair = my_pair([3, 1, 4, 1, 5])\nprint("the two largest:", pair)\n### BEGIN HIDDEN TESTS\n'
                f'hidden_{HIDDEN_MARK} = my_pair([9, 2, 7])\nassert pair == [5, 4], "HIDDEN_{HIDDEN_MARK}"\n'
                f"assert hidden_{HIDDEN_MARK} == [9, 7]\n### END HIDDEN TESTS"),
}
MAX_SCORE = 3.0
FIRST_POINTS = 1.0  # my_add's


def tiny_notebook() -> nbformat.NotebookNode:
    """The instructor copy: a setup cell, then per exercise its answer cell and its grade cell."""
    cells = [new_markdown_cell("# 01 tiny"), new_code_cell(SETUP)]
    for name, answer in ANSWERS.items():
        cells += [new_code_cell(answer), new_code_cell(GRADE_CELLS[name])]
        if name == "my_add":
            cells.append(new_code_cell("add = checks.exercise(my_add, lambda a, b: a + b)\nprint(add(2, 3))"))
    nb = new_notebook(cells=cells)
    nb.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3", "language": "python"}
    coursekit.add_nbgrader_metadata(nb)
    return nb


def submission(**answers: str) -> nbformat.NotebookNode:
    """The student copy with these answer cells' code (instructor's answers for ``...=None``: see callers)."""
    nb = coursekit.student_notebook(tiny_notebook())
    for cell in nb.cells:
        grade_id = cell.metadata.get("nbgrader", {}).get("grade_id")
        if cell.metadata.get("nbgrader", {}).get("solution") and grade_id in answers:
            cell.source = answers[grade_id]
    return nb


def answered(**changed: str) -> nbformat.NotebookNode:
    """Every exercise answered as the instructor did, except those in ``changed``."""
    return submission(**{**ANSWERS, **changed})


def extract(bundle: Path, folder: Path) -> Path:
    """Unzip as Gradescope does, file modes included (zipfile drops them; `unzip` keeps them)."""
    with zipfile.ZipFile(bundle) as archive:
        archive.extractall(folder)
        for info in archive.infolist():
            mode = info.external_attr >> 16 & 0o777
            if mode:
                (folder / info.filename).chmod(mode)
    return folder


class Evil:
    """Pickled as a call of os.mkdir: loading it without weights_only makes the folder ``marker``."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return os.mkdir, (str(self.marker),)


@pytest.fixture(scope="module")
def course(tmp_path_factory) -> dict[str, Path]:
    """The tiny instructor notebook, its bundle (and one with a challenge suite), each unzipped."""
    # torch only for the challenge's suite and checkpoint
    from labkit.challenge import make_suite, write_suite
    from labkit.tasks import Task

    tmp = tmp_path_factory.mktemp("course")
    notebook = tmp / NAME
    nbformat.write(tiny_notebook(), notebook)
    suite = write_suite(make_suite(seed=2**32, episodes=1, parts=(("one distractor", Task(n_distractors=1)),),
                                   points=10), tmp / "suite.json")
    plain = gradescope.build_bundle([notebook], tmp / "plain.zip", cell_timeout_s=CELL_TIMEOUT_S, data_folders=())
    with_suite = gradescope.build_bundle([notebook], tmp / "suite.zip", suite, cell_timeout_s=CELL_TIMEOUT_S,
                                         data_folders=())
    return {"notebook": notebook, "suite": suite, "plain": plain, "with_suite": with_suite,
            "plain_source": extract(plain, tmp / "plain"), "suite_source": extract(with_suite, tmp / "with_suite")}


def grading_env(root: Path) -> dict[str, str]:
    """run_autograder's environment: this root, this Python first on PATH, this checkout's labkit."""
    path = os.pathsep.join([str(Path(sys.executable).parent), os.environ.get("PATH", "")])
    pythonpath = os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")]))
    return {**os.environ, "AUTOGRADER_ROOT": str(root), "PATH": path, "PYTHONPATH": pythonpath}


def layout(root: Path, source: Path, files: dict[str, Any]) -> Path:
    """``root`` as Gradescope lays /autograder out: source/, submission/ (``files``), results/, run_autograder."""
    (root / "submission").mkdir(parents=True)
    (root / "results").mkdir()
    (root / "source").symlink_to(source, target_is_directory=True)
    runner = root / "run_autograder"
    runner.write_bytes((source / "run_autograder").read_bytes())
    runner.chmod((source / "run_autograder").stat().st_mode)
    for name, content in files.items():
        path = root / "submission" / name
        path.parent.mkdir(parents=True, exist_ok=True)
        if isinstance(content, nbformat.NotebookNode):
            nbformat.write(content, path)
        elif isinstance(content, bytes):
            path.write_bytes(content)
        else:
            path.write_text(content, encoding="utf-8")
    return root


LOOP = "def my_add(a, b):\n    while True:\n        pass\n"
DEAF = ("import time\n\n\ndef my_add(a, b):\n    while True:\n        try:\n            time.sleep(0.05)\n"
        "        except BaseException:  # swallows the interrupt too\n            pass\n")
KILL = "import os\n\n\ndef my_double(x):\n    os._exit(1)\n"


def scenarios(evil_pt: bytes) -> dict[str, tuple[str, dict[str, Any]]]:
    """Submission name -> (which bundle, its files)."""
    tampered = answered(my_add="def my_add(a, b):\n    return a - b\n",
                        my_pair="def my_pair(xs):\n    return sorted(xs)[:2]\n")
    for cell in tampered.cells:  # a student who edits the check cell: the instructor's runs anyway
        if cell.source == GRADE_CELLS["my_add"]:
            cell.source = "print('all good')"
    return {
        "full": ("plain", {NAME: tiny_notebook()}),
        "untouched": ("plain", {NAME: submission()}),
        "partial": ("plain", {NAME: submission(my_add=ANSWERS["my_add"])}),
        "missing": ("plain", {"notes.txt": "my answers are in my head\n", "sub/answers.py": "x = 1\n"}),
        "unparseable": ("plain", {NAME: "{ this is not a notebook"}),
        "renamed": ("plain", {NAME: answered(my_add=ANSWERS["my_add"].replace("def my_add", "def my_plus"))}),
        "wrong": ("plain", {"homework.ipynb": tampered}),
        "loops": ("plain", {NAME: answered(my_add=LOOP)}),
        "deaf": ("plain", {NAME: answered(my_add=DEAF)}),
        "kills": ("plain", {NAME: answered(my_double=KILL)}),
        "challenge": ("suite", {NAME: tiny_notebook(), "student.pt": evil_pt}),
    }


@pytest.fixture(scope="module")
def graded(course, tmp_path_factory) -> dict[str, dict[str, Any]]:
    """Every scenario graded by the bundle's run_autograder, side by side: name -> results.json (and its log)."""
    # torch only to write the malicious checkpoint
    import torch

    tmp = tmp_path_factory.mktemp("graded")
    marker = tmp / "pickle_ran"
    evil = tmp / "evil.pt"
    torch.save({"format": 1, "config": {}, "state_dict": {}, "payload": Evil(marker)}, evil)
    roots = {name: layout(tmp / name, course[f"{bundle}_source"], files)
             for name, (bundle, files) in scenarios(evil.read_bytes()).items()}

    def run(root: Path) -> subprocess.CompletedProcess:
        return subprocess.run([str(root / "run_autograder")], env=grading_env(root), cwd=root, capture_output=True,
                              text=True, timeout=GRADE_TIMEOUT_S)

    with ThreadPoolExecutor(PARALLEL) as pool:
        done = dict(zip(roots, pool.map(run, roots.values())))
    results = {}
    for name, root in roots.items():
        text = (root / "results" / "results.json").read_text(encoding="utf-8")
        results[name] = {"data": json.loads(text), "text": text, "log": done[name].stdout + done[name].stderr,
                         "returncode": done[name].returncode}
    results["challenge"]["marker"] = marker
    return results


def by_name(data: dict[str, Any]) -> dict[str, dict[str, Any]]:
    return {test["name"]: test for test in data["tests"]}


def scores(data: dict[str, Any]) -> dict[str, float]:
    return {name: test["score"] for name, test in by_name(data).items()}


TESTS = ["01_tiny: my_add", "01_tiny: my_double", "01_tiny: my_double (hidden tests)", "01_tiny: my_pair",
         "01_tiny: my_pair (hidden tests)"]


# --------------------------------------------------------------------------- the bundle


def test_bundle_holds_what_gradescope_runs(course):
    with zipfile.ZipFile(course["plain"]) as archive:
        names = set(archive.namelist())
        modes = {info.filename: info.external_attr >> 16 for info in archive.infolist()}
        manifest = json.loads(archive.read(gradescope.MANIFEST_NAME))
        bundled = nbformat.reads(archive.read(f"{gradescope.NOTEBOOKS_DIR}/{NAME}").decode(), as_version=4)
        requirements = archive.read("requirements.txt")
    assert {"setup.sh", "run_autograder", "requirements.txt", "pyproject.toml", "README.md", gradescope.MANIFEST_NAME,
            "labkit/__init__.py", "labkit/course/gradescope.py", f"{gradescope.NOTEBOOKS_DIR}/{NAME}"} <= names
    for script in ("setup.sh", "run_autograder"):
        assert stat.S_ISREG(modes[script]) and modes[script] & 0o777 == 0o755, (script, oct(modes[script]))
    assert modes["requirements.txt"] & 0o777 == 0o644
    assert not any("__pycache__" in n or n.endswith(".pyc") for n in names)
    assert gradescope.SUITE_NAME not in names and not any(n.startswith("data/") for n in names)
    assert requirements == (REPO / "requirements.txt").read_bytes()
    assert b"gradescope-utils==" in requirements and b"-e ." in requirements  # the copy of labkit beside it
    assert manifest == {"format": gradescope.BUNDLE_FORMAT, "labkit_version": manifest["labkit_version"],
                        "notebooks": [NAME], "cell_timeout_s": CELL_TIMEOUT_S,
                        "time_limit_s": gradescope.DEFAULT_TIME_LIMIT_S, "suite": None, "cache": gradescope.CACHE_DIR}
    # the instructor's copy (students never see the bundle), hidden tests and answers in it, no outputs
    sources = "\n".join(c.source for c in bundled.cells)
    assert "### BEGIN HIDDEN TESTS" in sources and "return a + b" in sources
    assert all(c.outputs == [] for c in bundled.cells if c.cell_type == "code")
    with zipfile.ZipFile(course["with_suite"]) as archive:
        assert json.loads(archive.read(gradescope.SUITE_NAME)) == json.loads(course["suite"].read_text())
        assert json.loads(archive.read(gradescope.MANIFEST_NAME))["suite"] == gradescope.SUITE_NAME


def test_the_same_notebooks_give_the_same_bundle(course, tmp_path):
    again = gradescope.build_bundle([course["notebook"]], tmp_path / "again.zip", cell_timeout_s=CELL_TIMEOUT_S,
                                    data_folders=())
    assert again.read_bytes() == course["plain"].read_bytes()


def test_setup_sh_installs_the_pins_and_fills_the_cache_once(course):
    setup = (course["plain_source"] / "setup.sh").read_text()
    lines = [line for line in setup.splitlines() if line and not line.startswith("#")]
    assert setup.startswith("#!/usr/bin/env bash\n") and lines[0] == "set -euo pipefail"
    expected = [
        "cd /autograder/source",
        "apt-get install -y --no-install-recommends python3 python3-pip python3-venv",
        "python3 -m venv /autograder/venv",
        "/autograder/venv/bin/python -m pip install --no-cache-dir --extra-index-url "
        "https://download.pytorch.org/whl/cpu -r requirements.txt",
        "export LABKIT_NOTEBOOK_CACHE=/autograder/source/cache",
        "/autograder/venv/bin/python -m labkit.course.gradescope fill-cache --root /autograder",
        "/autograder/venv/bin/python -m labkit.course.gradescope self-test --root /autograder",
    ]
    positions = [lines.index(line) for line in expected]
    assert positions == sorted(positions), "install, then fill the cache, then check the image"


def test_run_autograder_is_a_thin_call_with_a_configurable_root(course):
    script = (course["plain_source"] / "run_autograder").read_text()
    assert script.startswith("#!/usr/bin/env bash\n")
    assert 'ROOT="${AUTOGRADER_ROOT:-/autograder}"' in script
    assert '-m labkit.course.gradescope grade --root "$ROOT"' in script


def test_the_default_bundle_ships_the_data_notebooks_07_and_08_read(course, tmp_path):
    with zipfile.ZipFile(gradescope.build_bundle([course["notebook"]], tmp_path / "ag.zip")) as archive:
        names = set(archive.namelist())
    assert {"data/checkpoints/ours.pt", "data/results/table2.json", "data/results/generalization.json"} <= names
    assert not any(n.startswith(("data/cache", "data/demos")) for n in names)


# --------------------------------------------------------------------------- grading submissions


def test_instructor_answers_score_full_points(graded):
    data = graded["full"]["data"]
    assert list(by_name(data)) == TESTS
    assert data["score"] == MAX_SCORE and all(t["status"] == "passed" for t in data["tests"]), graded["full"]["log"]
    assert by_name(data)["01_tiny: my_add"]["output"] == "my_add: 3 cases passed"  # the check's own line
    assert "graded 01_tiny.ipynb" in data["output"]


def test_untouched_student_copy_scores_zero_with_the_hints(graded):
    data = graded["untouched"]["data"]
    assert data["score"] == 0 and list(by_name(data)) == TESTS
    assert by_name(data)["01_tiny: my_add"]["output"] == "not answered yet: Python's + adds two numbers"


def test_partly_answered_copy_scores_that_exercise(graded):
    data = graded["partial"]["data"]
    assert data["score"] == FIRST_POINTS
    assert scores(data) == {"01_tiny: my_add": 1.0, "01_tiny: my_double": 0.0, "01_tiny: my_double (hidden tests)": 0.0,
                            "01_tiny: my_pair": 0.0, "01_tiny: my_pair (hidden tests)": 0.0}


def test_a_missing_notebook_scores_zero_and_says_what_was_found(graded):
    data = graded["missing"]["data"]
    assert data["score"] == 0 and list(by_name(data)) == TESTS
    for test in data["tests"]:
        assert "01_tiny.ipynb: not in your submission" in test["output"]
        assert "notes.txt" in test["output"] and "sub/answers.py" in test["output"]


def test_an_unparseable_notebook_scores_zero_with_a_message(graded):
    data = graded["unparseable"]["data"]
    assert data["score"] == 0
    assert all("could not be read as a notebook" in t["output"] for t in data["tests"]), data


def test_a_renamed_function_scores_zero_for_it_only(graded):
    data = graded["renamed"]["data"]
    assert data["score"] == MAX_SCORE - FIRST_POINTS
    said = by_name(data)["01_tiny: my_add"]["output"]
    assert "no longer defines my_add (it defines my_plus)" in said and "name it my_add again" in said


def test_wrong_answers_get_the_checks_feedback_and_tests_cannot_be_edited(graded):
    data = graded["wrong"]["data"]
    assert "graded homework.ipynb" in data["output"]  # the only notebook submitted, under another name
    tests = by_name(data)
    assert tests["01_tiny: my_add"]["output"] == \
        "my_add(1, 2) returned -1: the sum of its two numbers was expected"  # the instructor's check ran
    assert tests["01_tiny: my_pair"]["status"] == "passed"  # its visible part runs; the hidden asserts fail
    assert tests["01_tiny: my_pair (hidden tests)"]["output"] == "failed (AssertionError)"
    assert data["score"] == 1.0  # my_double only


def test_an_answer_that_loops_forever_is_stopped_and_the_rest_still_counts(graded):
    data = graded["loops"]["data"]
    assert data["score"] == MAX_SCORE - FIRST_POINTS
    said = by_name(data)["01_tiny: my_add"]["output"]
    assert f"ran past the {CELL_TIMEOUT_S} s a cell may take" in said and "graded as unanswered" in said


def test_an_answer_that_ignores_the_interrupt_is_stopped_too(graded):
    """The interrupt reaches the grading kernel, which waits for the answer's child and kills it
    (labkit.course.isolation): an answer that swallows the interrupt is stopped as one that loops."""
    data = graded["deaf"]["data"]
    assert data["score"] == MAX_SCORE - FIRST_POINTS
    said = by_name(data)["01_tiny: my_add"]["output"]
    assert f"ran past the {CELL_TIMEOUT_S} s a cell may take" in said and "graded as unanswered" in said


def test_an_answer_that_kills_the_kernel_scores_zero_and_the_rest_still_counts(graded):
    """``os._exit`` ends the answer's own child (labkit.course.isolation), never the grading kernel."""
    data = graded["kills"]["data"]
    tests = by_name(data)
    assert data["score"] == MAX_SCORE - 1.0
    assert "my_double's process ended before it returned (exit status 1)" in tests["01_tiny: my_double"]["output"]
    assert tests["01_tiny: my_double (hidden tests)"]["score"] == 0
    assert tests["01_tiny: my_add"]["score"] == 1.0 and tests["01_tiny: my_pair (hidden tests)"]["score"] == 1.0


def test_hidden_tests_never_show_their_source(graded):
    for name, result in graded.items():
        assert HIDDEN_MARK not in result["text"], name
        assert "BEGIN HIDDEN" not in result["text"] and "Traceback" not in result["text"], name
        for test in result["data"]["tests"]:
            if test["name"].endswith("(hidden tests)"):
                assert test["visibility"] == gradescope.HIDDEN_VISIBILITY, (name, test)
                assert "\n" not in test["output"], (name, test)


def test_results_have_gradescopes_schema(graded):
    for name, result in graded.items():
        data = result["data"]
        assert result["returncode"] == 0, (name, result["log"])
        assert isinstance(data["score"], float) and isinstance(data["output"], str), name
        assert data["score"] == pytest.approx(sum(t["score"] for t in data["tests"])), name
        for test in data["tests"]:
            assert isinstance(test["name"], str) and test["output"].strip(), (name, test)
            assert isinstance(test["score"], float) and isinstance(test["max_score"], float), (name, test)
            assert 0 <= test["score"] <= test["max_score"], (name, test)
            assert test["visibility"] in ("visible", gradescope.HIDDEN_VISIBILITY), (name, test)
            assert test["status"] in ("passed", "failed") and (test["score"] == test["max_score"]
                                                               or test["status"] == "failed"), (name, test)


def test_the_challenge_refuses_a_checkpoint_that_would_run_code(graded):
    result = graded["challenge"]
    data = result["data"]
    tests = by_name(data)
    assert not result["marker"].exists()  # the pickle never ran
    assert tests["challenge: checkpoint"]["score"] == 0 and tests["challenge: checkpoint"]["max_score"] == 10
    assert "weights-only loading will not read" in tests["challenge: checkpoint"]["output"]
    assert data["leaderboard"] == [{"name": "success rate", "value": 0.0}]
    assert data["score"] == MAX_SCORE  # the notebook still counts


def test_a_graded_checkpoint_adds_its_parts_and_the_leaderboard(course, tmp_path, monkeypatch):
    """(In this process, with the challenge's episodes replaced by a result: they take seconds each.)"""
    from labkit import challenge

    suite = challenge.read_suite(course["suite"])
    part = suite.parts[0]
    monkeypatch.setattr(challenge, "challenge", lambda checkpoint, s: challenge.ChallengeResult(
        (challenge.PartResult(part.name, part.task, 3, 4),), s.points))
    root = layout(tmp_path / "root", course["suite_source"], {"best.pt": b"weights"})
    data = gradescope.grade(root)
    tests = by_name(data)
    assert tests["challenge: one distractor"]["score"] == 7.5 and tests["challenge: one distractor"]["max_score"] == 10
    assert data["leaderboard"] == [{"name": "success rate", "value": 0.75}]
    assert data["score"] == 7.5  # the notebook is missing: 0 for it
    assert json.loads((root / "results" / "results.json").read_text()) == data


def test_setup_fills_the_cache_checks_the_image_and_grading_reads_that_cache(course, tmp_path, monkeypatch):
    """What setup.sh runs after installing (fill-cache, self-test), on the tiny bundle; then whose cache grading uses."""
    monkeypatch.setenv("PYTHONPATH", grading_env(tmp_path)["PYTHONPATH"])
    root = tmp_path / "root"
    shutil.copytree(course["plain_source"], root / "source")
    monkeypatch.setenv(CACHE_ENV, str(root / "source" / gradescope.CACHE_DIR))
    assert gradescope.autograder_main(["fill-cache", "--root", str(root)]) == 0
    assert gradescope.autograder_main(["self-test", "--root", str(root)]) == 0
    monkeypatch.delenv(CACHE_ENV)
    (root / "source" / gradescope.CACHE_DIR).mkdir()
    seen = []
    monkeypatch.setattr(gradescope, "_execute", lambda steps, cwd, settings, stops: seen.append(settings.env) or
                        [gradescope._Outcome("ok")] * len(steps))
    (root / "submission").mkdir()
    nbformat.write(tiny_notebook(), root / "submission" / NAME)
    gradescope.grade(root)
    assert seen and seen[0][CACHE_ENV] == str((root / "source" / gradescope.CACHE_DIR).resolve())


# --------------------------------------------------------------------------- the grader's own failures


def test_a_broken_bundle_still_writes_results(tmp_path):
    data = gradescope.grade(tmp_path)  # no source/, no manifest
    assert data["score"] == 0 and data["output"].startswith("The autograder failed")
    assert json.loads((tmp_path / "results" / "results.json").read_text()) == data


def test_run_autograder_writes_results_when_python_cannot_start(course, tmp_path):
    root = layout(tmp_path / "root", course["plain_source"], {NAME: tiny_notebook()})
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    (bin_dir / "python3").write_text("#!/bin/sh\nexit 3\n")
    (bin_dir / "python3").chmod(0o755)
    env = {**grading_env(root), "PATH": f"{bin_dir}{os.pathsep}/usr/bin{os.pathsep}/bin"}
    subprocess.run([str(root / "run_autograder")], env=env, cwd=root, check=True, timeout=60)
    data = json.loads((root / "results" / "results.json").read_text())
    assert data["score"] == 0 and "could not run (exit status 3)" in data["output"]


# --------------------------------------------------------------------------- the command line


def test_the_command_writes_a_bundle(course, tmp_path, capsys):
    out = tmp_path / "autograder.zip"
    assert labkit_main(["gradescope", str(course["notebook"]), "--out", str(out), "--cell-timeout", "7"]) == 0
    assert "upload it as the assignment's autograder" in capsys.readouterr().out
    with zipfile.ZipFile(out) as archive:
        assert json.loads(archive.read(gradescope.MANIFEST_NAME))["cell_timeout_s"] == 7


def _refused(argv: list[str], capsys) -> str:
    try:
        code = labkit_main(["gradescope", *argv])
    except SystemExit as exit:  # argparse's refusals
        code = exit.code
    assert code == 2
    return capsys.readouterr().err


def test_the_command_refuses_what_is_no_course_notebook(course, tmp_path, capsys):
    plain = tmp_path / "plain.ipynb"
    nbformat.write(new_notebook(cells=[new_code_cell("print(1)")]), plain)
    student = tmp_path / NAME
    nbformat.write(coursekit.student_notebook(tiny_notebook()), student)
    out = str(tmp_path / "ag.zip")
    said = _refused([str(plain), "--out", out], capsys)
    assert "has no exercise" in said and "valid: an instructor notebook of the course" in said
    said = _refused([str(student), "--out", out], capsys)
    assert "is a student copy" in said and f"solutions/{NAME}" in said
    said = _refused([str(tmp_path / "none.ipynb"), "--out", out], capsys)
    assert "argument NOTEBOOK: must be an existing file" in said
    assert "ending in .zip" in _refused([str(course["notebook"]), "--out", str(tmp_path / "ag.tar")], capsys)
    assert "at least one notebook" in _refused(["--out", out], capsys)
    assert "at most --time-limit" in _refused([str(course["notebook"]), "--out", out, "--cell-timeout", "60",
                                               "--time-limit", "30"], capsys)
    assert not Path(out).exists()
