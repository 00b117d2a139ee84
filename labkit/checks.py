"""Alias: ``labkit.checks`` is :mod:`labkit.course.checks` (the package moved there; this name keeps working).

Not a copy: ``labkit.checks`` and each ``labkit.checks.<notebook module>`` are the very same
module objects as under ``labkit.course.checks``, so ``checks.CheckFailed`` is one class.
"""

import importlib
import sys

_MODULES = ("common", "env", "oracle", "demos", "embedding", "stacking", "language", "experiment", "generalization")

for _name in _MODULES:
    sys.modules[f"{__name__}.{_name}"] = importlib.import_module(f"labkit.course.checks.{_name}")
sys.modules[__name__] = importlib.import_module("labkit.course.checks")
