"""Deprecated alias, removed in labkit 0.8: ``labkit.cache`` is :mod:`labkit.course.cache`.

Why it stays one more release: notebooks written for labkit 0.4–0.6 import it. Importing it
warns (DeprecationWarning) and gives the very same module object, not a copy, so
``labkit.cache.CLEAR_MARGIN`` and a monkeypatched ``labkit.cache.cache_dir`` are those of
:mod:`labkit.course.cache`. Nothing in labkit uses this name.
"""

import importlib
import sys
import warnings

warnings.warn("labkit.cache is deprecated and will be removed in labkit 0.8: use labkit.course.cache "
              "(from labkit.course import cache)", DeprecationWarning, stacklevel=2)

sys.modules[__name__] = importlib.import_module("labkit.course.cache")
