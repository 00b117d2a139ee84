"""The course kit: what the notebooks need besides the lab itself, beside ``notebooks/``.

The lab's stages are the modules of :mod:`labkit` (``labkit/env.py`` … ``labkit/experiment.py``);
this package holds what only the course uses:

- :mod:`labkit.course.checks`: the exercises' checks, one module per notebook, named after the
  stage it checks (``checks/env.py`` for notebook 01 … ``checks/dagger.py`` for 09), and
  :func:`~labkit.course.checks.exercise`, the wrapper a notebook runs an answer through. A
  notebook needs nothing else from the course kit: ``from labkit.course import checks``.
- :mod:`labkit.course.cache`: the notebooks' shared work (demonstrations, small trained
  policies) cached by content under ``data/cache/`` (notebooks 04–09 import it too).
- :mod:`labkit.course.cells`: the one grammar of the course's cells (the solution and hidden-test
  markers, the hints, what a cell is for), which everything below reads cells through.
- :mod:`labkit.course.coursekit`: student notebooks made from the instructor's ``solutions/``
  (``python -m labkit notebooks``), with :mod:`~labkit.course.execution` (notebooks executed the
  same way every time) and :mod:`~labkit.course.nbgrader` (nbgrader's metadata, configuration and
  preprocessors); they pull nbformat in, which no notebook needs.
- :mod:`labkit.course.gradescope`: a Gradescope autograder for the notebooks (``python -m labkit
  gradescope``): :mod:`~labkit.course.bundle` (the zip), :mod:`~labkit.course.submission` (a
  submission's files and answers), :mod:`~labkit.course.runner` (cells run in a kernel) and
  :mod:`~labkit.course.results` (outcomes to Gradescope's results).
- :mod:`labkit.course.isolation`: how both graders run a student's code, each call in a child
  sealed by :mod:`~labkit.course.sandbox`, so that it cannot change a verdict;
  :mod:`~labkit.course.autograde` does it for nbgrader's autograde.
- :mod:`labkit.course.summary`: the course in one table (notebook 08's last section).

The names these modules had before 0.8: CHANGELOG.md.
"""
