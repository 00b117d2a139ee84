"""Alias: ``labkit.coursekit`` is :mod:`labkit.course.coursekit` (the module moved there; this name keeps working).

Not a copy: importing this name gives the very same module object, so attributes set on one are
seen on the other (a monkeypatch, a course's ``nbgrader_config.py``).
"""

import importlib
import sys

sys.modules[__name__] = importlib.import_module("labkit.course.coursekit")
