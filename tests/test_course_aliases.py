"""Issue 17: the course kit moved into labkit/course/; the names the README, the guide and older notebooks use still work.

``labkit.coursekit``, ``labkit.cache`` and ``labkit.checks`` are aliases: the very same module objects, not copies.
"""

import importlib
import subprocess
import sys

import pytest

import labkit
from labkit import course

CHECK_MODULES = ("common", "env", "oracle", "demos", "embedding", "stacking", "language", "experiment", "generalization")


@pytest.mark.parametrize("old, new", [("labkit.coursekit", "labkit.course.coursekit"),
                                      ("labkit.cache", "labkit.course.cache"),
                                      ("labkit.checks", "labkit.course.checks"),
                                      *[(f"labkit.checks.{m}", f"labkit.course.checks.{m}") for m in CHECK_MODULES]])
def test_old_path_is_the_new_module(old: str, new: str) -> None:
    assert importlib.import_module(old) is importlib.import_module(new)


def test_the_names_the_readme_uses() -> None:
    from labkit import cache, checks, coursekit

    assert cache.cached_train is course.cache.cached_train
    assert cache.CLEAR_MARGIN == course.cache.CLEAR_MARGIN
    assert coursekit.configure_nbgrader is course.coursekit.configure_nbgrader
    assert checks.CheckFailed is course.checks.CheckFailed
    assert labkit.checks.check_release_rule is course.checks.check_release_rule
    from labkit.checks.common import CheckFailed

    assert CheckFailed is course.checks.CheckFailed


def test_an_old_submodule_imported_first_is_not_a_second_copy() -> None:
    """``import labkit.checks.env`` in a fresh interpreter, before anything else: still one module."""
    code = ("import sys, labkit.checks.env as old, labkit.course.checks.env as new; "
            "assert old is new; assert sys.modules['labkit.checks'] is sys.modules['labkit.course.checks']")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_package_root_is_the_checkout() -> None:
    assert (course.coursekit.PACKAGE_ROOT / "labkit" / "__init__.py").exists()
    assert course.cache.data_dir() == course.coursekit.PACKAGE_ROOT / "data"
