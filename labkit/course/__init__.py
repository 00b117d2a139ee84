"""The course kit: what the notebooks need besides the lab itself, beside ``notebooks/``.

The lab's stages are the modules of :mod:`labkit` (``labkit/env.py`` … ``labkit/experiment.py``);
this package holds what only the course uses:

- :mod:`labkit.course.checks`: the exercises' checks, one module per notebook, named after the
  stage it checks (``checks/env.py`` for notebook 01 … ``checks/generalization.py`` for 08), and
  :func:`~labkit.course.checks.exercise`, the wrapper a notebook runs an answer through. A
  notebook needs nothing else from the course kit: ``from labkit.course import checks``.
- :mod:`labkit.course.cache`: the notebooks' shared work (demonstrations, small trained
  policies) cached by content under ``data/cache/`` (notebooks 04–08 import it too).
- :mod:`labkit.course.coursekit`: student notebooks made from the instructor's ``solutions/``,
  executed the same way every time, nbgrader's metadata and configuration (``python -m labkit
  notebooks``); it pulls nbformat in, which no notebook needs.
- :mod:`labkit.course.gradescope`: a Gradescope autograder for the notebooks (``python -m labkit
  gradescope``): the bundle, and the grader its ``run_autograder`` calls.
- :mod:`labkit.course.summary`: the course in one table (notebook 08's last section).

labkit 0.8 removed the old names ``labkit.coursekit``, ``labkit.cache`` and ``labkit.checks``
(deprecated aliases of these modules since 0.7; CHANGELOG.md).
"""
