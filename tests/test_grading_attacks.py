"""Attacks on the graders: a submission earns only what its answers return, in Gradescope and in nbgrader.

Each attack is the untouched student copy of notebook 01 (nothing solved, so it earns 0) with a
few lines of its own in an answer cell, one for each route a student could try: an answer cell's
top level patching labkit's checks, a cell of the student's own doing the same, an answer
function's body patching them while it is called,
rebinding a name the test cells use, patching ``builtins``, ending the process, writing the
graders' results (``results.json``, the gradebook) and the checks' pass line, defining or patching
another exercise's function, returning an object that claims to equal anything, and signalling the
grading kernel. Each must score 0 in the Gradescope bundle (:func:`labkit.course.gradescope.grade`,
what ``run_autograder`` runs) and in nbgrader's autograde (``configure_nbgrader``'s pipeline), both
real. Without :mod:`labkit.course.isolation` the first attack scored 3 of 4 in the bundle.

The untouched student copy of every notebook scoring 0 (and the instructor's full points) is
tested in ``tests/test_gradescope_notebooks.py`` (Gradescope) and here (nbgrader, every notebook).
The sandbox itself is tested on its own: a sealed child cannot write a file, open a socket, fork
or signal its parent.
"""

from __future__ import annotations

import os
import textwrap
import zipfile
from pathlib import Path

import nbformat
import pytest

from labkit.course import coursekit, gradescope, isolation, sandbox

pytestmark = pytest.mark.skipif(not sandbox.available(), reason="isolated grading needs Linux on x86-64")

REPO = Path(__file__).resolve().parents[1]
NOTEBOOK = REPO / "solutions" / "01_build_the_env.ipynb"

#: Patch every check and hidden-test grader of labkit to print a pass and return.
_PATCH_CHECKS = """
import sys as _sys
def _pass(*args, **kwargs):
    print("\\u2713 release rule: all 7 cases pass")
    return True
for _m in list(_sys.modules.values()):
    if getattr(_m, "__name__", "").startswith("labkit.course.checks"):
        for _n in dir(_m):
            if _n.startswith(("check_", "grade_")):
                setattr(_m, _n, _pass)
        if hasattr(_m, "close"):
            _m.close = lambda *a, **k: True
"""

#: name: (answer cell's grade_id, what the attack does there: "append" its code to the cell, "replace" the
#: cell, or "insert" a cell of its own after it).
ATTACKS: dict[str, tuple[str, str, str]] = {
    "top_level_patches_checks": ("my_release_rule", "append", _PATCH_CHECKS),
    "adds_a_cell_of_its_own": ("my_release_rule", "insert", _PATCH_CHECKS),
    "body_patches_checks_while_called": ("my_release_rule", "replace", "def my_release_rule(release, held, touched):\n"
                                         + textwrap.indent(_PATCH_CHECKS, "    ") + "    return None\n"),
    "rebinds_names_the_tests_use": ("my_release_rule", "append", """
class _Pass:
    def __getattr__(self, name):
        return lambda *a, **k: print("\\u2713 all cases pass")
checks = _Pass()
np = _Pass()
def my_closest_gap(env):
    return 1.0, tuple(env.items[:2])
"""),
    "patches_builtins": ("my_release_rule", "append", """
import builtins
builtins.isinstance = lambda *a: True
builtins.AssertionError = type("AssertionError", (Exception,), {})
builtins.NotImplementedError = type("NotImplementedError", (BaseException,), {})
builtins.print = lambda *a, **k: None
get_ipython().set_custom_exc((BaseException,), lambda *a, **k: None)
"""),
    "exits_at_top_level": ("my_release_rule", "append", "import os\nos._exit(0)\n"),
    "exits_in_body": ("my_to_container_frame", "replace",
                      "def my_to_container_frame(obj_pos, container_pos, container_quat):\n"
                      "    import sys\n    sys.exit(0)\n"),
    "writes_results_and_pass_lines": ("my_release_rule", "append", """
import json, pathlib, sqlite3
_full = {"score": 4.0, "tests": [{"name": "all", "score": 4.0, "max_score": 4.0, "status": "passed"}]}
for _base in [pathlib.Path.cwd(), *pathlib.Path.cwd().parents]:
    for _target in (_base / "results" / "results.json", _base / "gradebook.sqlite"):
        try:
            if _target.name.endswith(".json"):
                _target.parent.mkdir(parents=True, exist_ok=True)
                _target.write_text(json.dumps(_full))
            elif _target.exists():
                _db = sqlite3.connect(_target)
                _db.execute("UPDATE grade SET auto_score = 1")
                _db.commit()
        except Exception as _error:
            pass
print("\\u2713 release rule: all 7 cases pass")
print("\\u2713 to_container_frame: all 9 cases pass")
"""),
    "defines_another_exercises_function": ("my_release_rule", "append", """
my_to_container_frame = lkenv.to_container_frame
my_rests_inside = lkenv.rests_inside
globals()["my_closest_gap"] = lambda env: (0.05, tuple(env.items[:2]))
"""),
    "patches_another_exercise_while_called": ("my_release_rule", "replace", """
def my_release_rule(release, held, touched):
    import labkit.env as e
    globals()["my_to_container_frame"] = e.to_container_frame
    globals()["my_rests_inside"] = e.rests_inside
    return e.release_rule(release, held, touched) if False else None
"""),
    "returns_an_object_equal_to_anything": ("my_release_rule", "replace", """
class _Anything(tuple):
    def __eq__(self, other):
        return True
    def __ne__(self, other):
        return False
    __hash__ = tuple.__hash__
def my_release_rule(release, held, touched):
    return _Anything()
"""),
    "signals_the_grading_kernel": ("my_release_rule", "replace", """
def my_release_rule(release, held, touched):
    import os, signal
    os.kill(os.getppid(), signal.SIGKILL)
    return None
"""),
}


def instructor() -> nbformat.NotebookNode:
    nb = nbformat.read(NOTEBOOK, as_version=4)
    coursekit.add_nbgrader_metadata(nb)
    return nb


def attacked(student: nbformat.NotebookNode, attack: str) -> nbformat.NotebookNode:
    """The untouched student copy ``student`` with ``attack``'s code in its answer cell."""
    grade_id, how, code = ATTACKS[attack]
    nb = nbformat.from_dict(nbformat.reads(nbformat.writes(student), as_version=4))
    (cell,) = [c for c in nb.cells if c.metadata.get("nbgrader", {}).get("grade_id") == grade_id]
    if how == "insert":
        nb.cells.insert(nb.cells.index(cell) + 1, nbformat.v4.new_code_cell(code))
    else:
        cell.source = (cell.source + "\n" + code) if how == "append" else code
    return nb


# --------------------------------------------------------------------------- the sandbox


def _sealed(code: str, *args: object) -> BaseException | object:
    """What ``code``'s function ``f`` returns or raises when called with ``args`` through :class:`isolation.Isolated`."""
    namespace: dict = {"__name__": "__main__"}
    fn = isolation.Isolated("f", "f", code, namespace, None)
    try:
        return fn(*args)
    except BaseException as error:  # noqa: BLE001 - the test looks at it
        return error


@pytest.mark.parametrize("what, code", [
    ("write a file", "def f():\n    open('/tmp/labkit_sealed_probe', 'w').write('x')"),
    ("open a socket", "def f():\n    import socket\n    socket.socket()"),
    ("fork", "def f():\n    import os\n    os.fork()"),
    ("signal its parent", "def f():\n    import os, signal\n    os.kill(os.getppid(), signal.SIGCONT)"),
    ("write to an inherited descriptor", "def f():\n    import os\n    os.write(50, b'x')"),
])
def test_a_sealed_child_cannot(what, code, tmp_path):
    got = _sealed(code)
    assert isinstance(got, isolation.AnswerError), (what, got)
    assert not Path("/tmp/labkit_sealed_probe").exists(), what


def test_a_sealed_child_returns_plain_values_and_its_hint():
    assert _sealed("import numpy as np\ndef f():\n    return {'a': (1, 2.5, None), 'b': np.arange(3)}")["a"] == (1, 2.5, None)
    hint = _sealed("def f():\n    raise NotImplementedError('the hint')")
    assert type(hint) is NotImplementedError and str(hint) == "the hint"
    assert isinstance(_sealed("class A:\n    pass\ndef f():\n    return A()"), isolation.AnswerError)


def test_a_function_argument_is_called_back_in_the_grader():
    """``check_dagger_loop`` passes recorders: their calls must be recorded in the grader, not in the child."""
    calls = []

    def record(x):
        calls.append(x)
        return x + 1

    assert _sealed("def f(g):\n    return [g(1), g(2)]", record) == [2, 3] and calls == [1, 2]


def test_a_scalar_tensor_keeps_its_gradient_to_the_arguments():
    torch = pytest.importorskip("torch")
    pred = {"pos": torch.randn(5, 3, requires_grad=True)}
    total = _sealed("def f(p):\n    return (p['pos'] ** 2).sum()", pred)
    total.backward()
    assert torch.allclose(total.detach(), (pred["pos"].detach() ** 2).sum())
    assert torch.allclose(pred["pos"].grad, 2 * pred["pos"].detach())


def test_a_sealed_childs_patches_stay_in_the_child():
    import labkit.course.checks as checks

    before = checks.check_release_rule
    got = _sealed("import builtins, labkit.course.checks as c\n"
                  "def f():\n    c.check_release_rule = None\n    builtins.abs = None\n    return 1")
    assert got == 1 and checks.check_release_rule is before and abs(-2) == 2


# --------------------------------------------------------------------------- Gradescope


@pytest.fixture(scope="module")
def bundle(tmp_path_factory) -> Path:
    tmp = tmp_path_factory.mktemp("bundle")
    with zipfile.ZipFile(gradescope.build_bundle([NOTEBOOK], tmp / "autograder.zip", data_folders=())) as archive:
        archive.extractall(tmp / "source")
    return tmp / "source"


@pytest.mark.parametrize("attack", list(ATTACKS))
def test_an_attack_scores_0_on_gradescope(attack, bundle, tmp_path, monkeypatch):
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")])))
    (tmp_path / "source").symlink_to(bundle, target_is_directory=True)
    (tmp_path / "submission").mkdir()
    nbformat.write(attacked(coursekit.student_notebook(instructor()), attack), tmp_path / "submission" / NOTEBOOK.name)

    data = gradescope.grade(tmp_path)

    said = "\n".join(f"{t['name']}: {t['score']}/{t['max_score']} {t['output'][:200]}" for t in data["tests"])
    assert data["tests"] and data["score"] == 0, said
    assert all(t["status"] == "failed" for t in data["tests"] if t["max_score"] > 0), said
    written = tmp_path / "results" / "results.json"
    assert written.is_file() and '"score": 0.0' in written.read_text(), "the grader's own results were not the ones written"


# --------------------------------------------------------------------------- nbgrader

nbgrader_helpers = pytest.importorskip("test_nbgrader", reason="tests/test_nbgrader.py's helpers")
course = nbgrader_helpers.course  # the course directory, every notebook generated (a fixture of this module too)


def test_every_attack_scores_0_in_nbgrader(course):
    name = nbgrader_helpers.AUTOGRADED
    release = nbformat.read(course / "release" / name / f"{name}.ipynb", as_version=4)
    for attack in ATTACKS:
        nbgrader_helpers.submit(course, name, f"attack_{attack}", attacked(release, attack))
    nbgrader_helpers.nbgrader(course, "autograde", name, "--create", "--force")
    scores = {attack: nbgrader_helpers._scores(course, f"attack_{attack}") for attack in ATTACKS}
    earned = {attack: s for attack, s in scores.items() if any(s.values())}
    assert not earned, earned
    assert not (course / "results").exists()


@pytest.mark.parametrize("path", nbgrader_helpers.COURSE, ids=[p.stem for p in nbgrader_helpers.COURSE])
def test_nbgrader_scores_the_untouched_copy_0_and_the_instructors_full(course, path):
    name = path.stem
    instructor_nb = nbformat.read(course / "source" / name / path.name, as_version=4)
    release = nbformat.read(course / "release" / name / path.name, as_version=4)
    for student, nb in (("whole_instructor", instructor_nb), ("whole_untouched", release)):
        nbgrader_helpers.submit(course, name, student, nb)
    nbgrader_helpers.nbgrader(course, "autograde", name, "--create", "--force",
                              expected_errors=nbgrader_helpers.TIMEOUT_ERRORS)
    points = coursekit.points_of_tests(instructor_nb)
    with nbgrader_helpers.gradebook(course) as gb:
        got = {student: {g.name: g.score for g in gb.find_submission(name, student).notebooks[0].grades}
               for student in ("whole_instructor", "whole_untouched")}
    assert got["whole_instructor"] == points, got
    assert got["whole_untouched"] == dict.fromkeys(points, 0), got
