"""Alias: ``labkit.cache`` is :mod:`labkit.course.cache` (the module moved there; this name keeps working).

Not a copy: importing this name gives the very same module object, so ``labkit.cache.CLEAR_MARGIN``
and a monkeypatched ``labkit.cache.cache_dir`` are those of :mod:`labkit.course.cache`.
"""

import importlib
import sys

sys.modules[__name__] = importlib.import_module("labkit.course.cache")
