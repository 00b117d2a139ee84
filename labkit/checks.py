"""Deprecated alias, removed in labkit 0.8: ``labkit.checks`` is :mod:`labkit.course.checks`.

Why it stays one more release: notebooks and course configurations written for labkit 0.4–0.6
import it. Importing it warns (DeprecationWarning) and gives the very same module objects, not
copies: ``labkit.checks`` and each ``labkit.checks.<notebook module>`` are those under
``labkit.course.checks``, so ``checks.CheckFailed`` is one class. Nothing in labkit uses this name.
"""

import importlib
import sys
import warnings

warnings.warn("labkit.checks is deprecated and will be removed in labkit 0.8: use labkit.course.checks "
              "(from labkit.course import checks)", DeprecationWarning, stacklevel=2)

_MODULES = ("common", "env", "oracle", "demos", "embedding", "stacking", "language", "experiment", "generalization",
            "guard", "kinds", "fallback")

for _name in _MODULES:
    sys.modules[f"{__name__}.{_name}"] = importlib.import_module(f"labkit.course.checks.{_name}")
sys.modules[__name__] = importlib.import_module("labkit.course.checks")
