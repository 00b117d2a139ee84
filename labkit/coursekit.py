"""Deprecated alias, removed in labkit 0.8: ``labkit.coursekit`` is :mod:`labkit.course.coursekit`.

Why it stays one more release: course configurations (``nbgrader_config.py``) and notebooks
written for labkit 0.4–0.6 import it. Importing it warns (DeprecationWarning) and gives the very
same module object, not a copy, so attributes set on one are seen on the other (a monkeypatch, a
course's ``nbgrader_config.py``). Nothing in labkit uses this name; a notebook's
``coursekit.exercise`` is now ``labkit.course.checks.exercise``.
"""

import importlib
import sys
import warnings

warnings.warn("labkit.coursekit is deprecated and will be removed in labkit 0.8: use labkit.course.coursekit "
              "(and labkit.course.checks.exercise in notebooks)", DeprecationWarning, stacklevel=2)

sys.modules[__name__] = importlib.import_module("labkit.course.coursekit")
