"""The course kit: what the notebooks need besides the lab itself, beside ``notebooks/``.

The lab's stages are the modules of :mod:`labkit` (``labkit/env.py`` … ``labkit/experiment.py``);
this package holds what only the course uses:

- :mod:`labkit.course.coursekit`: student notebooks made from the instructor's ``solutions/``,
  executed the same way every time, nbgrader's metadata and configuration, and
  :func:`~labkit.course.coursekit.exercise` (``python -m labkit notebooks``).
- :mod:`labkit.course.cache`: the notebooks' shared work (demonstrations, small trained
  policies) cached by content under ``data/cache/``.
- :mod:`labkit.course.checks`: the exercises' checks, one module per notebook, named after the
  stage it checks (``checks/env.py`` for notebook 01 … ``checks/experiment.py`` for 07).

The old names ``labkit.coursekit``, ``labkit.cache`` and ``labkit.checks`` are the same modules
(``labkit/coursekit.py`` etc. are one-line aliases), so notebooks and course configurations
written for labkit 0.4.0 keep working.
"""
